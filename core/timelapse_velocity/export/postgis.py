"""PostGIS export (``[export] postgis = "postgresql://user@host:port/db"``).

Writes the layers of ``velocities.gpkg`` (same builders, same fields, same row order) into
one schema per run of a PostgreSQL + PostGIS database, for monitoring offices that keep
their data there:

- ``velocities`` — ``geometry(PointZ, <srid>)``; ``tracks`` / ``vectors`` —
  ``geometry(LineStringZ, <srid>)``; ``validation`` — ``geometry(PointZ)`` when the frame has
  E/N, else a plain table; ``lod`` — plain table; ``zones`` — polygons (optional);
  ``run_metadata`` — key / value (units, CRS, software version, run settings).
- Every table has ``fid bigint PRIMARY KEY`` (1..n, the GeoPackage's feature ids), a GIST
  index on ``geom``, B-tree indexes on ``t_start`` / ``t_end`` / ``track_id`` where present,
  ``timestamptz`` time columns (UTC instants), NULL for NaN, and the layer description as
  ``COMMENT ON TABLE``. The SRID is the EPSG code of ``crs`` (default 2056, LV95).
- The default QGIS styles (``styles/*.qml``) go to ``public.layer_styles`` (QGIS's own table,
  created when absent) with ``useAsDefault``, so QGIS opens the layers styled and
  time-enabled; when that table cannot be written (no CREATE right on ``public``) the data
  is still written and the styles are skipped (reported in the result).

Atomic: one transaction (plus an advisory lock on the schema name); a rerun drops and
recreates the schema's tables of this module, other tables in the schema are left alone.
Needs ``psycopg`` 3 (``pip install "psycopg[binary]"``).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np
import pandas as pd
import pyproj

from .. import __version__
from ..errors import CRSError, DependencyError, InputError
from . import gpkg as _gpkg

KEY = "export.postgis"
#: Every table this module writes (dropped on rerun, also when not written this time).
TABLES = ("velocities", "tracks", "vectors", "lod", "validation", "zones", "run_metadata")
#: Geometry type per layer (PostGIS typmod); zones: from the data.
GEOMETRY_TYPES = dict(
    velocities="PointZ", tracks="LineStringZ", vectors="LineStringZ", validation="PointZ"
)
STYLED = ("velocities", "tracks", "vectors")
_TIME_INDEX = ("t_start", "t_end", "track_id", "point_id", "zone")

#: QGIS's layer_styles table (QgsPostgresProvider DDL, QGIS 3.x).
LAYER_STYLES_DDL = (
    "CREATE TABLE IF NOT EXISTS public.layer_styles (id SERIAL PRIMARY KEY, "
    "f_table_catalog varchar, f_table_schema varchar, f_table_name varchar, "
    "f_geometry_column varchar, styleName text, styleQML xml, styleSLD xml, "
    "useAsDefault boolean, description text, owner varchar(63) DEFAULT CURRENT_USER, "
    "ui xml, update_time timestamp DEFAULT CURRENT_TIMESTAMP, type varchar)"
)


@dataclass
class PostgisResult:
    """What :func:`write_postgis` wrote: schema, rows per table, SRID, styles stored."""

    schema: str
    srid: int
    rows: dict[str, int] = field(default_factory=dict)
    styles: bool = False
    note: str = ""


def _psycopg():
    try:
        import psycopg
    except ImportError:
        raise DependencyError(
            f'PostGIS export needs psycopg 3: pip install "psycopg[binary]" (key {KEY})'
        ) from None
    return psycopg


def redact(dsn: str) -> str:
    """The DSN without its password (for messages)."""
    s = re.sub(r"(postgres(?:ql)?://[^:/@]*):[^@/]*@", r"\1:***@", dsn)
    return re.sub(r"(password\s*=\s*)\S+", r"\1***", s)


def schema_name(
    project: str | None, run_id: str | None = None, velocities: pd.DataFrame | None = None
) -> str:
    """Default schema: ``tlv_<project>_<run id>`` in [a-z0-9_], at most 63 characters.

    ``run_id``: e.g. the first characters of the export stage's fingerprint, or a time stamp
    ``YYYYMMDDTHHMMSS``; None -> 12 hex digits of a hash of the velocities frame (same data,
    same schema, so a rerun replaces it)."""
    slug = re.sub(r"[^a-z0-9]+", "_", (project or "run").lower()).strip("_") or "run"
    if run_id is None:
        h = hashlib.sha256()
        if velocities is not None and len(velocities):
            h.update(
                pd.util.hash_pandas_object(velocities.reset_index(drop=True), index=False)
                .to_numpy()
                .tobytes()
            )
            h.update(",".join(map(str, velocities.columns)).encode())
        run_id = h.hexdigest()[:12]
    rid = re.sub(r"[^a-z0-9]+", "_", str(run_id).lower()).strip("_")
    base = f"tlv_{slug}"[: 62 - len(rid)]
    return f"{base}_{rid}"


def check_schema(schema: str) -> str:
    """InputError unless ``schema`` is a plain lower-case identifier (no quoting surprises)."""
    if not re.fullmatch(r"[a-z_][a-z0-9_]{0,62}", schema or "") or schema.startswith("pg_"):
        raise InputError(
            f"schema {schema!r} is not a valid schema name; expected lower-case "
            "letters, digits and '_', starting with a letter, at most 63 characters "
            "and not 'pg_...'",
            key="export.postgis_schema",
        )
    return schema


def srid_of(crs: str) -> int:
    """EPSG code of ``crs`` (CRSError when it has none)."""
    _gpkg.check_crs(crs)
    code = pyproj.CRS.from_user_input(crs).to_epsg()
    if code is None:
        raise CRSError(
            f"CRS {crs!r} has no EPSG code; PostGIS export needs an SRID (e.g. 'EPSG:2056')",
            key="project.crs",
        )
    return int(code)


# ----------------------------------------------------------------- column typing


def _sql_type(s: pd.Series) -> str:
    if pd.api.types.is_bool_dtype(s):
        return "boolean"
    if pd.api.types.is_integer_dtype(s):
        return "bigint"
    if pd.api.types.is_float_dtype(s):
        return "double precision"
    if pd.api.types.is_datetime64_any_dtype(s):
        return "timestamptz" if getattr(s.dt, "tz", None) is not None else "timestamp"
    vals = [v for v in s if v is not None and not (isinstance(v, float) and np.isnan(v))]
    if vals and all(isinstance(v, (bool, np.bool_)) for v in vals):
        return "boolean"
    if vals and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in vals):
        return "bigint"
    if vals and all(
        isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in vals
    ):
        return "double precision"
    return "text"


def _cells(s: pd.Series, sql_type: str) -> list:
    """Column -> Python values for COPY (NaN / NaT -> None, numpy scalars unwrapped)."""
    if sql_type in ("timestamptz", "timestamp"):
        return [None if pd.isna(v) else v.to_pydatetime() for v in s]
    out = []
    for v in s.tolist():
        if isinstance(v, np.generic):
            v = v.item()
        if v is None or (isinstance(v, float) and np.isnan(v)) or v is pd.NaT:
            out.append(None)
        elif sql_type == "boolean":
            out.append(bool(v))
        elif sql_type == "bigint":
            out.append(int(v))
        elif sql_type == "double precision":
            out.append(float(v))
        elif isinstance(v, (pd.Timestamp, datetime)):
            out.append(v.isoformat())
        elif isinstance(v, (dict, list, tuple)):
            out.append(json.dumps(v, default=str))
        else:
            out.append(str(v))
    return out


def _zones_type(geoms) -> tuple[str, object]:
    """PostGIS type for the zones polygons (Multi- when mixed) and the geometries to write."""
    import shapely

    g = np.asarray(geoms, dtype=object)
    present = [x for x in g if x is not None and not x.is_empty]
    types = {x.geom_type for x in present}
    z = "Z" if any(x.has_z for x in present) else ""
    if types <= {"Polygon"} and types:
        return "Polygon" + z, g
    if types <= {"Polygon", "MultiPolygon"} and types:
        return "MultiPolygon" + z, np.array(
            [
                None
                if x is None
                else (shapely.MultiPolygon([x]) if x.geom_type == "Polygon" else x)
                for x in g
            ],
            dtype=object,
        )
    return "Geometry", g


def _ewkb_hex(geoms, srid: int) -> list:
    """Geometries -> hex EWKB with the SRID (None for missing / empty), vectorised."""
    import shapely

    g = np.asarray(geoms, dtype=object)
    missing = np.array([x is None for x in g], dtype=bool)
    if len(g) and not missing.all():
        g = g.copy()
        g[missing] = shapely.Point()  # placeholder, written as NULL
        missing |= shapely.is_empty(g)
        hexes = shapely.to_wkb(shapely.set_srid(g, srid), hex=True, include_srid=True)
    else:
        hexes = np.full(len(g), None, dtype=object)
    return [None if m else h for h, m in zip(hexes.tolist(), missing)]


# ----------------------------------------------------------------- layers


def build_layers(velocities, tracks3d, lod, validation, *, crs: str, zones=None):
    """The GeoPackage's layers as (name, attribute frame, geometries or None, geometry type),
    built with the same functions as :func:`timelapse_velocity.export.gpkg.write_gpkg`."""
    layers = []

    def add(name, frame, gtype=None):
        if hasattr(frame, "geometry") and getattr(frame, "_geometry_column_name", None):
            geoms = np.asarray(frame.geometry.values, dtype=object)
            attrs = pd.DataFrame(frame.drop(columns=frame._geometry_column_name))
            if name == "zones":
                gtype, geoms = _zones_type(geoms)
            layers.append((name, attrs, geoms, gtype or "Geometry"))
        else:
            layers.append((name, pd.DataFrame(frame), None, None))

    add("velocities", _gpkg.velocities_layer(velocities, crs), "PointZ")
    add("tracks", _gpkg.tracks_layer(tracks3d, velocities, crs), "LineStringZ")
    add("vectors", _gpkg.vectors_layer(velocities, crs), "LineStringZ")
    if lod is not None:
        add("lod", _gpkg._plain_table(lod, None, "lod"))
    if validation is not None:
        add("validation", _gpkg.validation_layer(validation, crs), "PointZ")
    if zones is not None:
        z = zones if zones.crs is not None else zones.set_crs(crs)
        add("zones", z.to_crs(crs))
    return layers


def _connect(dsn: str):
    psycopg = _psycopg()
    try:
        return psycopg.connect(dsn, autocommit=False, connect_timeout=15)
    except psycopg.Error as exc:
        raise InputError(
            f"cannot connect to PostgreSQL at {redact(dsn)!r}: "
            f"{str(exc).strip()}; expected a reachable server and a DSN like "
            "'postgresql://user@host:5432/db'",
            key=KEY,
        ) from None


def _check_postgis(cur, dsn: str, srid: int) -> None:
    cur.execute("SELECT extversion FROM pg_extension WHERE extname = 'postgis'")
    if cur.fetchone() is None:
        raise InputError(
            f"database {redact(dsn)!r} has no PostGIS extension; expected "
            "'CREATE EXTENSION postgis;' run once by the database owner",
            key=KEY,
        )
    cur.execute("SELECT 1 FROM spatial_ref_sys WHERE srid = %s", (srid,))
    if cur.fetchone() is None:
        raise CRSError(
            f"SRID {srid} is not in spatial_ref_sys of {redact(dsn)!r}", key="project.crs"
        )


def _create_table(cur, schema, name, attrs, geoms, gtype, srid, description) -> int:
    from psycopg import sql

    types = {c: _sql_type(attrs[c]) for c in attrs.columns}
    cols = [sql.SQL("fid bigint PRIMARY KEY")]
    cols += [sql.SQL("{} {}").format(sql.Identifier(c), sql.SQL(t)) for c, t in types.items()]
    if geoms is not None:
        cols.append(sql.SQL("geom geometry({}, {})").format(sql.SQL(gtype), sql.Literal(srid)))
    table = sql.Identifier(schema, name)
    cur.execute(sql.SQL("CREATE TABLE {} ({})").format(table, sql.SQL(", ").join(cols)))
    names = ["fid", *types] + (["geom"] if geoms is not None else [])
    columns = [list(range(1, len(attrs) + 1))]
    columns += [_cells(attrs[c], t) for c, t in types.items()]
    if geoms is not None:
        columns.append(_ewkb_hex(geoms, srid))
    copy_sql = sql.SQL("COPY {} ({}) FROM STDIN").format(
        table, sql.SQL(", ").join(map(sql.Identifier, names))
    )
    with cur.copy(copy_sql) as cp:
        for row in zip(*columns):
            cp.write_row(row)
    if geoms is not None:
        cur.execute(
            sql.SQL("CREATE INDEX {} ON {} USING GIST (geom)").format(
                sql.Identifier(f"{name}_geom_gist"), table
            )
        )
    for c in _TIME_INDEX:
        if c in types:
            cur.execute(
                sql.SQL("CREATE INDEX {} ON {} ({})").format(
                    sql.Identifier(f"{name}_{c}_idx"), table, sql.Identifier(c)
                )
            )
    cur.execute(sql.SQL("COMMENT ON TABLE {} IS {}").format(table, sql.Literal(description)))
    return len(attrs)


def _write_styles(cur, schema: str, written: list[str]) -> None:
    cur.execute(LAYER_STYLES_DDL)
    cur.execute("SELECT current_database()")
    catalog = cur.fetchone()[0]
    names = [n for n in STYLED if n in written]
    cur.execute(
        "DELETE FROM public.layer_styles WHERE f_table_catalog = %s AND "
        "f_table_schema = %s AND f_table_name = ANY(%s)",
        (catalog, schema, names),
    )
    for name in names:
        qml = _gpkg._load_style(name)
        if qml is None:
            continue
        cur.execute(
            "INSERT INTO public.layer_styles (f_table_catalog, f_table_schema, f_table_name, "
            "f_geometry_column, styleName, styleQML, styleSLD, useAsDefault, description, ui) "
            "VALUES (%s, %s, %s, 'geom', %s, XMLPARSE(DOCUMENT %s), NULL, true, %s, NULL)",
            (
                catalog,
                schema,
                name,
                f"{name} (timelapse-velocity)",
                _strip_doctype(qml),
                f"Default style shipped with timelapse-velocity {__version__}",
            ),
        )


def _strip_doctype(qml: str) -> str:
    """QML without ``<!DOCTYPE qgis ...>`` (PostgreSQL's xml type rejects external DTDs)."""
    return re.sub(r"<!DOCTYPE[^>]*>\s*", "", qml, count=1)


def write_postgis(
    dsn: str,
    velocities: pd.DataFrame,
    tracks3d: pd.DataFrame,
    lod: pd.DataFrame | None,
    validation: pd.DataFrame | None,
    *,
    crs: str = "EPSG:2056",
    metadata: dict | None = None,
    zones=None,
    schema: str | None = None,
    run_id: str | None = None,
    styles: bool = True,
) -> PostgisResult:
    """Write the GeoPackage layers into PostGIS schema ``schema`` in one transaction.

    ``dsn``: libpq URI or key=value string. Frames: the pipeline frames (DESIGN), E/N/H in
    ``crs`` (metres, its EPSG code becomes the SRID). ``schema``: None ->
    :func:`schema_name` (``metadata["project"]`` + ``run_id``). ``metadata``: stored in
    ``run_metadata`` (non-strings JSON-encoded). ``styles``: also store the QGIS default styles
    in ``public.layer_styles``. Raises InputError (connection / database problems, message
    with the password hidden), CRSError, DependencyError (no psycopg).
    """
    psycopg = _psycopg()
    from psycopg import sql

    srid = srid_of(crs)
    project = (metadata or {}).get("project")
    schema = check_schema(schema or schema_name(project, run_id, velocities))
    layers = build_layers(velocities, tracks3d, lod, validation, crs=crs, zones=zones)
    meta = {
        "software": "timelapse-velocity",
        "software_version": __version__,
        "crs": crs,
        "srid": str(srid),
        "units": "m, m/day (86400 s), degrees; times UTC",
        **_gpkg._metadata_strings(metadata),
    }
    result = PostgisResult(schema=schema, srid=srid)
    con = _connect(dsn)
    try:
        with con.cursor() as cur:
            _check_postgis(cur, dsn, srid)
            cur.execute("SELECT pg_advisory_xact_lock(hashtext(%s))", (f"tlv:{schema}",))
            cur.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(sql.Identifier(schema)))
            cur.execute(
                sql.SQL("COMMENT ON SCHEMA {} IS {}").format(
                    sql.Identifier(schema),
                    sql.Literal(
                        f"timelapse-velocity {__version__} run of {project or 'a project'}"
                    ),
                )
            )
            for name in TABLES:
                cur.execute(
                    sql.SQL("DROP TABLE IF EXISTS {} CASCADE").format(sql.Identifier(schema, name))
                )
            for name, attrs, geoms, gtype in layers:
                desc = _gpkg.LAYER_DESCRIPTIONS.get(name, name).format(crs=crs)
                result.rows[name] = _create_table(
                    cur, schema, name, attrs, geoms, gtype, srid, desc
                )
            md = pd.DataFrame({"key": list(meta), "value": list(meta.values())})
            cur.execute(
                sql.SQL("CREATE TABLE {} (key text PRIMARY KEY, value text)").format(
                    sql.Identifier(schema, "run_metadata")
                )
            )
            with cur.copy(
                sql.SQL("COPY {} (key, value) FROM STDIN").format(
                    sql.Identifier(schema, "run_metadata")
                )
            ) as cp:
                for row in md.itertuples(index=False):
                    cp.write_row(tuple(row))
            cur.execute(
                sql.SQL("COMMENT ON TABLE {} IS {}").format(
                    sql.Identifier(schema, "run_metadata"),
                    sql.Literal("Run metadata: units, CRS, method, software version, settings"),
                )
            )
            result.rows["run_metadata"] = len(md)
            if styles:
                cur.execute("SAVEPOINT tlv_styles")
                try:
                    _write_styles(cur, schema, list(result.rows))
                    cur.execute("RELEASE SAVEPOINT tlv_styles")
                    result.styles = True
                except psycopg.Error as exc:
                    cur.execute("ROLLBACK TO SAVEPOINT tlv_styles")
                    result.note = (
                        "QGIS styles not stored in public.layer_styles: "
                        f"{str(exc).strip().splitlines()[0]}"
                    )
        con.commit()
    except psycopg.Error as exc:
        con.rollback()
        raise InputError(
            f"writing schema {schema!r} to {redact(dsn)!r} failed, nothing was "
            f"written: {str(exc).strip()}",
            key=KEY,
        ) from None
    finally:
        con.close()
    return result
