"""Load a run's results into the project as styled, time-enabled layers."""

from __future__ import annotations

from qgis.core import (
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingOutputMultipleLayers,
    QgsProcessingParameterFile,
)

from .base import TimelapseAlgorithm


def project_output_dir(project_file):
    """``[project] output_dir`` of a project.toml (default "out"), relative to its folder.
    Read here without the core, so loading layers needs no GDAL/PROJ wheels in QGIS."""
    from pathlib import Path

    path = Path(project_file).expanduser().resolve()
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise QgsProcessingException(f"{path}: cannot read the project file ({exc})") from None
    try:
        import tomllib  # Python >= 3.11

        value = tomllib.loads(text).get("project", {}).get("output_dir", "out")
    except ImportError:  # QGIS builds with an older Python: read the one key by hand
        import re

        section = re.search(r"^\[project\]\s*$(.*?)(?=^\[|\Z)", text, re.M | re.S)
        m = section and re.search(
            r"^\s*output_dir\s*=\s*[\"']([^\"']*)[\"']", section.group(1), re.M
        )
        value = m.group(1) if m else "out"
    except ValueError as exc:
        raise QgsProcessingException(f"{path}: not valid TOML ({exc})") from None
    out = Path(str(value)).expanduser()
    return out if out.is_absolute() else path.parent / out


class LoadResultsAlgorithm(TimelapseAlgorithm):
    NAME = "loadresults"
    DISPLAY_NAME = "Load results"
    GROUP, GROUP_ID = "Results", "results"
    PROJECT = "PROJECT"
    RESULTS_FOLDER = "RESULTS_FOLDER"
    LAYERS = "LAYERS"
    HELP = (
        "Adds a run's results to the QGIS project: the monthly velocity rasters "
        "(rasters/velocity_YYYY-MM.tif, each with its month as fixed temporal range, one "
        "colour ramp in m/day) and velocity_mean.tif, then the tracks, vectors (arrows "
        "rotated by azimuth) and velocities (points, graduated colour by 3D velocity "
        "m/day) of velocities.gpkg, time-enabled on t_start/t_end for the Temporal "
        "Controller. Give the project file or the output folder."
    )

    def flags(self):
        # layers are created here and handed to the project: run in the main thread
        return super().flags() | QgsProcessingAlgorithm.FlagNoThreading

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(
            QgsProcessingParameterFile(
                self.PROJECT, "Project file (project.toml)", extension="toml", optional=True
            )
        )
        self.addParameter(
            QgsProcessingParameterFile(
                self.RESULTS_FOLDER,
                "…or the output folder of a run",
                optional=True,
                behavior=QgsProcessingParameterFile.Folder,
            )
        )
        self.addOutput(QgsProcessingOutputMultipleLayers(self.LAYERS, "Layers"))

    def output_dir(self, parameters, context, feedback):
        folder = self.parameterAsFile(parameters, self.RESULTS_FOLDER, context)
        if folder:
            return folder
        if not self.parameterAsFile(parameters, self.PROJECT, context):
            raise QgsProcessingException(
                f"give {self.PROJECT} (a project.toml) or "
                f"{self.RESULTS_FOLDER} (a run's output folder)"
            )
        return str(project_output_dir(self.project_file(parameters, self.PROJECT, context)))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        from .. import layers as result_layers

        out = self.output_dir(parameters, context, feedback)
        try:
            layers = result_layers.load_run_layers(out)
        except result_layers.LayerError as exc:
            raise QgsProcessingException(str(exc)) from None
        ids = []
        for layer in layers:
            context.temporaryLayerStore().addMapLayer(layer)
            context.addLayerToLoadOnCompletion(
                layer.id(),
                QgsProcessingContext.LayerDetails(layer.name(), context.project(), self.LAYERS),
            )
            ids.append(layer.id())
            feedback.pushInfo(f"{layer.name()}: {layer.source()}")
        return {self.LAYERS: ids}
