"""Kinematics: displacements and velocities of back-projected tracks, zones, LoD, accuracy.

Input ``tracks3d``: one row per track per frame of its batch, columns batch, track_id, kind,
name, frame, time (tz-aware), x, y (reference-frame px), E, N, H (m, project CRS, NaN when
not back-projected), range_m, sigma_m (expected 3D error, m), valid. Output velocities are
m/day (86 400 s), displacements metres, angles degrees; one row per track per interval
between consecutive frames of its batch (or ``interval_frames`` apart) where both ends are
valid. The tuning is a :class:`~.velocity_options.VelocityOptions`.

Level of detection (LoD): from |v3d| of the tracks in the ``stable`` zone, per interval and
over all intervals, by ``lod_rule``: ``"p95"`` (95th percentile, default), ``"mean2sd"``
(mean + k sd), ``"mad"`` (median + k * 1.4826 MAD) or ``"mean"`` (mean |v|; with
``outlier_rule="iqr25"`` it reproduces the published Grabengufer LoDs of ~0.007-0.01 m/day
from the authors' points, where p95 gives 0.03-0.05). Outliers (``outlier_rule``) follow the
authors' IQR rules per zone and interval and are left out of the LoD.

No rule collapses on tied data (quantised points: many identical |v|, e.g. exact zeros):
where the quartiles tie (IQR = 0) the outlier fences and the ``mad`` scale come from the
next wider quantile pair that does not tie (:func:`robust_spread`); a rule that still gives
0 while some values are not 0 takes the smallest non-zero |v| (the data's resolution). Such
fall-backs and intervals with fewer than ``MIN_RELIABLE_LOD_POINTS`` points are logged and
named in the lod table's ``warning`` column. ``lod_ground = "outside_moving"`` takes the
LoD from all tracks outside the non-stable polygons.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np
import pandas as pd

from .displacements import SECONDS_PER_DAY, displacement_intervals
from .errors import InputError
from .velocity_coherence import incoherent_velocities
from .velocity_options import VelocityOptions
from .zones import STABLE, UNASSIGNED, assign_zones, derive_zones, label_points

log = logging.getLogger(__name__)

LOD_RULES = ("p95", "mean2sd", "mad", "mean")
OUTLIER_RULES = (None, "iqr25", "iqr10")
#: [kinematics] lod_ground: the LoD from tracks in ``stable`` polygons, or from all tracks
#: outside the polygons of other zones (stable and unassigned ground alike).
LOD_GROUNDS = ("stable", "outside_moving")
#: fewer stable points than this in an interval -> the interval uses the overall LoD.
MIN_LOD_POINTS = 5
#: fewer stable points than this -> the LoD is computed but flagged as uncertain (warning).
MIN_RELIABLE_LOD_POINTS = 30
#: percentile pairs tried in turn where the quartiles tie (:func:`robust_spread`).
QUANTILE_PAIRS = ((25, 75), (10, 90), (5, 95), (2.5, 97.5), (1, 99), (0, 100))


@dataclass
class Kinematics:
    """Result of :func:`compute_velocities`.

    velocities: one row per track per interval (columns in :func:`compute_velocities`);
    lod: zone, interval, t_start, t_end, lod_m_per_day, lod_m, n_points (stable points
    used, outliers left out), method, warning (text, "" when none: fewer than
    MIN_RELIABLE_LOD_POINTS points, a tie fall-back);
    track_summary: one row per track; settings: rules and counts used; zones: the polygons
    used (GeoDataFrame; derived ones carry ``derived=True``) or None; accuracy: the
    theoretical accuracy per zone (:func:`accuracy_table`).
    """

    velocities: pd.DataFrame
    lod: pd.DataFrame
    track_summary: pd.DataFrame
    settings: dict = field(default_factory=dict)
    zones: object = None
    #: theoretical accuracy by zone (:func:`accuracy_table`), one row per zone + "all".
    accuracy: pd.DataFrame | None = None


def interval_label(t_start, t_end) -> str:
    """ISO 8601 interval ``"t_start/t_end"`` (with offsets)."""
    return f"{pd.Timestamp(t_start).isoformat()}/{pd.Timestamp(t_end).isoformat()}"


def robust_spread(
    v: np.ndarray, lo_q: float = 25, hi_q: float = 75
) -> tuple[float, float, float, tuple[float, float]]:
    """Quantile range of ``v`` that a tie cannot collapse -> (q_lo, q_hi, spread, pair).

    ``spread`` = Q_hi - Q_lo of the finite values for the percentile ``pair`` (lo_q, hi_q).
    Where the two quantiles tie (more than ``hi_q - lo_q`` % of the values identical, e.g.
    quantised points that did not move) the next wider pair of ``QUANTILE_PAIRS`` is used
    (25/75 -> 10/90, the authors' second rule -> 5/95 -> 2.5/97.5 -> 1/99 -> 0/100) and
    ``pair`` says which. All values identical: spread 0. Empty: NaNs.
    """
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan"), float("nan"), (lo_q, hi_q)
    pairs = [(lo_q, hi_q)] + [p for p in QUANTILE_PAIRS if p[0] < lo_q]
    for pair in pairs:
        q_lo, q_hi = np.percentile(v, pair)
        if q_hi > q_lo:
            break
    return float(q_lo), float(q_hi), float(q_hi - q_lo), pair


def normal_sd(spread: float, pair: tuple[float, float]) -> float:
    """Normal-equivalent standard deviation of a quantile range ``spread`` between the
    percentiles ``pair`` (e.g. IQR / 1.349 for (25, 75)); the range itself for (0, 100)."""
    lo, hi = pair
    if lo <= 0 or hi >= 100:
        return float(spread)
    z = NormalDist()
    return float(spread / (z.inv_cdf(hi / 100) - z.inv_cdf(lo / 100)))


def lod_estimate(
    v: np.ndarray, rule: str = "p95", k: float = 2.0, *, resolution_from: np.ndarray | None = None
) -> tuple[float, list[str]]:
    """Level of detection (m/day) from stable-area velocities ``v`` (m/day) by ``rule``
    -> (lod, warnings).

    ``mad`` = median + k * 1.4826 MAD; where the MAD is 0 (over half the values tied) the
    scale is the normal-equivalent sd (:func:`normal_sd`) of the first quantile pair that
    does not tie (:func:`robust_spread`). Any rule that gives 0 while there are non-zero
    values (e.g. p95 with > 95 % exact zeros) returns the smallest non-zero |v| instead
    (the data's resolution), taken from ``resolution_from`` when given (e.g. the values
    before outliers were left out). Warnings (text) name each fall-back, fewer than
    MIN_RELIABLE_LOD_POINTS values and all values identical.
    """
    if rule not in LOD_RULES:
        raise InputError(
            f"unknown LoD rule {rule!r}; expected one of {LOD_RULES}", key="kinematics.lod_rule"
        )
    v = np.abs(np.asarray(v, dtype=float))
    v = v[np.isfinite(v)]
    notes: list[str] = []
    if v.size == 0:
        return float("nan"), ["no stable point"]
    if v.size < MIN_RELIABLE_LOD_POINTS:
        notes.append(f"only {v.size} stable points (< {MIN_RELIABLE_LOD_POINTS}): LoD uncertain")
    if rule == "p95":
        lod = float(np.percentile(v, 95))
    elif rule == "mean2sd":
        lod = float(v.mean() + k * (v.std(ddof=1) if v.size > 1 else 0.0))
    elif rule == "mean":
        lod = float(v.mean())
    else:
        med = float(np.median(v))
        scale = 1.4826 * float(np.median(np.abs(v - med)))
        if scale <= 0:
            _, _, spread, pair = robust_spread(v)
            scale = normal_sd(spread, pair)
            if scale > 0:
                notes.append(f"MAD = 0 (tied values): scale from Q{pair[0]:g}-Q{pair[1]:g}")
        lod = med + k * scale
    ref = v if resolution_from is None else np.abs(np.asarray(resolution_from, float))
    ref = ref[np.isfinite(ref)]
    if lod <= 0 and ref.size and ref.max() > 0:
        lod = float(ref[ref > 0].min())
        notes.append(f"{rule} gave 0 (tied values): the smallest non-zero |v| is used")
    elif v.max() == v.min():
        notes.append(
            f"all {v.size} stable velocities identical ({v[0]:.4g} m/day): no noise to measure"
        )
    return lod, notes


def lod_value(v: np.ndarray, rule: str = "p95", k: float = 2.0) -> float:
    """Level of detection (m/day) from stable-area velocities ``v`` (m/day) by ``rule``
    (:func:`lod_estimate` without its warnings)."""
    return lod_estimate(v, rule, k)[0]


def outlier_mask(v: np.ndarray, rule: str | None) -> np.ndarray:
    """True where ``v`` is an outlier by the authors' IQR rule -> (N,) bool.

    ``"iqr25"``: outside [Q25 - 1.5 (Q75 - Q25), Q75 + 1.5 (Q75 - Q25)];
    ``"iqr10"``: outside [Q10 - 1.5 (Q90 - Q10), Q90 + 1.5 (Q90 - Q10)]; None: none.
    Where the quantiles tie (IQR = 0) the next wider pair that does not is used
    (:func:`robust_spread`: iqr25 -> Q10/Q90 -> Q5/Q95 ...), so a tie cannot mark every
    other value an outlier. Fewer than 4 finite values: no outliers.
    """
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape, dtype=bool)
    if rule is None:
        return out
    if rule not in ("iqr25", "iqr10"):
        raise InputError(
            f"unknown outlier rule {rule!r}; expected one of {OUTLIER_RULES}",
            key="kinematics.outlier_rule",
        )
    fin = np.isfinite(v)
    if fin.sum() < 4:
        return out
    lo_q, hi_q = (25, 75) if rule == "iqr25" else (10, 90)
    q_lo, q_hi, iqr, _pair = robust_spread(v[fin], lo_q, hi_q)
    out[fin] = (v[fin] < q_lo - 1.5 * iqr) | (v[fin] > q_hi + 1.5 * iqr)
    return out


def outlier_pair(v: np.ndarray, rule: str | None) -> tuple[float, float] | None:
    """The percentile pair :func:`outlier_mask` used for ``v`` where ``rule``'s own pair
    tied (for the lod table's warning); None where it did not tie or there is no rule."""
    if rule not in ("iqr25", "iqr10"):
        return None
    v = np.asarray(v, dtype=float)
    if np.isfinite(v).sum() < 4:
        return None
    own = (25, 75) if rule == "iqr25" else (10, 90)
    pair = robust_spread(v, *own)[3]
    return None if pair == own else pair


def _lod_row(g: pd.DataFrame, rule: str, k: float, outlier_rule, interval, t0, t1) -> dict:
    """One lod table row from the stable rows ``g`` of an interval (outliers included)."""
    kept = g[~g["outlier"].to_numpy()]
    lod, notes = lod_estimate(
        kept["v3d_m_per_day"].to_numpy(), rule, k, resolution_from=g["v3d_m_per_day"].to_numpy()
    )
    pair = outlier_pair(g["v3d_m_per_day"].to_numpy(), outlier_rule)
    if pair is not None:
        notes.insert(0, f"{outlier_rule}: quantiles tied, fences from Q{pair[0]:g}-Q{pair[1]:g}")
    return {
        "zone": "stable",
        "interval": interval,
        "t_start": t0,
        "t_end": t1,
        "lod_m_per_day": lod,
        "lod_m": lod * float(kept["dt_days"].median()) if len(kept) else np.nan,
        "n_points": int(len(kept)),
        "method": rule,
        "warning": "; ".join(notes),
    }


def _lod_table(
    vel: pd.DataFrame, stable: np.ndarray, rule: str, k: float, outlier_rule: str | None = None
) -> pd.DataFrame:
    s = vel[stable]
    rows = [
        _lod_row(g, rule, k, outlier_rule, interval_label(t0, t1), t0, t1)
        for (t0, t1), g in s.groupby(["t_start", "t_end"], sort=True)
    ]
    rows.append(_lod_row(s, rule, k, None, "all", s["t_start"].min(), s["t_end"].max()))
    lod = pd.DataFrame(rows)
    for _, r in lod[lod["warning"] != ""].iterrows():
        log.warning(
            "LoD %s (%d points, %.4f m/day): %s",
            r["interval"],
            r["n_points"],
            r["lod_m_per_day"],
            r["warning"],
        )
    return lod


def compute_velocities(
    tracks3d: pd.DataFrame,
    zones=None,
    *,
    options: VelocityOptions | None = None,
    zones_path=None,
    focal_px: float | None = None,
    rmse_px: float | None = None,
    max_reprojection_px: float | None = None,
    **changes,
) -> Kinematics:
    """Velocities, zones, outliers and LoD of ``tracks3d`` -> :class:`Kinematics`.

    options: the tuning (:class:`~.velocity_options.VelocityOptions`, its defaults when
    None), with ``changes`` applied by name (``compute_velocities(t3, zones,
    lod_rule="mean")``); the option names below are its fields.

    ``zones``: polygons (GeoDataFrame[zone, geometry] from :func:`zones.read_zones` or
    :func:`zones.zones_from_polygons`, by each interval's start E, N), point-id lists
    (:class:`zones.PointZones`) or an image label raster (:class:`zones.ImageZones`, by
    x_px, y_px), or None. When it is None, or holds no tracks in a ``stable`` zone, zones
    are derived from the tracks (:func:`zones.derive_zones`; ``noise_m_per_day`` passed
    on) and the LoD uses the derived stable zone (``settings["lod_zone_source"] =
    "derived"``); an InputError naming ``zones.path`` (``zones_path``) is raised when
    nothing stable can be derived either.
    ``lod_ground = "outside_moving"``: the LoD uses every track outside the polygons of
    other zones (``stable`` and ``unassigned`` alike), e.g. for a zone file with moving
    polygons only; ``settings["lod_zone_source"]`` is then ``"outside_moving"``.

    ``coherence_sigma``: velocities of the LoD's ground (``stable``; with ``lod_ground =
    "outside_moving"`` also ``unassigned``) that disagree with their neighbours' by more
    than this many sigma (:func:`velocity_coherence.incoherent_velocities`; 0: none) are
    flagged ``incoherent`` and count as outliers.

    ``interval_frames``: frames per velocity interval (1: each frame to the next; n: every
    n frames from each track's first, :func:`displacement_intervals`).

    velocities columns: those of :func:`displacement_intervals` + zone, incoherent (bool),
    outlier (bool: incoherent, or an outlier by ``outlier_rule``),
    above_lod (bool: v3d above its interval's LoD, the overall LoD where the interval has
    fewer than MIN_LOD_POINTS stable points), lod_m_per_day, sigma_v_m_per_day
    (sigma_m / dt_days) and reproj_threshold_m (max_reprojection_px * range_m / focal_px;
    NaN unless both are given). ``focal_px``, ``rmse_px``, ``max_reprojection_px`` (from
    camera.json and registration.max_reprojection_px) feed :func:`accuracy_table`
    (``Kinematics.accuracy``).
    """

    o = (options or VelocityOptions()).replace(**changes)
    vel = displacement_intervals(
        tracks3d, min_dt_days=o.min_dt_days, interval_frames=o.interval_frames
    )
    if vel.empty:
        raise InputError(
            "no interval with both ends valid; expected tracks with >= 2 valid "
            "back-projected frames",
            key="tracks3d",
        )
    settings = {
        "lod_rule": o.lod_rule,
        "lod_k": o.lod_k,
        "outlier_rule": o.outlier_rule,
        "min_dt_days": o.min_dt_days,
        "interval_frames": o.interval_frames,
        "min_lod_points": MIN_LOD_POINTS,
        "min_reliable_lod_points": MIN_RELIABLE_LOD_POINTS,
        "sigma_combination": "sqrt(sigma_start^2 + sigma_end^2)",
        "zones_source": getattr(zones, "source", "file") if zones is not None else "derived",
    }
    used_zones = zones
    if zones is None:
        used_zones = derive_zones(vel, noise_m_per_day=o.noise_m_per_day)
    vel["zone"] = label_points(vel, used_zones)

    ground = (STABLE, UNASSIGNED) if o.lod_ground == "outside_moving" else (STABLE,)
    incoherent = incoherent_velocities(vel, zones=ground, sigma_factor=o.coherence_sigma)
    vel["incoherent"] = incoherent
    settings["coherence_sigma"] = o.coherence_sigma
    settings["n_incoherent"] = int(incoherent.sum())
    outlier = incoherent.copy()
    if o.outlier_rule is not None:
        for _, idx in vel.groupby(["zone", "t_start", "t_end"]).indices.items():
            outlier[idx] |= outlier_mask(vel["v3d_m_per_day"].to_numpy()[idx], o.outlier_rule)
    vel["outlier"] = outlier
    settings["n_outliers"] = int(outlier.sum())

    stable = (vel["zone"] == STABLE).to_numpy()
    settings["lod_zone_source"] = settings["zones_source"]
    settings["lod_ground"] = o.lod_ground
    if o.lod_ground == "outside_moving":
        stable = vel["zone"].isin([STABLE, UNASSIGNED]).to_numpy()
        settings["lod_zone_source"] = "outside_moving"
    if not stable.any() and zones is not None:
        try:
            derived = derive_zones(vel, noise_m_per_day=o.noise_m_per_day)
        except InputError:
            derived = None
        if derived is not None:
            stable = assign_zones(vel["E"], vel["N"], derived) == STABLE
            settings["lod_zone_source"] = "derived"
            log.warning(
                "no track in a 'stable' polygon of %s; LoD from derived zones",
                zones_path or "the zone file",
            )
    if not stable.any():
        raise InputError(
            "no track lies in a 'stable' zone and none could be derived; a "
            "polygon with zone = 'stable' (ground that does not move) is needed "
            "for the level of detection",
            path=zones_path,
            key="zones.path",
        )
    lod = _lod_table(vel, stable, o.lod_rule, o.lod_k, o.outlier_rule)
    per = lod[(lod["interval"] != "all") & (lod["n_points"] >= MIN_LOD_POINTS)]
    lod_all = float(lod.loc[lod["interval"] == "all", "lod_m_per_day"].iloc[0])
    key = pd.MultiIndex.from_frame(vel[["t_start", "t_end"]])
    lut = pd.Series(
        per["lod_m_per_day"].to_numpy(), index=pd.MultiIndex.from_frame(per[["t_start", "t_end"]])
    )
    vel["lod_m_per_day"] = lut.reindex(key).fillna(lod_all).to_numpy() if len(per) else lod_all
    vel["above_lod"] = vel["v3d_m_per_day"].to_numpy() > vel["lod_m_per_day"].to_numpy()
    settings.update(lod_m_per_day=lod_all, n_stable=int(stable.sum()), n_intervals=int(len(vel)))
    add_accuracy_columns(vel, focal_px=focal_px, max_reprojection_px=max_reprojection_px)
    acc = accuracy_table(
        vel, focal_px=focal_px, rmse_px=rmse_px, max_reprojection_px=max_reprojection_px, lod=lod
    )
    settings.update(
        accuracy_formula="sigma_m = sqrt(rmse_px^2 + 2 match_sigma_px^2) * footprint_m_per_px "
        "(footprint = range_m / focal_px on a surface facing the camera, without tracking "
        "precision sigma_m = rmse_px * range_m / focal_px); "
        "reproj_threshold_m = max_reprojection_px * range_m / focal_px",
        focal_px=focal_px,
        rmse_px=rmse_px,
        max_reprojection_px=max_reprojection_px,
    )
    return Kinematics(
        velocities=vel,
        lod=lod,
        track_summary=track_summary(vel),
        settings=settings,
        zones=used_zones,
        accuracy=acc,
    )


def track_summary(velocities: pd.DataFrame) -> pd.DataFrame:
    """One row per track: track_id, batch, kind, name, zone (at start), t_start, t_end,
    n_intervals, E/N/H_start, E/N/H_end, v3d_mean_m_per_day (mean of its interval
    velocities, outliers excluded), v_net_m_per_day (|end - start| / elapsed days),
    frac_above_lod; and, where the velocities carry them, the medians over its intervals
    range_median_m, sigma_median_m (interval displacement sigma), sigma_v_median_m_per_day,
    reproj_threshold_median_m."""
    v = velocities.sort_values(["track_id", "t_start"])
    if "outlier" in v.columns:
        vin = v[~v["outlier"]]
    else:
        vin = v
    g = v.groupby("track_id", sort=True)
    first, last = g.first(), g.last()
    out = pd.DataFrame(
        {
            "track_id": first.index.to_numpy(),
            "batch": first["batch"].to_numpy(),
            "kind": first["kind"].to_numpy(),
            "name": first["name"].to_numpy(),
            "zone": first["zone"].to_numpy() if "zone" in first else "unassigned",
            "t_start": first["t_start"].to_numpy(),
            "t_end": last["t_end"].to_numpy(),
            "n_intervals": g.size().to_numpy(),
            "E_start": first["E"].to_numpy(),
            "N_start": first["N"].to_numpy(),
            "H_start": first["H"].to_numpy(),
            "E_end": (last["E"] + last["dx_m"]).to_numpy(),
            "N_end": (last["N"] + last["dy_m"]).to_numpy(),
            "H_end": (last["H"] + last["dz_m"]).to_numpy(),
        }
    )
    out["t_start"] = pd.to_datetime(out["t_start"]).dt.tz_convert(v["t_start"].dt.tz)
    out["t_end"] = pd.to_datetime(out["t_end"]).dt.tz_convert(v["t_start"].dt.tz)
    mean = vin.groupby("track_id")["v3d_m_per_day"].mean()
    out["v3d_mean_m_per_day"] = mean.reindex(out["track_id"]).to_numpy()
    days = (out["t_end"] - out["t_start"]).dt.total_seconds() / SECONDS_PER_DAY
    net = np.sqrt(
        (out["E_end"] - out["E_start"]) ** 2
        + (out["N_end"] - out["N_start"]) ** 2
        + (out["H_end"] - out["H_start"]) ** 2
    )
    out["v_net_m_per_day"] = (net / days).to_numpy()
    if "above_lod" in v.columns:
        out["frac_above_lod"] = g["above_lod"].mean().to_numpy()
    for c, name in (
        ("range_m", "range_median_m"),
        ("sigma_m", "sigma_median_m"),
        ("sigma_v_m_per_day", "sigma_v_median_m_per_day"),
        ("reproj_threshold_m", "reproj_threshold_median_m"),
    ):
        if c in v.columns:
            out[name] = g[c].median().to_numpy()
    return out


def add_accuracy_columns(
    velocities: pd.DataFrame,
    *,
    focal_px: float | None = None,
    max_reprojection_px: float | None = None,
) -> pd.DataFrame:
    """Add, in place, sigma_v_m_per_day = sigma_m / dt_days (1-sigma velocity error of the
    interval, m/day; sigma_m already combines both ends) and reproj_threshold_m =
    max_reprojection_px * range_m / focal_px (the back-projection acceptance radius in
    metres at the point's range; NaN unless both are given). Returns the frame."""
    v = velocities
    with np.errstate(divide="ignore", invalid="ignore"):
        v["sigma_v_m_per_day"] = v["sigma_m"].to_numpy(float) / v["dt_days"].to_numpy(float)
    if focal_px is not None and max_reprojection_px is not None:
        if focal_px <= 0:
            raise InputError(f"focal length must be > 0 px, got {focal_px}", key="camera.focal_px")
        v["reproj_threshold_m"] = max_reprojection_px * v["range_m"].to_numpy(float) / focal_px
    else:
        v["reproj_threshold_m"] = np.nan
    return v


def accuracy_table(
    velocities: pd.DataFrame,
    *,
    focal_px: float | None = None,
    rmse_px: float | None = None,
    max_reprojection_px: float | None = None,
    lod: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Theoretical accuracy per zone and overall (zone "all") -> DataFrame.

    Columns: zone, n_tracks, n_intervals, range_median_m, range_p95_m, sigma_median_m and
    sigma_p95_m (expected 3D error of one position, half the combined interval value
    sqrt(2) sigma; :mod:`.georeference`), sigma_d_median_m (of an interval
    displacement, sqrt(2) sigma), sigma_v_median_m_per_day (sigma_d / dt),
    reproj_threshold_median_m / _p95_m (max_reprojection_px * range / focal_px),
    lod_m_per_day (the overall LoD, same on every row, for comparison), rmse_px, focal_px,
    max_reprojection_px. ``velocities`` from :func:`compute_velocities` (or any frame with
    zone, track_id, range_m, sigma_m, dt_days)."""
    v = velocities
    if "sigma_v_m_per_day" not in v.columns or "reproj_threshold_m" not in v.columns:
        v = add_accuracy_columns(
            v.copy(), focal_px=focal_px, max_reprojection_px=max_reprojection_px
        )
    lod_all = np.nan
    if lod is not None and len(lod):
        hit = lod.loc[lod["interval"] == "all", "lod_m_per_day"]
        lod_all = float(hit.iloc[0]) if len(hit) else np.nan

    def stats(zone, g):
        def q(col, p):
            x = g[col].to_numpy(float)
            x = x[np.isfinite(x)]
            return float(np.percentile(x, p)) if x.size else np.nan

        sd = q("sigma_m", 50)
        return {
            "zone": zone,
            "n_tracks": int(g["track_id"].nunique()),
            "n_intervals": int(len(g)),
            "range_median_m": q("range_m", 50),
            "range_p95_m": q("range_m", 95),
            "sigma_median_m": sd / np.sqrt(2),
            "sigma_p95_m": q("sigma_m", 95) / np.sqrt(2),
            "sigma_d_median_m": sd,
            "sigma_v_median_m_per_day": q("sigma_v_m_per_day", 50),
            "reproj_threshold_median_m": q("reproj_threshold_m", 50),
            "reproj_threshold_p95_m": q("reproj_threshold_m", 95),
            "lod_m_per_day": lod_all,
            "rmse_px": rmse_px,
            "focal_px": focal_px,
            "max_reprojection_px": max_reprojection_px,
        }

    rows = [stats(z, g) for z, g in v.groupby("zone", sort=True)] if "zone" in v.columns else []
    rows.append(stats("all", v))
    return pd.DataFrame(rows)


def theoretical_accuracy(
    range_m, rmse_px: float, focal_px: float, max_reprojection_px: float
) -> pd.DataFrame:
    """Expected 3D error by range: sigma_m = rmse_px * range / focal_px, and the
    back-projection threshold in metres (max_reprojection_px * range / focal_px).

    range_m: (N,) metres -> DataFrame[range_m, sigma_m, reproj_threshold_m].
    """
    r = np.asarray(range_m, dtype=float).ravel()
    if focal_px <= 0:
        raise InputError(f"focal length must be > 0 px, got {focal_px}", key="camera.focal_px")
    return pd.DataFrame(
        {
            "range_m": r,
            "sigma_m": rmse_px * r / focal_px,
            "reproj_threshold_m": max_reprojection_px * r / focal_px,
        }
    )


def accuracy_by_zone(velocities: pd.DataFrame) -> pd.DataFrame:
    """Per zone: n, range_median_m, range_p95_m, sigma_median_m, sigma_p95_m (sigma of the
    interval displacement, m) and the same as m/day over the median interval."""
    rows = []
    for zone, g in velocities.groupby("zone"):
        r = g["range_m"].to_numpy(float) if "range_m" in g else np.full(len(g), np.nan)
        s = g["sigma_m"].to_numpy(float)
        fr, fs = r[np.isfinite(r)], s[np.isfinite(s)]
        dtm = float(g["dt_days"].median())
        rows.append(
            {
                "zone": zone,
                "n": int(len(g)),
                "range_median_m": float(np.median(fr)) if fr.size else np.nan,
                "range_p95_m": float(np.percentile(fr, 95)) if fr.size else np.nan,
                "sigma_median_m": float(np.median(fs)) if fs.size else np.nan,
                "sigma_p95_m": float(np.percentile(fs, 95)) if fs.size else np.nan,
                "sigma_median_m_per_day": float(np.median(fs)) / dtm if fs.size else np.nan,
            }
        )
    return pd.DataFrame(rows)
