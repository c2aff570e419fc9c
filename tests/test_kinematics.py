"""Kinematics: velocities, LoD, outliers, accuracy on synthetic tracks with known truth."""

import numpy as np
import pandas as pd
import pytest
import shapely
from conftest import REAL as REAL_DATA  # tests/ is on sys.path
from tables import grid_track_row  # tests/ is on sys.path

from timelapse_velocity.errors import InputError
from timelapse_velocity.kinematics import (
    accuracy_by_zone,
    compute_velocities,
    displacement_intervals,
    lod_value,
    outlier_mask,
    theoretical_accuracy,
)

T0 = pd.Timestamp("2022-06-06 17:05", tz="Europe/Zurich")
V_MOVE = np.array([0.03, -0.04, -0.012])  # m/day E, N, H of the moving group


def make_tracks(n_moving=60, n_stable=80, n_frames=5, noise=0.0, seed=0, dt_days=7.0):
    """tracks3d: a moving group at E < 0 moving V_MOVE m/day and a stable group at E > 0."""
    rng = np.random.default_rng(seed)
    rows = []
    n = n_moving + n_stable
    e0 = np.where(np.arange(n) < n_moving, rng.uniform(-100, -10, n), rng.uniform(10, 100, n))
    n0 = rng.uniform(0, 100, n)
    for tid in range(n):
        moving = tid < n_moving
        for f in range(n_frames):
            d = V_MOVE * dt_days * f if moving else np.zeros(3)
            eps = rng.normal(0, noise, 3)
            rows.append(
                grid_track_row(
                    tid,
                    f,
                    T0 + pd.Timedelta(days=dt_days * f),
                    x=float(tid),
                    y=1.0,
                    E=2628000 + e0[tid] + d[0] + eps[0],
                    N=1105000 + n0[tid] + d[1] + eps[1],
                    H=2800 + d[2] + eps[2],
                    range_m=150.0,
                    sigma_m=0.05,
                    valid=True,
                    quality=1.0,
                    flags=0,
                )
            )
    return pd.DataFrame(rows)


def zones_gdf():
    import geopandas as gpd

    return gpd.GeoDataFrame(
        {"zone": ["moving", "stable"]},
        geometry=[
            shapely.box(2628000 - 200, 1104800, 2628000, 1105300),
            shapely.box(2628000, 1104800, 2628000 + 200, 1105300),
        ],
        crs="EPSG:2056",
    )


def test_noise_free_velocities_match_truth():
    t = make_tracks(noise=0.0)
    k = compute_velocities(t, zones_gdf())
    v = k.velocities
    assert len(v) == 140 * 4
    mv = v[v.zone == "moving"]
    assert len(mv) == 60 * 4
    np.testing.assert_allclose(mv.dt_days, 7.0, atol=1e-9)
    np.testing.assert_allclose(mv.v3d_m_per_day, np.linalg.norm(V_MOVE), rtol=1e-6)
    np.testing.assert_allclose(mv.vh_m_per_day, np.hypot(*V_MOVE[:2]), rtol=1e-6)
    np.testing.assert_allclose(mv.vz_m_per_day, V_MOVE[2], rtol=1e-6)
    az = np.degrees(np.arctan2(V_MOVE[0], V_MOVE[1])) % 360  # 143.13 deg (SE)
    np.testing.assert_allclose(mv.azimuth_deg, az, atol=1e-6)
    plunge = np.degrees(np.arctan2(-V_MOVE[2], np.hypot(*V_MOVE[:2])))
    np.testing.assert_allclose(mv.plunge_deg, plunge, atol=1e-6)
    assert plunge > 0  # moving downward
    np.testing.assert_allclose(v.sigma_m, np.sqrt(2) * 0.05, rtol=1e-9)
    assert (v.zone == "stable").sum() == 80 * 4
    assert str(v.t_start.dt.tz) == "Europe/Zurich"
    s = k.track_summary
    assert len(s) == 140 and (s.n_intervals == 4).all()
    np.testing.assert_allclose(
        s[s.zone == "moving"].v_net_m_per_day, np.linalg.norm(V_MOVE), rtol=1e-6
    )


def test_noisy_velocities_within_tolerance_and_above_lod():
    noise = 0.01  # m per coordinate per epoch -> ~0.002 m/day on a 7-day interval
    t = make_tracks(noise=noise, seed=3)
    k = compute_velocities(t, zones_gdf(), lod_rule="p95")
    v = k.velocities
    mv = v[v.zone == "moving"]
    assert abs(mv.v3d_m_per_day.median() - np.linalg.norm(V_MOVE)) < 0.001
    # LoD p95 of |v| for stable points: |diff of two N(0, noise)| in 3D / 7 days:
    # chi(3) * sqrt(2) * noise / 7; chi(3) p95 = 2.7955
    expected = 2.7955 * np.sqrt(2) * noise / 7.0
    lod_all = k.lod[k.lod.interval == "all"].lod_m_per_day.iloc[0]
    assert abs(lod_all - expected) / expected < 0.15
    assert len(k.lod) == 5 and (k.lod.n_points.iloc[:4] == 80).all()
    assert k.lod.interval.iloc[0].startswith("2022-06-06T17:05:00+02:00/")
    np.testing.assert_allclose(k.lod.lod_m, k.lod.lod_m_per_day * 7.0, rtol=1e-9)
    assert mv.above_lod.all()
    st = v[v.zone == "stable"]
    assert 0.02 < st.above_lod.mean() < 0.10  # ~5 % above their own p95 by definition


def test_invalid_end_drops_interval_and_short_dt_dropped():
    t = make_tracks(n_moving=10, n_stable=10, n_frames=3)
    t.loc[(t.track_id == 0) & (t.frame == 1), "valid"] = False
    t.loc[(t.track_id == 1) & (t.frame == 2), ["E", "N", "H"]] = np.nan
    iv = displacement_intervals(t)
    assert (iv.track_id == 0).sum() == 0  # frame 1 invalid kills both intervals
    assert (iv.track_id == 1).sum() == 1
    assert len(iv) == 20 * 2 - 3
    t2 = make_tracks(n_moving=10, n_stable=10, n_frames=3, dt_days=0.25)
    assert len(displacement_intervals(t2, min_dt_days=0.5)) == 0


def test_intervals_say_which_end_was_interpolated_or_filled():
    from timelapse_velocity.tracking import FLAG_FB_FAIL, FLAG_FILLED, FLAG_INTERPOLATED

    t = make_tracks(n_moving=3, n_stable=3, n_frames=4)
    t.loc[(t.track_id == 0) & (t.frame == 1), "flags"] = FLAG_INTERPOLATED
    t.loc[(t.track_id == 1) & (t.frame == 3), "flags"] = FLAG_FILLED | FLAG_FB_FAIL
    t.loc[(t.track_id == 2), "flags"] = FLAG_FB_FAIL  # observed everywhere
    iv = displacement_intervals(t).set_index(["track_id", "t_start"]).sort_index()
    start = {f: T0 + pd.Timedelta(days=7.0 * f) for f in range(3)}
    interp = [(0, start[0]), (0, start[1])]  # both intervals that end or start at frame 1
    assert sorted(iv.index[iv["interpolated"]]) == interp
    assert list(iv.index[iv["filled"]]) == [(1, start[2])]  # the last interval of track 1
    assert iv["interpolated"].dtype == bool and iv["filled"].sum() == 1
    three = displacement_intervals(t, interval_frames=3)  # frames 0-3: ends only
    assert not three.loc[three.track_id == 0, "interpolated"].any()
    assert three.loc[three.track_id == 1, "filled"].all()
    none = displacement_intervals(t.drop(columns="flags"))
    assert not none["interpolated"].any() and not none["filled"].any()


def test_interval_frames_spans_and_noise():
    """interval_frames = n: intervals from each track's first frame every n frames, the last
    one ending at the track's last frame (n to 2n - 1 frames); the velocity noise (stable
    p95 LoD) falls as 1 / n for position noise that does not grow with time."""
    t = make_tracks(n_frames=8, noise=0.0)
    iv = displacement_intervals(t, interval_frames=3)  # frames 0-3 and 3-7
    spans = sorted(iv.groupby(["t_start", "t_end"]).size().index.map(lambda i: i[1] - i[0]))
    assert [s.days for s in spans] == [21, 28]
    assert len(iv) == 140 * 2
    mv = iv[iv.E < 2628000]
    np.testing.assert_allclose(mv.v3d_m_per_day, np.linalg.norm(V_MOVE), rtol=1e-6)
    one = displacement_intervals(t, interval_frames=9)  # fewer frames than n: one interval
    assert len(one) == 140 and (one.dt_days == 49.0).all()
    # a missing end frame drops that interval only (the frames in between are not used)
    t.loc[(t.track_id == 0) & (t.frame == 3), "valid"] = False
    t.loc[(t.track_id == 1) & (t.frame == 2), "valid"] = False
    iv = displacement_intervals(t, interval_frames=3)
    assert (iv.track_id == 0).sum() == 0 and (iv.track_id == 1).sum() == 2
    # the LoD over 4-frame (28-day) intervals: chi(3) p95 * sqrt(2) * noise / 28 days
    noise = 0.01
    t = make_tracks(n_frames=9, noise=noise, seed=5)
    lod = {}
    for n in (1, 4):
        k = compute_velocities(t, zones_gdf(), lod_rule="p95", interval_frames=n)
        lod[n] = k.lod[k.lod.interval == "all"].lod_m_per_day.iloc[0]
        assert k.settings["interval_frames"] == n
    expected = 2.7955 * np.sqrt(2) * noise / 28.0
    assert abs(lod[4] - expected) / expected < 0.2
    assert 3.2 < lod[1] / lod[4] < 4.8
    with pytest.raises(InputError, match="interval_frames"):
        displacement_intervals(t, interval_frames=0)


def test_velocity_options_object_and_names_agree_and_bad_values_are_named():
    from timelapse_velocity.config import KinematicsSection
    from timelapse_velocity.velocity_options import VelocityOptions

    t = make_tracks(n_frames=5, noise=0.01, seed=7)
    by_name = compute_velocities(t, zones_gdf(), lod_rule="mean", interval_frames=2)
    o = VelocityOptions(lod_rule="mean", interval_frames=2)
    by_object = compute_velocities(t, zones_gdf(), options=o)
    pd.testing.assert_frame_equal(by_name.lod, by_object.lod)
    assert by_object.settings["lod_rule"] == "mean" and len(by_object.lod) == 3  # 2 + "all"
    # a name given with the object overrides it
    k = compute_velocities(t, zones_gdf(), options=o, lod_rule="p95")
    assert k.settings["lod_rule"] == "p95" and k.settings["interval_frames"] == 2
    # [kinematics] builds the same object
    assert KinematicsSection(lod_rule="mean", interval_frames=2).options() == o
    with pytest.raises(InputError, match="interval_frames") as ei:
        VelocityOptions(interval_frames=0)
    assert ei.value.key == "kinematics.interval_frames"
    with pytest.raises(InputError, match="lod_rule"):
        compute_velocities(t, zones_gdf(), lod_rule="p99")


def test_lod_rules_on_known_distribution():
    rng = np.random.default_rng(1)
    v = np.abs(rng.normal(0, 0.01, 200_000))  # half-normal, sigma 0.01
    assert abs(lod_value(v, "p95") - 1.95996 * 0.01) < 2e-4
    # half-normal: mean = s*sqrt(2/pi), sd = s*sqrt(1-2/pi)
    assert (
        abs(lod_value(v, "mean2sd", 2.0) - 0.01 * (np.sqrt(2 / np.pi) + 2 * np.sqrt(1 - 2 / np.pi)))
        < 2e-4
    )
    x = np.array([1.0, 2.0, 3.0, 4.0, 100.0])  # median 3, MAD 1
    assert lod_value(x, "mad", 2.0) == pytest.approx(3 + 2 * 1.4826)
    with pytest.raises(InputError, match="lod_rule"):
        lod_value(x, "p99")


def test_iqr_outlier_rules_on_crafted_set():
    v = np.array([1.0] * 10 + [2.0] * 10 + [3.0] * 10 + [4.0] * 10 + [10.0, -5.0, 7.0])
    # iqr25: Q25=2, Q75=4 -> [-1, 7]: 10 and -5 out, 7 kept
    m = outlier_mask(v, "iqr25")
    assert m.tolist() == [False] * 40 + [True, True, False]
    # iqr10: Q10=1, Q90=4 (numpy linear) -> [-3.5, 8.5]: 10 and -5 out
    q10, q90 = np.percentile(v, [10, 90])
    lo, hi = q10 - 1.5 * (q90 - q10), q90 + 1.5 * (q90 - q10)
    assert outlier_mask(v, "iqr10").tolist() == ((v < lo) | (v > hi)).tolist()
    assert outlier_mask(v, None).sum() == 0


def test_outliers_flagged_per_zone_interval_and_left_out_of_lod():
    t = make_tracks(noise=0.005, seed=5)
    # one stable track jumps 1 m between frame 1 and 2
    t.loc[(t.track_id == 100) & (t.frame >= 2), "E"] += 1.0
    k0 = compute_velocities(t, zones_gdf())
    k = compute_velocities(t, zones_gdf(), outlier_rule="iqr25")
    v = k.velocities
    bad = v[(v.track_id == 100) & v.outlier]
    assert len(bad) == 1 and bad.t_start.iloc[0] == T0 + pd.Timedelta(days=7)
    assert k.settings["outlier_rule"] == "iqr25" and k.settings["n_outliers"] >= 1
    l0 = k0.lod.set_index("interval").lod_m_per_day
    l1 = k.lod.set_index("interval").lod_m_per_day
    assert l1.iloc[1] <= l0.iloc[1]


def test_no_stable_zone_raises_naming_zones_path():
    import geopandas as gpd

    t = make_tracks(n_moving=40, n_stable=0)  # everything moves the same way
    z = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(2627000, 1104000, 2629000, 1106000)],
        crs="EPSG:2056",
    )
    with pytest.raises(InputError, match=r"zones.gpkg.*zones.path.*stable"):
        compute_velocities(t, z, zones_path="zones.gpkg")


def test_zone_file_without_stable_polygon_falls_back_to_derived_stable():
    import geopandas as gpd

    t = make_tracks(noise=0.003, seed=4, n_moving=150, n_stable=150)
    z = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(2627800, 1104800, 2628000, 1105300)],
        crs="EPSG:2056",
    )
    k = compute_velocities(t, z, zones_path="zones.gpkg")
    assert k.settings["zones_source"] == "file" and k.settings["lod_zone_source"] == "derived"
    assert set(k.velocities.zone) == {"moving", "unassigned"}  # the file's zones kept
    lod = k.lod[k.lod.interval == "all"].lod_m_per_day.iloc[0]
    expected = 2.7955 * np.sqrt(2) * 0.003 / 7.0  # p95 of the stable noise
    assert abs(lod - expected) / expected < 0.2


def test_without_zones_uses_derived_zones():
    t = make_tracks(noise=0.003, seed=2, n_moving=150, n_stable=150)
    k = compute_velocities(t, None)
    assert k.settings["zones_source"] == "derived"
    assert bool(k.zones["derived"].all())
    v = k.velocities
    truth_moving = v.track_id < 150
    agree = ((v.zone == "moving") == truth_moving).mean()
    assert agree > 0.9
    assert k.lod[k.lod.interval == "all"].lod_m_per_day.iloc[0] < 0.005


def test_theoretical_accuracy_and_zone_summary():
    a = theoretical_accuracy([100.0, 300.0], rmse_px=0.65, focal_px=1300.0, max_reprojection_px=2.0)
    np.testing.assert_allclose(a.sigma_m, [0.05, 0.15])
    np.testing.assert_allclose(a.reproj_threshold_m, [100 * 2 / 1300, 300 * 2 / 1300])
    k = compute_velocities(make_tracks(), zones_gdf())
    s = accuracy_by_zone(k.velocities).set_index("zone")
    assert s.loc["moving", "range_median_m"] == 150.0
    assert s.loc["stable", "sigma_p95_m"] == pytest.approx(np.sqrt(2) * 0.05)


# ---------------------------------------------------------------- real data (Grabengufer)

REAL = REAL_DATA
real = pytest.mark.skipif(
    not (REAL / "authors_3d").is_dir(), reason=f"real data {REAL_DATA} absent"
)


def authors_tracks3d():
    """tracks3d of the first batch (19 weekly frames) from the authors' 3D points, paired by
    ID; times from the image names mYYMMDDhhmmssmmm (local Europe/Zurich)."""
    stems = sorted(p.stem for p in (REAL / "images").glob("m*.jpg"))[:19]
    times = [
        pd.Timestamp(
            pd.to_datetime(s[1:13], format="%y%m%d%H%M%S")
            + pd.Timedelta(milliseconds=int(s[13:16]))
        ).tz_localize("Europe/Zurich")
        for s in stems
    ]
    frames = []
    for k in range(1, 20):
        d = pd.read_csv(REAL / f"authors_3d/tracked_coordinates_{k}.txt", sep="\t")
        frames.append(d.assign(frame=k - 1))
    d = pd.concat(frames)
    full = pd.MultiIndex.from_product([np.unique(d.ID), range(19)], names=["ID", "frame"]).to_frame(
        index=False
    )
    t = full.merge(d, on=["ID", "frame"], how="left")
    return pd.DataFrame(
        grid_track_row(
            t.ID,
            t.frame,
            pd.DatetimeIndex([times[f] for f in t.frame]),
            E=t.X,
            N=t.Y,
            H=t.Z,
            valid=t.X.notna(),
            **dict.fromkeys(["x", "y", "range_m", "sigma_m"], np.nan),
        )
    )


@pytest.mark.real
@real
def test_real_authors_points_weekly_velocities_and_lod():
    from timelapse_velocity.zones import derive_zones, read_zones

    tracks = authors_tracks3d()
    zones = read_zones(REAL / "zones_derived.gpkg", layer="zones")
    k = compute_velocities(tracks, zones, lod_rule="p95", outlier_rule="iqr25")
    v = k.velocities
    weekly = v[~v.outlier].groupby(["t_start", "zone"]).v3d_m_per_day.median().unstack()
    # published: median velocity of the moving area for the first weekly pair ~0.04 m/day
    first_moving = weekly["moving"].iloc[0]  # measured 0.0367
    assert abs(first_moving - 0.04) < 0.005, first_moving
    # weekly medians (docs/method-velocities.md): moving ~0.035 m/day in regular weeks,
    # stable 0 (quantised points: most stable ids do not move at all), the late-July event
    # weeks 0.35 / 0.29 m/day
    assert len(weekly) == 18
    assert abs(weekly["moving"].median() - 0.035) < 0.003  # measured 0.0348
    assert weekly["stable"].median() == 0.0
    assert (weekly["stable"] < 0.045).all()
    event = weekly.index.strftime("%m-%d").isin(["07-25", "08-01"])
    assert (weekly["moving"][event] > 0.25).all()  # measured 0.354, 0.293
    assert (weekly["moving"][~event] < 0.13).all()
    # regular weeks (leave out the late-July event and the late-September weeks where
    # everything, stable ground included, moves > 0.02 m/day)
    lod = k.lod[k.lod.interval != "all"]
    lod_p95 = lod.lod_m_per_day.median()  # measured 0.0325
    # p95 on these quantised points (nearest-point assignment) is above the published LoD
    assert 0.02 < lod_p95 < 0.06, lod_p95
    km = compute_velocities(tracks, zones, lod_rule="mean", outlier_rule="iqr25")
    lod_mean = km.lod[km.lod.interval != "all"].lod_m_per_day.median()  # measured 0.0089
    # published LoDs for this camera ~0.007-0.01 m/day
    assert 0.005 < lod_mean < 0.012, lod_mean
    # zones derived from the tracks alone overlap the published moving split
    dz = derive_zones(v)
    a = zones[zones.zone == "moving"].geometry.union_all()
    b = dz[dz.zone == "moving"].geometry.union_all()
    assert a.intersection(b).area / a.union(b).area > 0.5  # measured 0.62


@pytest.mark.real
@real
def test_real_authors_points_three_week_intervals_halve_the_lod():
    """Wcam04's published 3D points over 3-week intervals (interval_frames = 3): six
    intervals in the 18 weeks, the LoD about half the weekly one for both rules (measured
    p95 0.0327 -> 0.0160, mean 0.0091 -> 0.0046 m/day; not 1/3: the points are quantised
    by the nearest-point assignment), the moving median 0.0348 -> 0.0284 m/day (a weekly
    |v| carries the noise of its direction, an n-week one less of it)."""
    from timelapse_velocity.zones import read_zones

    tracks = authors_tracks3d()
    zones = read_zones(REAL / "zones_derived.gpkg", layer="zones")
    out = {}
    for n in (1, 3):
        for rule in ("p95", "mean"):
            k = compute_velocities(
                tracks, zones, lod_rule=rule, outlier_rule="iqr25", interval_frames=n
            )
            lod = k.lod[k.lod.interval != "all"]
            v = k.velocities
            moving = v[(v.zone == "moving") & ~v.outlier].groupby("t_start").v3d_m_per_day
            out[n, rule] = (len(lod), lod.lod_m_per_day.median(), moving.median().median())
    assert out[1, "p95"][0] == 18 and out[3, "p95"][0] == 6
    for rule in ("p95", "mean"):
        assert 0.35 < out[3, rule][1] / out[1, rule][1] < 0.65, out
    assert 0.022 < out[3, "p95"][2] < out[1, "p95"][2] < 0.04, out


def test_a_missing_column_is_named_with_what_it_holds():
    from timelapse_velocity.displacements import COLUMN_MEANING, check_track_columns

    t = make_tracks(n_moving=3, n_stable=3, n_frames=2).drop(columns=["valid", "H"])
    with pytest.raises(InputError) as ei:
        check_track_columns(t)
    msg = str(ei.value)
    assert "tracks3d lacks column(s) ['H', 'valid']" in msg
    assert f"'valid': {COLUMN_MEANING['valid']}" in msg and "[tracks3d]" in msg
