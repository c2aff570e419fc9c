"""Validate a run against a survey point layer chosen in QGIS (GNSS / total station)."""

from __future__ import annotations

from qgis.core import (
    QgsProcessing,
    QgsProcessingException,
    QgsProcessingOutputFile,
    QgsProcessingOutputNumber,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterFeatureSource,
    QgsProcessingParameterField,
    QgsProcessingParameterFile,
    QgsProcessingParameterString,
)
from qgis.PyQt.QtCore import QDate, QDateTime, Qt

from .base import TimelapseAlgorithm, run_task


def time_text(value) -> str:
    """A QGIS attribute value -> ISO 8601 text (offset kept unless the time is local/naive)."""
    if isinstance(value, QDateTime):
        if not value.isValid():
            return ""
        if value.timeSpec() == Qt.LocalTime:
            return value.toString("yyyy-MM-ddTHH:mm:ss.zzz")
        return value.toString(Qt.ISODateWithMs)
    if isinstance(value, QDate):
        return value.toString(Qt.ISODate) if value.isValid() else ""
    if value is None or (hasattr(value, "isNull") and value.isNull()):
        return ""
    return str(value).strip()


def _number(value):
    """Attribute or Z value -> float (NaN for NULL / missing Z)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def crs_text(crs) -> str:
    """QgsCoordinateReferenceSystem -> text pyproj reads (authority id, else WKT)."""
    auth = crs.authid()
    if auth.split(":")[0] in ("EPSG", "ESRI", "IGNF"):
        return auth
    return crs.toWkt()


class ValidateSurveyAlgorithm(TimelapseAlgorithm):
    NAME = "validatesurvey"
    DISPLAY_NAME = "Validate against survey points"
    PROJECT = "PROJECT"
    INPUT = "INPUT"
    POINT_ID_FIELD = "POINT_ID_FIELD"
    TIME_FIELD = "TIME_FIELD"
    HEIGHT_FIELD = "HEIGHT_FIELD"
    SOURCE_FIELD = "SOURCE_FIELD"
    SOURCE_LABEL = "SOURCE_LABEL"
    TIMEZONE = "TIMEZONE"
    TIME_FORMAT = "TIME_FORMAT"
    FORCE = "FORCE"
    VALIDATION_CSV = "VALIDATION_CSV"
    SURVEY_CSV = "SURVEY_CSV"
    N_POINTS = "N_POINTS"
    MAE_M = "MAE_M"
    TASK_OUTPUTS = {
        VALIDATION_CSV: "validation_csv",
        SURVEY_CSV: "survey_csv",
        N_POINTS: "n_points",
        MAE_M: "mae_m",
    }
    HELP = (
        "Compares the image trajectories with survey points (GNSS, total station) "
        "from a point layer: one feature per point and epoch, with fields for the "
        "point id, the time and optionally the height (else the geometry's Z) and the "
        "source. The layer is written, in the project CRS, to "
        "<output_dir>/survey_selected.csv and the project runs until the validate stage "
        "with it (the survey points are tracked, so track and later stages rerun the "
        "first time; project.toml is not changed). Times without an offset are read in "
        "the given time zone (default: the project's images.timezone). Outputs "
        "validation.csv (paper's Table 2 quantities, + MAE row)."
    )

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(
            QgsProcessingParameterFile(
                self.PROJECT, "Project file (project.toml)", extension="toml"
            )
        )
        self.addParameter(
            QgsProcessingParameterFeatureSource(
                self.INPUT, "Survey points", [QgsProcessing.TypeVectorPoint]
            )
        )
        self.addParameter(
            QgsProcessingParameterField(
                self.POINT_ID_FIELD, "Point id field", parentLayerParameterName=self.INPUT
            )
        )
        self.addParameter(
            QgsProcessingParameterField(
                self.TIME_FIELD, "Time field", parentLayerParameterName=self.INPUT
            )
        )
        self.addParameter(
            QgsProcessingParameterField(
                self.HEIGHT_FIELD,
                "Height field (m; empty: geometry Z)",
                optional=True,
                parentLayerParameterName=self.INPUT,
                type=QgsProcessingParameterField.Numeric,
            )
        )
        self.addParameter(
            QgsProcessingParameterField(
                self.SOURCE_FIELD,
                "Source field (e.g. gnss / ts)",
                optional=True,
                parentLayerParameterName=self.INPUT,
            )
        )
        self.addParameter(
            QgsProcessingParameterString(
                self.SOURCE_LABEL,
                "Source label when there is no source field",
                defaultValue="survey",
                optional=True,
            )
        )
        self.addParameter(
            QgsProcessingParameterString(
                self.TIMEZONE,
                "Time zone of times without offset (IANA, empty: project's)",
                optional=True,
            )
        )
        self.addParameter(
            QgsProcessingParameterString(
                self.TIME_FORMAT,
                "strptime format of text times (empty: ISO / automatic)",
                optional=True,
            )
        )
        self.addParameter(
            QgsProcessingParameterBoolean(
                self.FORCE, "Rerun stages that are up to date", defaultValue=False
            )
        )
        self.addOutput(QgsProcessingOutputFile(self.VALIDATION_CSV, "validation.csv"))
        self.addOutput(QgsProcessingOutputFile(self.SURVEY_CSV, "Survey table used"))
        self.addOutput(QgsProcessingOutputNumber(self.N_POINTS, "Survey points compared"))
        self.addOutput(QgsProcessingOutputNumber(self.MAE_M, "MAE of displacement diff (m)"))

    def survey_rows(self, parameters, context, feedback):
        """The layer's features -> ([{point_id, time, E, N, H, source}], CRS text) in the
        layer's CRS (the core transforms to the project CRS)."""
        src = self.parameterAsSource(parameters, self.INPUT, context)
        if src is None:
            raise QgsProcessingException(f"{self.INPUT}: expected a point layer")
        f_id, f_time, f_h, f_src = (
            self.parameterAsString(parameters, k, context)
            for k in (self.POINT_ID_FIELD, self.TIME_FIELD, self.HEIGHT_FIELD, self.SOURCE_FIELD)
        )
        rows = []
        for feat in src.getFeatures():
            geom = feat.geometry()
            if geom.isEmpty():
                feedback.pushWarning(f"feature {feat.id()} has no geometry; left out")
                continue
            pt = next(iter(geom.vertices()))
            h = feat[f_h] if f_h else pt.z()
            rows.append(
                {
                    "point_id": str(feat[f_id]),
                    "time": time_text(feat[f_time]),
                    "E": pt.x(),
                    "N": pt.y(),
                    "H": _number(h),
                    "source": str(feat[f_src]) if f_src else None,
                }
            )
        return rows, crs_text(src.sourceCrs())

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        rows, crs = self.survey_rows(parameters, context, feedback)
        if not rows:
            raise QgsProcessingException(f"{self.INPUT}: the survey layer has no points")
        res = run_task(
            feedback,
            "validate_survey",
            project_file=self.project_file(parameters, self.PROJECT, context),
            rows=rows,
            crs=crs,
            source=self.parameterAsString(parameters, self.SOURCE_LABEL, context) or "survey",
            timezone=self.parameterAsString(parameters, self.TIMEZONE, context) or None,
            time_format=self.parameterAsString(parameters, self.TIME_FORMAT, context) or None,
            force=self.parameterAsBool(parameters, self.FORCE, context),
        )
        return self.task_outputs(res)
