"""Export monthly velocity rasters (GeoTIFF, m/day) at a chosen resolution."""

from __future__ import annotations

from qgis.core import (
    QgsProcessingException,
    QgsProcessingOutputMultipleLayers,
    QgsProcessingOutputNumber,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterCrs,
    QgsProcessingParameterFile,
    QgsProcessingParameterFolderDestination,
    QgsProcessingParameterNumber,
)

from .base import TimelapseAlgorithm, run_task


class ExportRastersAlgorithm(TimelapseAlgorithm):
    NAME = "exportrasters"
    DISPLAY_NAME = "Export monthly velocity rasters"
    GROUP, GROUP_ID = "Results", "results"
    PROJECT = "PROJECT"
    VELOCITIES = "VELOCITIES"
    CRS = "CRS"
    RESOLUTION = "RESOLUTION"
    FORCE = "FORCE"
    OUTPUT_FOLDER = "OUTPUT_FOLDER"
    RASTERS = "RASTERS"
    N_MONTHS = "N_MONTHS"
    TASK_OUTPUTS = {OUTPUT_FOLDER: "folder", RASTERS: "rasters", N_MONTHS: "n_months"}
    HELP = (
        "Writes velocity_YYYY-MM.tif per calendar month touched by the velocity "
        "intervals (band 1: interval mean of the 3D velocity in m/day, weighted by the "
        "days of each interval inside the month; band 2: number of intervals; NaN "
        "nodata) and velocity_mean.tif over the whole period. Give a project "
        "(runs it until the kinematics stage when needed and reads "
        "work/velocities.parquet) or a velocities Parquet file with its CRS. "
        "Resolution 0 uses the project's export.raster_resolution_m (default 2 m). "
        "Default folder: <output_dir>/rasters."
    )

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(
            QgsProcessingParameterFile(
                self.PROJECT, "Project file (project.toml)", extension="toml", optional=True
            )
        )
        self.addParameter(
            QgsProcessingParameterFile(
                self.VELOCITIES,
                "…or a velocities table (Parquet)",
                extension="parquet",
                optional=True,
            )
        )
        self.addParameter(
            QgsProcessingParameterCrs(
                self.CRS, "CRS of the velocities table", defaultValue="EPSG:2056", optional=True
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.RESOLUTION,
                "Cell size (m; 0: the project's)",
                defaultValue=0.0,
                minValue=0.0,
                type=QgsProcessingParameterNumber.Double,
            )
        )
        self.addParameter(
            QgsProcessingParameterBoolean(
                self.FORCE, "Rerun stages that are up to date", defaultValue=False
            )
        )
        self.addParameter(
            QgsProcessingParameterFolderDestination(
                self.OUTPUT_FOLDER,
                "Output folder (empty: <output_dir>/rasters)",
                optional=True,
                createByDefault=False,
            )
        )
        self.addOutput(QgsProcessingOutputMultipleLayers(self.RASTERS, "Rasters"))
        self.addOutput(QgsProcessingOutputNumber(self.N_MONTHS, "Months"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        crs = self.parameterAsCrs(parameters, self.CRS, context)
        project_file = self.project_file(parameters, self.PROJECT, context, optional=True)
        velocities = self.parameterAsFile(parameters, self.VELOCITIES, context)
        if not (project_file or velocities):
            raise QgsProcessingException(
                f"give {self.PROJECT} (a project.toml) or "
                f"{self.VELOCITIES} (a velocities Parquet file)"
            )
        res = run_task(
            feedback,
            "export_rasters",
            project_file=project_file or None,
            velocities=velocities or None,
            crs=crs.authid() if crs.isValid() else "EPSG:2056",
            resolution_m=self.parameterAsDouble(parameters, self.RESOLUTION, context),
            folder=self.parameterAsFileOutput(parameters, self.OUTPUT_FOLDER, context) or None,
            force=self.parameterAsBool(parameters, self.FORCE, context),
        )
        return self.task_outputs(res)
