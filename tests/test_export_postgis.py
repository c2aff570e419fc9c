"""PostGIS export against a real PostgreSQL + PostGIS server started on loopback.

The server (Debian ``postgresql-15`` + ``postgresql-15-postgis-3``) is initdb'd into a
temporary folder, started with ``pg_ctl`` on 127.0.0.1 (free port, unix socket in the same
folder) and always stopped in a finalizer. As root it runs as the ``postgres`` user (the
server refuses root). Skipped with the reason when the binaries, PostGIS or psycopg are absent.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_export_gpkg import make_frames, overall_lod, validation_rows  # tests/ is on sys.path

pytestmark = pytest.mark.slow
psycopg = pytest.importorskip("psycopg", reason='psycopg 3 missing: pip install "psycopg[binary]"')

from timelapse_velocity.errors import CRSError, InputError  # noqa: E402
from timelapse_velocity.export import postgis  # noqa: E402


def _pg_bin() -> Path | None:
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if Path(d, "initdb").exists() and Path(d, "pg_ctl").exists():
            return Path(d)
    w = shutil.which("initdb")
    return Path(w).parent if w and shutil.which("pg_ctl") else None


def _has_postgis(bindir: Path) -> bool:
    share = (
        subprocess.run(
            [str(bindir / "pg_config"), "--sharedir"], capture_output=True, text=True
        ).stdout.strip()
        if (bindir / "pg_config").exists()
        else ""
    )
    cands = [Path(share, "extension", "postgis.control")] if share else []
    cands += [
        Path(p)
        for p in glob.glob(f"/usr/share/postgresql/{bindir.parent.name}/extension/postgis.control")
    ]
    return any(p.exists() for p in cands)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def local_postgis():
    """DSN of a fresh PostgreSQL + PostGIS cluster on 127.0.0.1 (database ``tlv``), stopped
    and deleted on exit; pytest.skip when the server binaries or PostGIS are missing."""
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip(
            "PostgreSQL server binaries (initdb, pg_ctl) not found; apt-get install "
            "postgresql-15 postgresql-15-postgis-3"
        )
    if not _has_postgis(bindir):
        pytest.skip(
            f"PostGIS extension not installed for {bindir}; apt-get install postgresql-15-postgis-3"
        )
    prefix = []
    if os.geteuid() == 0:  # postgres refuses to run as root
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and no 'postgres' user to run the server as")
        prefix = ["runuser", "-u", "postgres", "--"]
    base = Path(tempfile.mkdtemp(prefix="tlv-pg-"))
    if prefix:
        shutil.chown(base, "postgres")
    data, port = base / "data", _free_port()

    def run(*cmd):
        r = subprocess.run(
            prefix + [str(c) for c in cmd], capture_output=True, text=True, timeout=120
        )
        assert r.returncode == 0, f"{cmd[0]} failed: {r.stdout}\n{r.stderr}"

    started = False
    try:
        run(
            bindir / "initdb",
            "-D",
            data,
            "-U",
            "postgres",
            "--auth=trust",
            "-E",
            "UTF8",
            "--no-instructions",
        )
        run(
            bindir / "pg_ctl",
            "-D",
            data,
            "-l",
            base / "server.log",
            "-w",
            "-t",
            "60",
            "-o",
            f"-h 127.0.0.1 -p {port} -k {base} -c fsync=off -c full_page_writes=off",
            "start",
        )
        started = True
        admin = f"postgresql://postgres@127.0.0.1:{port}/postgres"
        with psycopg.connect(admin, autocommit=True) as con:
            con.execute("CREATE DATABASE tlv")
        dsn = f"postgresql://postgres@127.0.0.1:{port}/tlv"
        with psycopg.connect(dsn, autocommit=True) as con:
            con.execute("CREATE EXTENSION postgis")
        yield dsn
    finally:
        if started:
            subprocess.run(
                prefix + [str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
                capture_output=True,
                timeout=60,
            )
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="module")
def pg_server():
    with local_postgis() as dsn:
        yield dsn


def _frames():
    t3, vel = make_frames(n_tracks=3, n_frames=4)  # 3 tracks x 3 intervals, 7-day steps
    lod = overall_lod(vel)
    val = validation_rows()
    return t3, vel, lod, val


def _zones():
    import geopandas as gpd
    import shapely

    return gpd.GeoDataFrame(
        {"zone": ["stable", "moving"]},
        geometry=[
            shapely.box(2628990, 1104990, 2629000, 1105000),
            shapely.MultiPolygon([shapely.box(2629005, 1104995, 2629030, 1105010)]),
        ],
        crs="EPSG:2056",
    )


def _q(dsn, query, params=()):
    with psycopg.connect(dsn) as con:
        return con.execute(query, params).fetchall()


def test_layers_types_srid_indexes_times(pg_server):
    t3, vel, lod, val = _frames()
    res = postgis.write_postgis(
        pg_server,
        vel,
        t3,
        lod,
        val,
        crs="EPSG:2056",
        metadata={"project": "Grabengufer Test", "lod_rule": "p95"},
        zones=_zones(),
        run_id="r1",
    )
    s = res.schema
    assert s == "tlv_grabengufer_test_r1" and res.srid == 2056 and res.styles, res.note
    assert {k: v for k, v in res.rows.items() if k != "run_metadata"} == {
        "velocities": 9,
        "tracks": 3,
        "vectors": 9,
        "lod": 1,
        "validation": 2,
        "zones": 2,
    }
    assert res.rows["run_metadata"] >= 6
    geo = {
        r[0]: r[1:]
        for r in _q(
            pg_server,
            "SELECT f_table_name, type, coord_dimension, srid "
            "FROM geometry_columns WHERE f_table_schema = %s",
            (s,),
        )
    }
    assert geo == {
        "velocities": ("POINT", 3, 2056),
        "tracks": ("LINESTRING", 3, 2056),
        "vectors": ("LINESTRING", 3, 2056),
        "validation": ("POINT", 3, 2056),
        "zones": ("MULTIPOLYGON", 2, 2056),
    }
    for table, n in res.rows.items():
        assert _q(pg_server, f'SELECT count(*) FROM "{s}"."{table}"')[0][0] == n
    # positions and velocities round-trip (mm / 1e-9 m/day)
    rows = _q(
        pg_server,
        f'SELECT fid, ST_X(geom), ST_Y(geom), ST_Z(geom), "E", v3d_m_per_day, '
        f't_start FROM "{s}".velocities ORDER BY fid',
    )
    assert [r[0] for r in rows] == list(range(1, 10))
    got = np.array([r[1:6] for r in rows], float)
    np.testing.assert_allclose(got[:, :3], vel[["E", "N", "H"]].to_numpy(), atol=1e-6)
    np.testing.assert_allclose(got[:, 3], vel["E"].to_numpy(), atol=1e-6)
    np.testing.assert_allclose(got[:, 4], vel["v3d_m_per_day"].to_numpy(), rtol=1e-12)
    # timestamptz = the same UTC instants (12:00 Europe/Zurich summer = 10:00 UTC)
    assert pd.Timestamp(rows[0][6]) == vel["t_start"].iloc[0]
    assert pd.Timestamp(rows[0][6]).tz_convert("UTC").hour == 10
    types = dict(
        _q(
            pg_server,
            "SELECT table_name || '.' || column_name, data_type FROM "
            "information_schema.columns WHERE table_schema = %s",
            (s,),
        )
    )
    for col in (
        "velocities.t_start",
        "velocities.t_end",
        "tracks.t_start",
        "vectors.t_end",
        "lod.t_start",
    ):
        assert types[col] == "timestamp with time zone", col
    assert types["velocities.track_id"] == "bigint"
    assert types["velocities.above_lod"] == "boolean"
    assert types["velocities.v3d_m_per_day"] == "double precision"
    assert types["lod.n_points"] == "bigint" and types["validation.point_id"] == "text"
    # NaN -> NULL; the MAE row has no geometry
    assert _q(
        pg_server,
        f'SELECT point_id, geom IS NULL, v_ref_m_per_day FROM "{s}".validation ORDER BY fid',
    ) == [("P1", False, 0.1), ("MAE", True, None)]
    # primary keys on every table, GIST on each geometry column
    pks = {
        r[0]
        for r in _q(
            pg_server,
            "SELECT tc.table_name FROM information_schema."
            "table_constraints tc WHERE tc.table_schema = %s AND "
            "tc.constraint_type = 'PRIMARY KEY'",
            (s,),
        )
    }
    assert pks == set(res.rows)
    idx = _q(pg_server, "SELECT tablename, indexdef FROM pg_indexes WHERE schemaname = %s", (s,))
    gist = {t for t, d in idx if "USING gist (geom)" in d}
    assert gist == set(geo)
    assert any(t == "velocities" and "(t_start)" in d for t, d in idx)
    # descriptions, metadata, QGIS default styles
    desc = _q(pg_server, "SELECT obj_description(%s::regclass, 'pg_class')", (f"{s}.velocities",))
    assert "m/day" in desc[0][0] and "EPSG:2056" in desc[0][0]
    md = dict(_q(pg_server, f'SELECT key, value FROM "{s}".run_metadata'))
    assert md["srid"] == "2056" and md["lod_rule"] == "p95" and md["software_version"]
    st = _q(
        pg_server,
        "SELECT f_table_name, f_geometry_column, useasdefault, "
        "xpath_exists('//renderer-v2', styleqml) FROM public.layer_styles "
        "WHERE f_table_schema = %s ORDER BY 1",
        (s,),
    )
    assert st == [(n, "geom", True, True) for n in ("tracks", "vectors", "velocities")]


def test_rerun_replaces_tables_atomically(pg_server):
    t3, vel, lod, val = _frames()
    kw = dict(crs="EPSG:2056", metadata={"project": "rerun"}, schema="tlv_rerun")
    postgis.write_postgis(pg_server, vel, t3, lod, val, zones=_zones(), **kw)
    with psycopg.connect(pg_server, autocommit=True) as con:  # a user's own table survives
        con.execute("CREATE TABLE tlv_rerun.notes (id int PRIMARY KEY)")
    short = vel[vel.track_id < 2]
    res = postgis.write_postgis(pg_server, short, t3[t3.track_id < 2], lod, None, **kw)
    assert res.rows["velocities"] == 6 and "zones" not in res.rows
    tables = {
        r[0]
        for r in _q(
            pg_server,
            "SELECT table_name FROM information_schema.tables WHERE table_schema = 'tlv_rerun'",
        )
    }
    assert tables == {"velocities", "tracks", "vectors", "lod", "run_metadata", "notes"}
    assert _q(pg_server, "SELECT count(*) FROM tlv_rerun.velocities")[0][0] == 6
    assert (
        _q(
            pg_server, "SELECT count(*) FROM public.layer_styles WHERE f_table_schema = 'tlv_rerun'"
        )[0][0]
        == 3
    )  # replaced, not appended
    # a failure mid-write leaves the previous run untouched (one transaction)
    bad = short.assign(track_id=short.track_id.astype(object))
    bad.loc[bad.index[0], "track_id"] = None  # -> InputError before connecting
    with pytest.raises(InputError, match="track_id"):
        postgis.write_postgis(pg_server, bad, t3, lod, None, **kw)
    # a failure half-way (velocities..vectors already dropped, lod locked by another session)
    # rolls everything back: the previous run stays as it was
    with psycopg.connect(pg_server) as locker:
        locker.execute("LOCK TABLE tlv_rerun.lod IN ACCESS EXCLUSIVE MODE")
        dsn = pg_server + "?options=-c%20lock_timeout%3D300"
        with pytest.raises(InputError, match="nothing was written"):
            postgis.write_postgis(dsn, vel, t3, lod, val, **kw)
        locker.rollback()
    assert _q(pg_server, "SELECT count(*) FROM tlv_rerun.velocities")[0][0] == 6
    assert _q(pg_server, "SELECT count(*) FROM tlv_rerun.tracks")[0][0] == 2
    assert "n_bad" not in {
        r[0]
        for r in _q(
            pg_server,
            "SELECT column_name FROM information_"
            "schema.columns WHERE table_schema = 'tlv_rerun' "
            "AND table_name = 'velocities'",
        )
    }


def test_schema_name_and_errors(pg_server):
    t3, vel, _, _ = _frames()
    a = postgis.schema_name("Grabengufer WCAM04", velocities=vel)
    assert a == postgis.schema_name("Grabengufer WCAM04", velocities=vel.copy())
    assert a.startswith("tlv_grabengufer_wcam04_") and len(a) == len("tlv_grabengufer_wcam04_") + 12
    assert a != postgis.schema_name("Grabengufer WCAM04", velocities=vel.iloc[:-1])
    assert len(postgis.schema_name("x" * 100, "20260101T000000")) == 63
    with pytest.raises(InputError, match="schema"):
        postgis.write_postgis(pg_server, vel, t3, None, None, schema="Bad-Name")
    with pytest.raises(CRSError, match="EPSG"):
        postgis.write_postgis(pg_server, vel, t3, None, None, crs="+proj=tmerc +lat_0=46")
    port = _free_port()
    with pytest.raises(InputError, match=r"cannot connect .*\*\*\*@127\.0\.0\.1") as ei:
        postgis.write_postgis(f"postgresql://u:secret@127.0.0.1:{port}/x", vel, t3, None, None)
    assert "secret" not in str(ei.value)
    with psycopg.connect(pg_server, autocommit=True) as con:
        con.execute("CREATE DATABASE nopostgis")
    with pytest.raises(InputError, match="CREATE EXTENSION postgis"):
        postgis.write_postgis(pg_server.rsplit("/", 1)[0] + "/nopostgis", vel, t3, None, None)


QGIS_CHECK = r"""
import json, os, sys
os.environ["QT_QPA_PLATFORM"] = "offscreen"
from qgis.core import QgsApplication, QgsDataSourceUri, QgsVectorLayer
app = QgsApplication([], False)
app.initQgis()
host, port, db, user, schema = sys.argv[1:6]
uri = QgsDataSourceUri()
uri.setConnection(host, port, db, user, "")
out = {}
for name, geom in (("velocities", "geom"), ("tracks", "geom"), ("vectors", "geom"),
                   ("validation", "geom"), ("zones", "geom"), ("lod", None)):
    uri.setDataSource(schema, name, geom, "", "fid")
    lyr = QgsVectorLayer(uri.uri(False), name, "postgres")
    msg, ok = lyr.loadDefaultStyle()
    r = lyr.renderer()
    out[name] = dict(valid=lyr.isValid(), n=lyr.featureCount(), crs=lyr.crs().authid(),
                     style=ok, renderer=r.type() if r else None,
                     attr=getattr(r, "classAttribute", lambda: None)(),
                     temporal=lyr.temporalProperties().isActive())
    del lyr
print(json.dumps(out))
app.exitQgis()
"""


@pytest.mark.qgis
def test_qgis_opens_layers_styled_and_time_enabled(pg_server):
    """Debian's QGIS (child process) opens the tables through its postgres provider, with
    the default styles from public.layer_styles: graduated by v3d_m_per_day, time-enabled."""
    import importlib.util
    import sys
    from urllib.parse import urlparse

    if importlib.util.find_spec("qgis") is None:
        pytest.skip("QGIS Python bindings (Debian python3-qgis) are not importable")
    t3, vel, lod, val = _frames()
    res = postgis.write_postgis(pg_server, vel, t3, lod, val, zones=_zones(), schema="tlv_qgis")
    u = urlparse(pg_server)
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            QGIS_CHECK,
            u.hostname,
            str(u.port),
            u.path[1:],
            u.username,
            res.schema,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, QT_QPA_PLATFORM="offscreen"),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    got = __import__("json").loads(r.stdout.strip().splitlines()[-1])
    for name in ("velocities", "tracks", "vectors", "validation", "zones", "lod"):
        assert got[name]["valid"] and got[name]["n"] == res.rows[name], (name, got[name])
    for name in ("velocities", "tracks", "vectors", "validation", "zones"):
        assert got[name]["crs"] == "EPSG:2056", name
    v = got["velocities"]
    assert v["style"] and v["renderer"] == "graduatedSymbol" and v["attr"] == "v3d_m_per_day"
    assert v["temporal"] and got["tracks"]["temporal"] and got["vectors"]["temporal"]
    assert not got["zones"]["style"]  # no stored style: QGIS's default
