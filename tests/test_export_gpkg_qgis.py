"""QGIS (3.22+) opens velocities.gpkg with the embedded default styles and temporal settings.

Runs PyQGIS in a subprocess with the first Python that can import ``qgis.core`` (this
interpreter, then the system ``/usr/bin/python3`` of Debian's python3-qgis); skipped
when there is none.
"""

import json
import os
import subprocess
import sys

import pytest
from test_export_gpkg import make_frames  # noqa: E402  (same folder, pytest rootdir)

pytestmark = [pytest.mark.qgis, pytest.mark.slow]

SCRIPT = r"""
import json, os, sys
os.environ["QT_QPA_PLATFORM"] = "offscreen"
from qgis.core import QgsApplication, QgsVectorLayer
app = QgsApplication([], False); app.initQgis()
out = {}
for name in ("velocities", "vectors", "tracks"):
    lyr = QgsVectorLayer(f"{sys.argv[1]}|layername={name}", name, "ogr")
    msg, ok = lyr.loadDefaultStyle()  # what QGIS does when a layer is added
    tp = lyr.temporalProperties()
    r = lyr.renderer()
    sl = r.symbols(__import__("qgis.core", fromlist=["x"]).QgsRenderContext())[0].symbolLayer(0)
    dd = {}
    if sl.layerType() == "MarkerLine":
        p = sl.subSymbol().symbolLayer(0).dataDefinedProperties()
        dd = {str(k): p.property(k).field() or p.property(k).expressionString()
              for k in p.propertyKeys()}
    out[name] = dict(valid=lyr.isValid(), ok=ok, n=lyr.featureCount(), crs=lyr.crs().authid(),
                     renderer=r.type(), attr=getattr(r, "classAttribute", lambda: "")(),
                     nranges=len(getattr(r, "ranges", lambda: [])()),
                     active=tp.isActive(), mode=int(tp.mode()), start=tp.startField(),
                     end=tp.endField(), symbol=sl.layerType(), dd=dd,
                     t_type=lyr.fields().field("t_start").typeName())
print("JSON" + json.dumps(out))
app.exitQgis()
"""


def _qgis_python():
    for exe in (sys.executable, "/usr/bin/python3"):
        if not os.path.exists(exe):
            continue
        r = subprocess.run([exe, "-c", "import qgis.core"], capture_output=True, timeout=60)
        if r.returncode == 0:
            return exe
    return None


def test_qgis_applies_default_styles_and_temporal(tmp_path):
    from timelapse_velocity.export.gpkg import write_gpkg

    exe = _qgis_python()
    if exe is None:
        pytest.skip("no Python with qgis.core (install python3-qgis)")
    t3, vel = make_frames()
    path = write_gpkg(tmp_path / "velocities.gpkg", vel, t3, None, None)
    r = subprocess.run(
        [exe, "-c", SCRIPT, str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "QT_QPA_PLATFORM": "offscreen"},
    )
    line = [x for x in r.stdout.splitlines() if x.startswith("JSON")]
    assert line, r.stderr[-2000:]
    res = json.loads(line[0][4:])
    v = res["velocities"]
    assert v["valid"] and v["ok"] and v["n"] == len(vel) and v["crs"] == "EPSG:2056"
    assert v["renderer"] == "graduatedSymbol" and v["attr"] == "v3d_m_per_day"
    assert v["nranges"] == 7 and v["t_type"] == "DateTime"
    for name in ("velocities", "vectors", "tracks"):
        assert res[name]["active"] and res[name]["mode"] == 2  # start and end from fields
        assert res[name]["start"] == "t_start" and res[name]["end"] == "t_end"
    vec = res["vectors"]
    assert vec["symbol"] == "MarkerLine" and "azimuth_deg" in vec["dd"].values()
    assert res["tracks"]["attr"] == "v3d_mean_m_per_day"
