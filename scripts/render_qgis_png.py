#!/usr/bin/env python3
"""Render a run's velocity map with QGIS (headless map renderer job) to a PNG.

    python scripts/render_qgis_png.py OUT_PNG RUN_DIR [--month 2022-08] [--size 1200x900]

Layers, bottom to top, in the run's CRS (EPSG:2056 for LV95):

- ``RUN_DIR/rasters/velocity_<month>.tif`` — band 1 (mean 3D velocity, m/day) as
  pseudocolour with the **same classes and colours as the points** (discrete ramp built from
  the points' graduated renderer), semi-transparent, bilinear display smoothing;
  ``--fill-m`` fills empty cells for display (GDAL FillNodata on a temporary copy);
- ``zones`` from ``RUN_DIR/velocities.gpkg`` (outlines) when present;
- ``velocities`` from the GeoPackage with its stored default style (``layer_styles``,
  graduated colour on ``v3d_m_per_day``), filtered by QGIS's temporal machinery to the
  intervals overlapping the raster's month.

No legend or decorations; the extent is the data's, padded to the image's aspect ratio.
Uses only QGIS's own Python (``qgis.core``, Debian ``python3-qgis``); the map is drawn with
``QgsMapRendererParallelJob`` on the offscreen Qt platform. Prints a one-line JSON summary.
Exit status 2 with a message for missing inputs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

MONTH_FILE = re.compile(r"^velocity_(\d{4})-(\d{2})\.tif$")
POINT_SIZE_MM = 0.9  # points are dense (a few m apart): small, hairline outline
POINT_STROKE = (30, 30, 30, 110)
POINT_STROKE_MM = 0.06
RASTER_OPACITY = 0.6
BACKGROUND = (246, 244, 239)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_png", type=Path)
    ap.add_argument("run_dir", type=Path, help="a run's output folder (velocities.gpkg, rasters/)")
    ap.add_argument(
        "--month", help="YYYY-MM of the raster (default: the month with most valid cells)"
    )
    ap.add_argument("--size", default="1200x900", help="WIDTHxHEIGHT in pixels")
    ap.add_argument("--dpi", type=float, default=144.0)
    ap.add_argument(
        "--fill-m",
        type=float,
        default=0.0,
        help="display only: fill empty raster cells from neighbours up to this "
        "distance (m, GDAL FillNodata on a temporary copy); 0 = as stored",
    )
    a = ap.parse_args(argv)
    m = re.fullmatch(r"(\d+)x(\d+)", a.size)
    if not m:
        ap.error(f"--size {a.size!r}: expected WIDTHxHEIGHT, e.g. 1200x900")
    a.width, a.height = int(m.group(1)), int(m.group(2))
    return a


def pick_raster(rasters: Path, month: str | None) -> Path:
    """The monthly raster for ``month`` or the one with the most valid cells."""
    from osgeo import gdal

    files = sorted(p for p in rasters.glob("velocity_*.tif") if MONTH_FILE.match(p.name))
    if month:
        p = rasters / f"velocity_{month}.tif"
        if not p.is_file():
            raise SystemExit(f"{p}: no raster for --month {month}; have {[f.stem for f in files]}")
        return p
    if not files:
        raise SystemExit(f"{rasters}: no monthly rasters velocity_YYYY-MM.tif")

    def valid(p):  # number of non-NaN cells (no numpy: QGIS's GDAL has its own)
        from array import array

        ds = gdal.Open(str(p))  # keep the dataset alive while its band is read
        cells = array("f", ds.GetRasterBand(1).ReadRaster(buf_type=gdal.GDT_Float32))
        return sum(1 for v in cells if v == v)

    return max(files, key=valid)


def filled_copy(tif: Path, fill_m: float, folder: Path) -> Path:
    """Copy of ``tif`` in ``folder`` with band 1's empty (NaN) cells filled from neighbours
    up to ``fill_m`` metres (GDAL FillNodata, inverse-distance); the run's file is unchanged."""
    from osgeo import gdal

    src = gdal.Open(str(tif))
    out = folder / tif.name
    dst = gdal.GetDriverByName("GTiff").CreateCopy(str(out), src)
    px = fill_m / abs(src.GetGeoTransform()[1])
    gdal.FillNodata(dst.GetRasterBand(1), None, px, 0)
    dst.FlushCache()
    dst = src = None
    return out


def gpkg_layers(gpkg: Path) -> list[str]:
    from osgeo import ogr

    ds = ogr.Open(str(gpkg))
    return [ds.GetLayer(i).GetName() for i in range(ds.GetLayerCount())]


def month_range(year: int, month: int, tz: str):
    from qgis.core import QgsDateTimeRange
    from qgis.PyQt.QtCore import QDate, QDateTime, QTime, QTimeZone

    zone = QTimeZone(tz.encode())
    zone = zone if zone.isValid() else QTimeZone(b"UTC")
    ny, nm = year + (month == 12), month % 12 + 1
    return QgsDateTimeRange(
        QDateTime(QDate(year, month, 1), QTime(0, 0), zone),
        QDateTime(QDate(ny, nm, 1), QTime(0, 0), zone),
        True,
        False,
    )


def class_shader(layer, renderer):
    """Discrete pseudocolour for raster band 1 from a graduated renderer's ranges."""
    from qgis.core import QgsColorRampShader, QgsRasterShader, QgsSingleBandPseudoColorRenderer

    items = [
        QgsColorRampShader.ColorRampItem(r.upperValue(), r.symbol().color(), r.label())
        for r in renderer.ranges()
    ]
    fn = QgsColorRampShader(renderer.ranges()[0].lowerValue(), renderer.ranges()[-1].upperValue())
    fn.setColorRampType(QgsColorRampShader.Discrete)
    fn.setColorRampItemList(items)
    shader = QgsRasterShader()
    shader.setRasterShaderFunction(fn)
    rr = QgsSingleBandPseudoColorRenderer(layer.dataProvider(), 1, shader)
    rr.setClassificationMin(fn.minimumValue())
    rr.setClassificationMax(fn.maximumValue())
    rr.setOpacity(RASTER_OPACITY)
    return rr


def style_points(layer) -> None:
    """Stored graduated style, with a smaller, outline-free marker for dense point sets."""
    from qgis.PyQt.QtCore import Qt
    from qgis.PyQt.QtGui import QColor

    renderer = layer.renderer()
    for i, r in enumerate(renderer.ranges()):
        sym = r.symbol().clone()
        sym.setSize(POINT_SIZE_MM)
        for k in range(sym.symbolLayerCount()):
            sl = sym.symbolLayer(k)
            if hasattr(sl, "setStrokeColor"):
                sl.setStrokeColor(QColor(*POINT_STROKE))
                sl.setStrokeWidth(POINT_STROKE_MM)
                sl.setStrokeStyle(Qt.SolidLine if POINT_STROKE_MM > 0 else Qt.NoPen)
        renderer.updateRangeSymbol(i, sym)


def padded_extent(rect, width: int, height: int, pad: float = 0.04):
    """``rect`` grown by ``pad`` and to the image's aspect ratio (same centre)."""
    from qgis.core import QgsRectangle

    w, h = rect.width() * (1 + 2 * pad), rect.height() * (1 + 2 * pad)
    aspect = width / height
    if w / h < aspect:
        w = h * aspect
    else:
        h = w / aspect
    c = rect.center()
    return QgsRectangle(c.x() - w / 2, c.y() - h / 2, c.x() + w / 2, c.y() + h / 2)


def render(
    out_png: Path,
    run_dir: Path,
    *,
    month: str | None = None,
    width: int = 1200,
    height: int = 900,
    dpi: float = 144.0,
    fill_m: float = 0.0,
) -> dict:
    """Render the map (QgsApplication must be running); returns a summary dict."""
    import tempfile

    from osgeo import gdal
    from qgis.core import (
        QgsBilinearRasterResampler,
        QgsGraduatedSymbolRenderer,
        QgsMapRendererParallelJob,
        QgsMapSettings,
        QgsRasterLayer,
        QgsVectorLayer,
        QgsVectorLayerTemporalProperties,
    )
    from qgis.PyQt.QtCore import QSize, Qt
    from qgis.PyQt.QtGui import QColor

    gpkg = run_dir / "velocities.gpkg"
    if not gpkg.is_file():
        raise SystemExit(f"{gpkg}: not found; expected a run's output folder")
    tif = pick_raster(run_dir / "rasters", month)
    year, mon = map(int, MONTH_FILE.match(tif.name).groups())

    pts = QgsVectorLayer(f"{gpkg}|layername=velocities", "velocities", "ogr")
    if not pts.isValid():
        raise SystemExit(f"{gpkg}: layer 'velocities' could not be opened")
    msg, ok = pts.loadDefaultStyle()
    if not ok or not isinstance(pts.renderer(), QgsGraduatedSymbolRenderer):
        raise SystemExit(f"{gpkg}: no graduated default style in layer_styles ({msg})")
    style_points(pts)
    tp = pts.temporalProperties()
    tp.setMode(QgsVectorLayerTemporalProperties.ModeFeatureDateTimeStartAndEndFromFields)
    tp.setStartField("t_start")
    tp.setEndField("t_end")
    tp.setIsActive(True)

    tmp = tempfile.TemporaryDirectory(prefix="tlv-render-")
    shown = filled_copy(tif, fill_m, Path(tmp.name)) if fill_m > 0 else tif
    ras = QgsRasterLayer(str(shown), tif.stem, "gdal")
    if not ras.isValid():
        raise SystemExit(f"{tif}: not a readable raster")
    ras.setRenderer(class_shader(ras, pts.renderer()))
    ras.resampleFilter().setZoomedInResampler(QgsBilinearRasterResampler())  # smooth cells
    tz = gdal.Open(str(tif)).GetMetadataItem("timezone") or "UTC"

    layers = [pts]
    zones = None
    if "zones" in gpkg_layers(gpkg):
        zones = QgsVectorLayer(f"{gpkg}|layername=zones", "zones", "ogr")
        sym = zones.renderer().symbol()
        sym.symbolLayer(0).setFillColor(QColor(0, 0, 0, 0))
        sym.symbolLayer(0).setStrokeColor(QColor(70, 70, 70, 190))
        sym.symbolLayer(0).setStrokeWidth(0.3)
        sym.symbolLayer(0).setStrokeStyle(Qt.DashLine)
        layers.append(zones)
    layers.append(ras)

    ms = QgsMapSettings()
    ms.setLayers(layers)  # top -> bottom
    ms.setDestinationCrs(pts.crs())
    ext = pts.extent()
    ext.combineExtentWith(ras.extent())
    ms.setExtent(padded_extent(ext, width, height))
    ms.setOutputSize(QSize(width, height))
    ms.setOutputDpi(dpi)
    ms.setBackgroundColor(QColor(*BACKGROUND))
    ms.setFlag(QgsMapSettings.Antialiasing, True)
    ms.setIsTemporal(True)
    ms.setTemporalRange(month_range(year, mon, tz))

    job = QgsMapRendererParallelJob(ms)
    job.start()
    job.waitForFinished()
    errors = [f"{e.layerID}: {e.message}" for e in job.errors()]
    img = job.renderedImage()
    e = ms.extent()
    extent = [round(v, 2) for v in (e.xMinimum(), e.yMinimum(), e.xMaximum(), e.yMaximum())]
    del job, ms, ras
    tmp.cleanup()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not img.save(str(out_png), "PNG"):
        raise SystemExit(f"{out_png}: could not write PNG")
    summary = {
        "png": str(out_png),
        "raster": tif.name,
        "month": f"{year:04d}-{mon:02d}",
        "crs": pts.crs().authid(),
        "size": [img.width(), img.height()],
        "extent": extent,
        "n_points": pts.featureCount(),
        "zones": zones is not None,
        "fill_m": fill_m,
        "errors": errors,
    }
    return summary


def main(argv=None) -> int:
    a = parse_args(argv)
    from qgis.core import QgsApplication, QgsProject

    app = QgsApplication([], False)
    app.initQgis()
    try:
        summary = render(
            a.out_png,
            a.run_dir,
            month=a.month,
            width=a.width,
            height=a.height,
            dpi=a.dpi,
            fill_m=a.fill_m,
        )
    finally:
        QgsProject.instance().removeAllMapLayers()
    print(json.dumps(summary))
    app.exitQgis()
    return 1 if summary["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
