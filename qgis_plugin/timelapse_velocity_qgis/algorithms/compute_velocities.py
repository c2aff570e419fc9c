"""Compute velocities: run the project until the ``kinematics`` stage."""

from __future__ import annotations

from qgis.core import QgsProcessingOutputFile, QgsProcessingOutputNumber

from .base import StageAlgorithm


class ComputeVelocitiesAlgorithm(StageAlgorithm):
    NAME = "computevelocities"
    DISPLAY_NAME = "Compute velocities"
    GROUP, GROUP_ID = "Pipeline steps", "steps"
    UNTIL = "kinematics"
    VELOCITIES = "VELOCITIES"
    MEDIAN_V = "MEDIAN_MOVING_V3D"
    LOD = "LOD"
    HELP = (
        "Back-projects the tracks onto the terrain (georeference) and derives "
        "displacements (m) and velocities (m/day, 86 400 s) per track and interval, "
        "their zones and the level of detection (LoD, m/day) from the stable zone. Runs "
        "the earlier stages first when needed. Outputs work/velocities.parquet (E, N, H "
        "in the project CRS), the median 3D velocity of the moving zone and the LoD. "
        "Export monthly rasters from it with <i>Export monthly velocity rasters</i>."
    )

    def add_stage_outputs(self):
        self.addOutput(QgsProcessingOutputFile(self.VELOCITIES, "Velocities (Parquet)"))
        self.addOutput(
            QgsProcessingOutputNumber(self.MEDIAN_V, "Median 3D velocity, moving zone (m/day)")
        )
        self.addOutput(QgsProcessingOutputNumber(self.LOD, "Level of detection (m/day)"))

    def stage_outputs(self, output_dir, summary):
        kin = summary.get("kinematics", {})
        return {
            self.VELOCITIES: str(output_dir / "work" / "velocities.parquet"),
            self.MEDIAN_V: kin.get("median_moving_v3d_m_per_day"),
            self.LOD: kin.get("lod_m_per_day"),
        }
