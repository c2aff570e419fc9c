"""A run's results as styled, time-enabled QGIS layers.

- ``velocities`` (points), ``vectors`` (arrows), ``tracks`` (lines) from velocities.gpkg,
  with the QML styles stored in its ``layer_styles`` table (graduated colour by
  ``v3d_m_per_day``, arrows rotated by ``azimuth_deg``) — the core's ``styles/*.qml`` when a
  file lacks them — and temporal properties active on ``t_start`` / ``t_end``.
- ``rasters/velocity_YYYY-MM.tif``: pseudocolour on band 1 (m/day, one colour range for all
  months) with a fixed temporal range = the calendar month in the raster's time zone;
  ``velocity_mean.tif`` without a temporal range.
"""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path

from qgis.core import (
    QgsColorRampShader,
    QgsDateTimeRange,
    QgsRasterBandStats,
    QgsRasterLayer,
    QgsRasterLayerTemporalProperties,
    QgsRasterShader,
    QgsSingleBandPseudoColorRenderer,
    QgsStyle,
    QgsVectorLayer,
    QgsVectorLayerTemporalProperties,
)
from qgis.PyQt.QtCore import QDateTime, QTimeZone

VECTOR_LAYERS = ("tracks", "vectors", "velocities")  # bottom -> top
MONTH_FILE = re.compile(r"^velocity_(\d{4})-(\d{2})\.tif$")


class LayerError(Exception):
    """A results file could not be opened as a layer (message names the file)."""


def styles_dir() -> Path | None:
    """The core's QML folder (``timelapse_velocity/styles``), or None without the core."""
    try:
        import timelapse_velocity
    except ImportError:
        return None
    return Path(timelapse_velocity.__file__).resolve().parent / "styles"


def activate_temporal(layer: QgsVectorLayer, start: str = "t_start", end: str = "t_end") -> bool:
    """Feature start/end times from two fields, active; False when a field is missing."""
    fields = layer.fields()
    if fields.indexOf(start) < 0 or fields.indexOf(end) < 0:
        return False
    tp = layer.temporalProperties()
    tp.setMode(QgsVectorLayerTemporalProperties.ModeFeatureDateTimeStartAndEndFromFields)
    tp.setStartField(start)
    tp.setEndField(end)
    tp.setIsActive(True)
    return True


def vector_layer(gpkg, name: str) -> QgsVectorLayer:
    """One layer of velocities.gpkg, styled (stored default style, else the core's QML)."""
    layer = QgsVectorLayer(f"{gpkg}|layername={name}", name, "ogr")
    if not layer.isValid():
        raise LayerError(f"{gpkg}: layer {name!r} could not be opened")
    _, ok = layer.loadDefaultStyle()
    qml = styles_dir() / f"{name}.qml" if styles_dir() else None
    if not ok and qml is not None and qml.is_file():
        layer.loadNamedStyle(str(qml))
    activate_temporal(layer)
    return layer


def month_range(year: int, month: int, tz: str = "UTC") -> QgsDateTimeRange:
    """[first day 00:00, first day of the next month 00:00) in time zone ``tz``."""
    zone = QTimeZone(tz.encode())
    if not zone.isValid():
        zone = QTimeZone(b"UTC")
    nxt = (year + (month == 12), month % 12 + 1)
    start = QDateTime(datetime(year, month, 1).date(), datetime.min.time(), zone)
    end = QDateTime(datetime(nxt[0], nxt[1], 1).date(), datetime.min.time(), zone)
    return QgsDateTimeRange(start, end, True, False)


def band_range(layers) -> tuple[float, float]:
    """(min, max) of band 1 over raster layers (m/day); (0, 1) when all are empty."""
    lo, hi = [], []
    for lyr in layers:
        st = lyr.dataProvider().bandStatistics(1, QgsRasterBandStats.Min | QgsRasterBandStats.Max)
        if st.maximumValue >= st.minimumValue:
            lo.append(st.minimumValue)
            hi.append(st.maximumValue)
    if not hi:
        return 0.0, 1.0
    return min(0.0, min(lo)), max(hi) if max(hi) > 0 else 1.0


def style_velocity_raster(layer: QgsRasterLayer, vmin: float, vmax: float) -> None:
    """Band 1 as a continuous colour ramp (Spectral, slow blue -> fast red) over [vmin, vmax]."""
    ramp = QgsStyle.defaultStyle().colorRamp("Spectral")
    ramp.invert()
    fn = QgsColorRampShader(vmin, vmax, ramp, QgsColorRampShader.Interpolated)
    fn.classifyColorRamp(classes=7, band=-1)
    shader = QgsRasterShader()
    shader.setRasterShaderFunction(fn)
    renderer = QgsSingleBandPseudoColorRenderer(layer.dataProvider(), 1, shader)
    renderer.setClassificationMin(vmin)
    renderer.setClassificationMax(vmax)
    layer.setRenderer(renderer)


def raster_time_zone(layer: QgsRasterLayer) -> str:
    """The ``timezone`` tag the core writes into monthly rasters (default UTC)."""
    from osgeo import gdal

    ds = gdal.Open(layer.source())
    tz = (ds.GetMetadataItem("timezone") if ds is not None else None) or "UTC"
    return tz


def raster_layers(folder) -> list[QgsRasterLayer]:
    """Monthly rasters (time-enabled, in month order) and the mean raster, styled alike."""
    folder = Path(folder)
    layers = []
    for path in sorted(folder.glob("velocity_*.tif")):
        layer = QgsRasterLayer(str(path), path.stem, "gdal")
        if not layer.isValid():
            raise LayerError(f"{path}: not a readable raster")
        m = MONTH_FILE.match(path.name)
        if m:
            tp = layer.temporalProperties()
            tp.setMode(QgsRasterLayerTemporalProperties.ModeFixedTemporalRange)
            tp.setFixedTemporalRange(
                month_range(int(m.group(1)), int(m.group(2)), raster_time_zone(layer))
            )
            tp.setIsActive(True)
        layers.append(layer)
    vmin, vmax = band_range(layers)
    for layer in layers:
        style_velocity_raster(layer, vmin, vmax)
    return layers


def load_run_layers(output_dir) -> list:
    """All result layers of a run's output folder, bottom -> top: rasters, tracks, vectors,
    velocities. LayerError when velocities.gpkg is missing."""
    output_dir = Path(output_dir)
    gpkg = output_dir / "velocities.gpkg"
    if not gpkg.is_file():
        raise LayerError(f"{gpkg} not found; run the project (export stage) first")
    layers = raster_layers(output_dir / "rasters") if (output_dir / "rasters").is_dir() else []
    layers += [vector_layer(gpkg, name) for name in VECTOR_LAYERS]
    return layers
