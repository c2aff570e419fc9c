"""The `velocities.gpkg` GeoPackage: velocity points, tracks, arrows, LoD and validation.

Layers (docs/ARCHITECTURE.md §5; all in the project CRS, default EPSG:2056):

- ``velocities`` — Point Z at the interval's start position (E, N, H), one feature per track
  per interval; ``t_start`` / ``t_end`` are real DateTime fields (stored in UTC, ``...Z``,
  as the GeoPackage standard requires) so QGIS's Temporal Controller can use them.
- ``tracks`` — LineString Z per (batch, track_id) through its valid 3D positions, with the
  mean velocity of its intervals.
- ``vectors`` — LineString Z per velocity row, from start to end position (arrows).
- ``lod`` — attribute table (no geometry).
- ``validation`` — attribute table, or Point Z at the survey point's first position when
  the frame carries ``E``/``N`` (rows without a position, e.g. "MAE", get no geometry).
- ``zones`` — optional polygons.

Layer descriptions go to ``gpkg_contents.description``; units, CRS, method, LoD rule,
software version and run settings go to ``gpkg_metadata`` (GDAL metadata, dataset and
layer level). Default QGIS styles (``styles/*.qml``) are stored in the ``layer_styles``
table (QGIS convention) with ``useAsDefault = 1`` so QGIS applies them on open.
"""

from __future__ import annotations

import json
import sqlite3
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pyproj

from .. import __version__
from ..displacements import usable_positions
from ..errors import CRSError, InputError, require_columns
from ..io_utils import atomic_path, source_date_epoch

STYLES_DIR = Path(__file__).resolve().parent.parent / "styles"

#: Velocity fields in output order with their dtype (docs/ARCHITECTURE.md §5 + DESIGN).
VELOCITY_FIELDS = {
    "track_id": "int64",
    "batch": "int64",
    "kind": "str",
    "name": "str",
    "t_start": "datetime",
    "t_end": "datetime",
    "dt_days": "float64",
    "E": "float64",
    "N": "float64",
    "H": "float64",
    "dx_m": "float64",
    "dy_m": "float64",
    "dz_m": "float64",
    "d3d_m": "float64",
    "v3d_m_per_day": "float64",
    "vh_m_per_day": "float64",
    "vz_m_per_day": "float64",
    "azimuth_deg": "float64",
    "plunge_deg": "float64",
    "zone": "str",
    "above_lod": "bool",
    "sigma_m": "float64",
    "x_px": "float64",
    "y_px": "float64",
    "outlier": "bool",
    "interpolated": "bool",
    "filled": "bool",
}
REQUIRED_VELOCITY = (
    "track_id",
    "t_start",
    "t_end",
    "E",
    "N",
    "H",
    "dx_m",
    "dy_m",
    "dz_m",
    "v3d_m_per_day",
)

LAYER_DESCRIPTIONS = {
    "velocities": "Surface velocity per track and interval; point at the interval start "
    "(E, N, H in {crs}); velocities in m/day (86 400 s), displacements in m, "
    "angles in degrees (azimuth clockwise from grid north, plunge positive down); "
    "times UTC.",
    "tracks": "Track polyline (E, N, H in {crs}) per batch and track over its valid frames, "
    "with the mean of its interval velocities (m/day).",
    "vectors": "Displacement vector per track and interval, start -> end position in {crs} "
    "(arrows); v3d in m/day, azimuth in degrees.",
    "lod": "Level of detection per zone and interval: lod_m_per_day (m/day), lod_m (m), "
    "n_points stable points used, method, warning (few points, tie fall-backs).",
    "validation": "Comparison with survey (GNSS / total station) per point, metres and m/day; "
    "the MAE row is the mean absolute error over points.",
    "zones": "Analysis zones (stable / moving) in {crs}.",
}


def check_crs(crs: str, path=None) -> None:
    """CRSError naming ``project.crs`` when ``crs`` is not a CRS pyproj knows."""
    try:
        pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise CRSError(
            f"unknown CRS {crs!r}; expected e.g. 'EPSG:2056' ({exc})", path=path, key="project.crs"
        ) from None


def to_utc(series: pd.Series, *, name: str, path=None) -> pd.Series:
    """Datetime-like column -> tz-aware UTC (naive times are an error: zone unknown)."""
    s = pd.to_datetime(series)
    if getattr(s.dt, "tz", None) is None:
        if s.notna().any():
            raise InputError(
                f"column {name!r} holds naive datetimes; expected timezone-aware times",
                path=path,
                key=name,
            )
        return s.dt.tz_localize("UTC")
    return s.dt.tz_convert("UTC")


def _typed(df: pd.DataFrame, spec: dict, path) -> pd.DataFrame:
    """Cast known columns to their output dtype; unknown extra columns are kept as they are."""
    out = pd.DataFrame(index=df.index)
    for col in df.columns:
        kind = spec.get(col)
        s = df[col]
        if kind == "datetime" or pd.api.types.is_datetime64_any_dtype(s):
            out[col] = to_utc(s, name=col, path=path)
        elif kind == "int64":
            if s.isna().any():
                raise InputError(
                    f"column {col!r} has missing values; expected integers", path=path, key=col
                )
            out[col] = s.astype("int64")
        elif kind == "float64":
            out[col] = pd.to_numeric(s, errors="coerce").astype("float64")
        elif kind == "bool":
            out[col] = s.fillna(False).astype(bool)
        elif kind == "str":
            out[col] = (
                s.astype(object).where(s.notna(), None).map(lambda v: None if v is None else str(v))
            )
        else:
            out[col] = s
    return out


def _ordered(df: pd.DataFrame, spec: dict) -> pd.DataFrame:
    first = [c for c in spec if c in df.columns]
    return df[first + [c for c in df.columns if c not in spec]]


def velocities_layer(velocities: pd.DataFrame, crs: str, path=None):
    """GeoDataFrame of Point Z at (E, N, H) with the velocity fields."""
    import geopandas as gpd
    import shapely

    require_columns(velocities, REQUIRED_VELOCITY, "velocities", path=path)
    df = _ordered(_typed(velocities.reset_index(drop=True), VELOCITY_FIELDS, path), VELOCITY_FIELDS)
    geom = shapely.points(df[["E", "N", "H"]].to_numpy(float))
    return gpd.GeoDataFrame(df, geometry=geom, crs=crs)


def vectors_layer(velocities: pd.DataFrame, crs: str, path=None):
    """GeoDataFrame of LineString Z from (E, N, H) to (E+dx, N+dy, H+dz), one per velocity."""
    import geopandas as gpd
    import shapely

    require_columns(velocities, REQUIRED_VELOCITY, "velocities", path=path)
    keep = [
        c
        for c in (
            "track_id",
            "batch",
            "kind",
            "name",
            "t_start",
            "t_end",
            "dt_days",
            "d3d_m",
            "v3d_m_per_day",
            "vh_m_per_day",
            "vz_m_per_day",
            "azimuth_deg",
            "plunge_deg",
            "zone",
            "above_lod",
            "outlier",
            "interpolated",
            "filled",
        )
        if c in velocities.columns
    ]
    v = velocities.reset_index(drop=True)
    df = _typed(v[keep], VELOCITY_FIELDS, path)
    start = v[["E", "N", "H"]].to_numpy(float)
    end = start + v[["dx_m", "dy_m", "dz_m"]].to_numpy(float)
    coords = np.stack([start, end], axis=1)  # (M, 2, 3)
    geom = shapely.linestrings(coords) if len(coords) else np.array([], dtype=object)
    return gpd.GeoDataFrame(df, geometry=geom, crs=crs)


def tracks_layer(tracks3d: pd.DataFrame, velocities: pd.DataFrame, crs: str, path=None):
    """GeoDataFrame of LineString Z per (batch, track_id) over its valid, finite positions.

    Fields: batch, track_id, kind, name, n_frames, t_start, t_end (first / last valid
    time), v3d_mean_m_per_day, vh_mean_m_per_day (mean over the track's non-outlier
    intervals; NaN without intervals), d3d_total_m (start -> end straight distance).
    Tracks with fewer than two valid positions are left out.
    """
    import geopandas as gpd
    import shapely

    t = usable_positions(tracks3d, path=path).sort_values(["batch", "track_id", "frame"])
    t = t.assign(time=to_utc(t["time"], name="time", path=path))

    vmean = None
    if velocities is not None and len(velocities) and {"batch", "track_id"} <= set(velocities):
        v = velocities
        if "outlier" in v.columns:
            v = v.loc[~v["outlier"].fillna(False).astype(bool)]
        cols = [c for c in ("v3d_m_per_day", "vh_m_per_day") if c in v.columns]
        vmean = v.groupby(["batch", "track_id"])[cols].mean()

    # one pass over the sorted rows: group boundaries, then all lines in one shapely call
    bt = t["batch"].to_numpy(np.int64)
    tid = t["track_id"].to_numpy(np.int64)
    new_group = np.ones(len(t), bool)
    new_group[1:] = (bt[1:] != bt[:-1]) | (tid[1:] != tid[:-1])
    starts = np.flatnonzero(new_group)
    sizes = np.diff(np.append(starts, len(t)))
    keep = sizes >= 2
    rows_of = np.flatnonzero(np.repeat(keep, sizes))  # rows of the tracks kept
    starts, sizes = starts[keep], sizes[keep]
    ends = starts + sizes - 1
    group = np.repeat(np.arange(len(starts)), sizes)
    xyz = t[["E", "N", "H"]].to_numpy(float)
    geoms = shapely.linestrings(xyz[rows_of], indices=group) if len(starts) else []
    first = t.iloc[starts]
    df = pd.DataFrame(
        {
            "batch": bt[starts],
            "track_id": tid[starts],
            "kind": (first["kind"].astype(str).to_numpy() if "kind" in t else None),
            "name": (
                [None if pd.isna(x) else str(x) for x in first["name"]] if "name" in t else None
            ),
            "n_frames": sizes.astype(np.int64),
            "t_start": first["time"].to_numpy(),
            "t_end": t["time"].iloc[ends].to_numpy(),
            "v3d_mean_m_per_day": np.nan,
            "vh_mean_m_per_day": np.nan,
            "d3d_total_m": np.linalg.norm(xyz[ends] - xyz[starts], axis=1),
        }
    )
    if vmean is not None and len(df):
        got = vmean.reindex(pd.MultiIndex.from_arrays([df["batch"], df["track_id"]]))
        for c in vmean.columns:
            df[c.replace("_m_per_day", "_mean_m_per_day")] = got[c].to_numpy(float)
    df["t_start"] = pd.to_datetime(df["t_start"], utc=True)
    df["t_end"] = pd.to_datetime(df["t_end"], utc=True)
    for c in ("batch", "track_id", "n_frames"):
        df[c] = df[c].astype("int64")
    return gpd.GeoDataFrame(
        df, geometry=geoms if len(starts) else np.array([], dtype=object), crs=crs
    )


#: Columns an empty lod / validation table still gets (so the layer exists with its schema).
TABLE_SCHEMAS = {
    "lod": {
        "zone": "str",
        "interval": "str",
        "t_start": "datetime",
        "t_end": "datetime",
        "lod_m_per_day": "float64",
        "lod_m": "float64",
        "n_points": "int64",
        "method": "str",
        "warning": "str",
    },
    "validation": {
        "point_id": "str",
        "source": "str",
        "n_epochs": "int64",
        "first": "datetime",
        "last": "datetime",
        "sd_line_ref_m": "float64",
        "sd_line_img_m": "float64",
        "diff_x_m": "float64",
        "diff_y_m": "float64",
        "diff_z_m": "float64",
        "diff_total_m": "float64",
        "diff_direction_deg": "float64",
        "centroid_offset_m": "float64",
        "v_ref_m_per_day": "float64",
        "v_img_m_per_day": "float64",
    },
}


def _empty_with_schema(name: str) -> pd.DataFrame:
    cols = {}
    for c, kind in TABLE_SCHEMAS[name].items():
        cols[c] = (
            pd.Series([], dtype="datetime64[ms, UTC]")
            if kind == "datetime"
            else pd.Series([], dtype=object if kind == "str" else kind)
        )
    return pd.DataFrame(cols)


def _plain_table(df: pd.DataFrame, path, name: str) -> pd.DataFrame:
    """Attribute table with tz-aware datetimes in UTC and string-like objects as str.
    An empty frame (no rows) gets the stable schema of ``TABLE_SCHEMAS[name]``."""
    if len(df) == 0 and name in TABLE_SCHEMAS:
        base = _empty_with_schema(name)
        extra = [c for c in df.columns if c not in base.columns]
        return pd.concat([base, pd.DataFrame(columns=extra)], axis=1) if extra else base
    out = df.reset_index(drop=True).copy()
    for c in out.columns:
        s = out[c]
        if pd.api.types.is_datetime64_any_dtype(s):
            out[c] = to_utc(s, name=c, path=path)
        elif s.dtype == object:
            if s.map(lambda x: isinstance(x, (pd.Timestamp, datetime))).any():
                out[c] = to_utc(pd.to_datetime(s, utc=False), name=c, path=path)
            else:
                out[c] = s.map(_scalar)
    return out


def _scalar(x):
    """Object-column cell -> None / str / int / float / bool (numpy scalars unwrapped)."""
    if isinstance(x, np.generic):
        x = x.item()
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return None
    return x if isinstance(x, (str, int, float, bool)) else str(x)


def validation_layer(validation: pd.DataFrame, crs: str, path=None):
    """Validation rows: a point layer (Point Z at first position) when E/N are given, else a
    plain table. Position columns tried: ``E``/``N``/``H`` then
    ``E_first``/``N_first``/``H_first``."""
    import geopandas as gpd
    import shapely

    df = _plain_table(validation, path, "validation")
    for e, n, h in (("E", "N", "H"), ("E_first", "N_first", "H_first")):
        if e in df.columns and n in df.columns:
            z = df[h] if h in df.columns else pd.Series(0.0, index=df.index)
            xyz = np.column_stack(
                [
                    pd.to_numeric(df[e], errors="coerce"),
                    pd.to_numeric(df[n], errors="coerce"),
                    pd.to_numeric(z, errors="coerce").fillna(0.0),
                ]
            )
            geom = np.array(
                [shapely.Point(*p) if np.isfinite(p[:2]).all() else None for p in xyz], dtype=object
            )
            return gpd.GeoDataFrame(df, geometry=geom, crs=crs)
    return df


def _load_style(name: str) -> str | None:
    p = STYLES_DIR / f"{name}.qml"
    return p.read_text(encoding="utf-8") if p.exists() else None


def _metadata_strings(metadata: dict | None) -> dict[str, str]:
    out = {}
    for k, v in (metadata or {}).items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(v, default=str, sort_keys=True)
    return out


def file_timestamp(velocities: pd.DataFrame | None = None) -> datetime:
    """Deterministic time stamp (UTC) for the GeoPackage's bookkeeping fields
    (``gpkg_contents.last_change``, ``gpkg_metadata_reference.timestamp``,
    ``layer_styles.update_time``), so two runs on the same inputs write identical bytes:
    ``SOURCE_DATE_EPOCH`` (unix s) when set, else the end of the data (latest ``t_end``),
    else 1970-01-01."""
    sde = source_date_epoch()
    if sde is not None:
        return sde
    if velocities is not None and "t_end" in velocities and len(velocities):
        t = pd.to_datetime(velocities["t_end"], utc=True).max()
        if pd.notna(t):
            return t.to_pydatetime().replace(microsecond=0)
    return datetime(1970, 1, 1, tzinfo=UTC)


def _write_layer_styles(
    gpkg: Path, styles: dict[str, tuple[str, str]], now: datetime | None = None
) -> None:
    """Append QGIS ``layer_styles`` rows (layer -> (geometry column, QML)) via pyogrio so the
    table is registered in gpkg_contents (QGIS reads it through OGR). ``now``: the
    ``update_time`` written (default :func:`file_timestamp`)."""
    import pyogrio

    now = now or file_timestamp()
    rows = [
        {
            "f_table_catalog": "",
            "f_table_schema": "",
            "f_table_name": layer,
            "f_geometry_column": geomcol,
            "styleName": f"{layer} (timelapse-velocity)",
            "styleQML": qml,
            "styleSLD": "",
            "useAsDefault": True,
            "description": f"Default style shipped with timelapse-velocity {__version__}",
            "owner": "timelapse-velocity",
            "ui": None,
            "update_time": now,
        }
        for layer, (geomcol, qml) in styles.items()
    ]
    df = pd.DataFrame(rows)
    df["update_time"] = pd.to_datetime(df["update_time"], utc=True)
    df["ui"] = df["ui"].astype(object)
    pyogrio.write_dataframe(
        df,
        gpkg,
        layer="layer_styles",
        driver="GPKG",
        layer_options={"FID": "id", "DESCRIPTION": "QGIS layer styles"},
    )


def write_gpkg(
    path,
    velocities: pd.DataFrame,
    tracks3d: pd.DataFrame,
    lod: pd.DataFrame,
    validation: pd.DataFrame | None,
    *,
    crs: str = "EPSG:2056",
    metadata: dict | None = None,
    zones=None,
) -> Path:
    """Write ``velocities.gpkg`` (layers above) atomically; returns the path.

    ``velocities`` / ``tracks3d`` / ``lod`` / ``validation``: the pipeline frames (DESIGN);
    E, N, H in ``crs`` (metres). ``metadata``: dict stored as dataset metadata (software
    version, project, CRS, LoD rule, registration RMSE, settings); non-string values are
    JSON-encoded. ``zones``: optional GeoDataFrame of polygons (reprojected to ``crs``).
    """
    import pyogrio

    path = Path(path)
    check_crs(crs, path)
    meta = {
        "software": "timelapse-velocity",
        "software_version": __version__,
        "crs": crs,
        "units": "m, m/day (86400 s), degrees; times UTC",
        **_metadata_strings(metadata),
    }
    layers: list[tuple[str, object, str | None]] = []  # (name, frame, style name)
    layers.append(("velocities", velocities_layer(velocities, crs, path), "velocities"))
    layers.append(("tracks", tracks_layer(tracks3d, velocities, crs, path), "tracks"))
    layers.append(("vectors", vectors_layer(velocities, crs, path), "vectors"))
    if lod is not None:
        layers.append(("lod", _plain_table(lod, path, "lod"), None))
    if validation is not None:
        layers.append(("validation", validation_layer(validation, crs, path), None))
    if zones is not None:
        z = zones if zones.crs is not None else zones.set_crs(crs)
        layers.append(("zones", z.to_crs(crs), None))

    stamp = file_timestamp(velocities)
    # GDAL stamps gpkg_contents / gpkg_metadata_reference with the wall clock unless told
    pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": stamp.strftime("%Y-%m-%dT%H:%M:%S.000Z")})
    try:
        _write_layers(path, layers, meta, crs, stamp)
    finally:
        pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": None})
    return path


def _write_layers(path: Path, layers, meta: dict, crs: str, stamp: datetime) -> None:
    import pyogrio

    with atomic_path(path) as tmp:
        geomcols = {}
        for i, (name, frame, _) in enumerate(layers):
            is_geo = hasattr(frame, "geometry") and getattr(frame, "_geometry_column_name", None)
            opts = {"DESCRIPTION": LAYER_DESCRIPTIONS.get(name, name).format(crs=crs)}
            layer_md = {
                "description": opts["DESCRIPTION"],
                "crs": crs,
                "software_version": __version__,
            }
            if name == "lod" and "lod_rule" in meta:
                layer_md["lod_rule"] = meta["lod_rule"]
            kw = {}
            if i == 0:
                kw["dataset_metadata"] = meta
            if is_geo and name in ("velocities", "vectors", "tracks"):
                kw["geometry_type"] = {"velocities": "Point Z"}.get(name, "LineString Z")
            pyogrio.write_dataframe(
                frame,
                tmp,
                layer=name,
                driver="GPKG",
                layer_options=opts,
                layer_metadata=layer_md,
                use_arrow=True,
                **kw,
            )
            if is_geo:
                geomcols[name] = pyogrio.read_info(tmp, layer=name)["geometry_name"] or "geom"
        styles = {}
        for name, _, style in layers:
            qml = _load_style(style) if style else None
            if qml is not None:
                styles[name] = (geomcols.get(name, "geom"), qml)
        if styles:
            _write_layer_styles(tmp, styles, stamp)
        _stamp_contents(tmp)


def _stamp_contents(gpkg: Path) -> None:
    """Make sure every gpkg_contents row has a description (sqlite3, after GDAL closed)."""
    con = sqlite3.connect(gpkg)
    try:
        con.execute(
            "UPDATE gpkg_contents SET description = table_name "
            "WHERE description IS NULL OR description = ''"
        )
        con.commit()
    finally:
        con.close()
