"""Run a project: the whole pipeline, or up to a chosen stage."""

from __future__ import annotations

from qgis.core import QgsProcessingOutputFile, QgsProcessingParameterEnum

from .base import StageAlgorithm

#: the core's stage order (timelapse_velocity.pipeline.STAGES), here so the dialog can be
#: built without importing the core
STAGES = (
    "frames",
    "register",
    "stabilize",
    "track",
    "georeference",
    "kinematics",
    "validate",
    "export",
)


class RunProjectAlgorithm(StageAlgorithm):
    NAME = "runproject"
    DISPLAY_NAME = "Run project"
    UNTIL_STAGE = "UNTIL"
    GPKG = "GPKG"
    HELP = (
        "Runs the Time-lapse Velocity pipeline of a project.toml: frames, register, "
        "stabilize, track, georeference, kinematics, validate, export. Stages whose "
        "inputs did not change are skipped, so a second run does no work and a canceled "
        "run resumes where it stopped. <b>Run until stage</b> stops after that stage; "
        "<b>Rerun</b> forces the stages to run again. Outputs are written to the "
        "project's output_dir (velocities.gpkg, rasters/, validation.csv, camera.json, "
        "report); load them with <i>Load results</i>."
    )

    def initAlgorithm(self, config=None):  # noqa: N802
        super().initAlgorithm(config)
        self.addParameter(
            QgsProcessingParameterEnum(
                self.UNTIL_STAGE,
                "Run until stage",
                options=list(STAGES),
                defaultValue=len(STAGES) - 1,
            )
        )

    def add_stage_outputs(self):
        self.addOutput(QgsProcessingOutputFile(self.GPKG, "velocities.gpkg"))

    def until(self, parameters, context):
        i = self.parameterAsEnum(parameters, self.UNTIL_STAGE, context)
        if not 0 <= i < len(STAGES):
            i = len(STAGES) - 1
        return STAGES[i]

    def stage_outputs(self, output_dir, summary):
        gp = output_dir / "velocities.gpkg"
        return {self.GPKG: str(gp) if gp.is_file() else ""}
