"""Level of detection that cannot collapse: tied (quantised) data, few points, the lod
table's n_points / warning in the GeoPackage and the report, extra stable-zone queries."""

import logging

import numpy as np
import pytest
import shapely
from scipy.stats import norm
from test_kinematics import REAL, authors_tracks3d, make_tracks, real, zones_gdf  # tests/

from timelapse_velocity.kinematics import (
    MIN_RELIABLE_LOD_POINTS,
    compute_velocities,
    lod_estimate,
    lod_value,
    outlier_mask,
    robust_spread,
)
from timelapse_velocity.tracking.queries import MIN_ZONE_SPACING_PX, zone_queries
from timelapse_velocity.zones import zone_pixel_masks

SIGMA = 0.01  # m/day


def quantised(step_sigmas: float, n: int = 100_000, seed: int = 0) -> np.ndarray:
    """|N(0, SIGMA)| rounded to multiples of step_sigmas * SIGMA (like velocities of points
    snapped to the nearest of a cloud's points: most do not move at all)."""
    q = step_sigmas * SIGMA
    x = np.random.default_rng(seed).normal(0.0, SIGMA, n)
    return np.abs(np.round(x / q) * q)


def test_quantised_iqr25_keeps_the_first_level_and_mean_matches_the_distribution():
    q = 2.5 * SIGMA
    v = quantised(2.5)
    p_zero = 2 * norm.cdf(1.25) - 1  # 0.789 of the values are 0
    assert np.percentile(v, 25) == np.percentile(v, 75) == 0.0  # the tie: IQR = 0
    # the old fences [0, 0] marked every moving value an outlier and the mean LoD was 0;
    # now Q10/Q90 = 0/q: fences up to q + 1.5 q
    out = outlier_mask(v, "iqr25")
    assert not out[np.isclose(v, q)].any()  # the first level is kept
    assert not out[v == 0].any()
    # mean of the kept values = P(v = q) q + P(v = 2q) 2q (3q and above: P = 1e-9)
    assert not out[np.isclose(v, 2 * q)].any() and out[v > 2.6 * q].all()
    lod, notes = lod_estimate(v[~out], "mean")
    expected = 2 * (
        (norm.cdf(3.75) - norm.cdf(1.25)) * q + (norm.cdf(6.25) - norm.cdf(3.75)) * 2 * q
    )  # 0.00528 m/day
    assert lod == pytest.approx(expected, rel=0.03), (lod, expected)
    assert abs((v == 0).mean() - p_zero) < 0.005
    lo, hi, spread, pair = robust_spread(v)  # the authors' second rule: Q10/Q90
    assert pair == (10, 90) and lo == 0.0 and hi == pytest.approx(q) and spread == hi


def test_quantised_p95_is_the_distributions_quantile_not_zero():
    # step 2.5 sigma: the 95th percentile of the quantised distribution is the first level
    assert lod_value(quantised(2.5), "p95") == pytest.approx(2.5 * SIGMA, rel=1e-9)
    # step 4 sigma: 95.4 % zeros -> p95 = 0; the rule takes the data's resolution (4 sigma)
    v = quantised(4.0)
    assert np.percentile(v, 95) == 0.0
    lod, notes = lod_estimate(v, "p95")
    assert lod == pytest.approx(4.0 * SIGMA, rel=1e-9)
    assert any("smallest non-zero" in n for n in notes)


def test_mad_on_exact_zeros_plus_a_known_half_normal():
    # 80 % exact zeros (points that kept their nearest cloud point) + 20 % |N(0, SIGMA)|
    rng = np.random.default_rng(3)
    n = 50_000
    v = np.where(rng.random(n) < 0.8, 0.0, np.abs(rng.normal(0, SIGMA, n)))
    # p95 of the mixture = the half-normal's (0.95 - 0.8) / 0.2 = 0.75 quantile
    assert lod_value(v, "p95") == pytest.approx(SIGMA * norm.ppf(0.875), rel=0.03)
    # mad: median 0 and MAD 0 (and Q25 = Q75) -> scale = normal sd of Q10..Q90:
    # Q90 = the half-normal's 0.5 quantile (ppf(0.75) sigma), sd = Q90 / (2 ppf(0.9));
    # LoD = 0 + 2 sd = 0.526 sigma
    lod, notes = lod_estimate(v, "mad", 2.0)
    expected = 2 * SIGMA * norm.ppf(0.75) / (2 * norm.ppf(0.9))
    assert lod == pytest.approx(expected, rel=0.05), (lod, expected)
    assert any("MAD = 0" in n for n in notes)
    # the plain formula collapsed to 0
    assert np.median(v) + 2 * 1.4826 * np.median(np.abs(v - np.median(v))) == 0.0


def test_untied_data_keep_the_classic_rules():
    rng = np.random.default_rng(1)
    v = np.abs(rng.normal(0, SIGMA, 20_000))
    assert lod_value(v, "p95") == pytest.approx(1.95996 * SIGMA, rel=0.03)
    lod, notes = lod_estimate(v, "mad", 2.0)
    med = np.median(v)
    assert lod == pytest.approx(med + 2 * 1.4826 * np.median(np.abs(v - med)), rel=1e-12)
    assert notes == []
    x = np.array([1.0, 2.0, 3.0, 4.0, 10.0, -5.0, 2.5, 3.5])  # Q25=2.375, Q75=3.625
    lo, hi = np.percentile(x, [25, 75])
    assert (
        outlier_mask(x, "iqr25").tolist()
        == ((x < lo - 1.5 * (hi - lo)) | (x > hi + 1.5 * (hi - lo))).tolist()
    )


def test_all_identical_values_are_named_not_hidden():
    lod, notes = lod_estimate(np.zeros(100), "p95")
    assert lod == 0.0 and any("identical" in n for n in notes)
    assert not outlier_mask(np.zeros(100), "iqr25").any()


def test_fewer_than_30_stable_points_warns_in_log_and_table(caplog):
    t = make_tracks(n_moving=40, n_stable=12, noise=0.01, seed=2)
    with caplog.at_level(logging.WARNING, logger="timelapse_velocity.kinematics"):
        k = compute_velocities(t, zones_gdf())
    per = k.lod[k.lod.interval != "all"]
    assert (per.n_points == 12).all() and len(per) == 4
    assert per.warning.str.contains(f"< {MIN_RELIABLE_LOD_POINTS}").all()
    allrow = k.lod[k.lod.interval == "all"].iloc[0]
    assert allrow.n_points == 48 and allrow.warning == ""
    assert "only 12 stable points" in caplog.text


def test_compute_velocities_with_tied_stable_points_gives_the_true_mean_lod():
    # stable points that keep their position in 80 % of the intervals (nearest-point
    # assignment) and otherwise step |N(0, SIGMA)| m/day east: Q25 = Q75 = 0
    n_st, dt = 3000, 7.0
    t = make_tracks(n_moving=40, n_stable=n_st, noise=0.0, seed=4, n_frames=3, dt_days=dt)
    rng = np.random.default_rng(5)
    step = np.where(rng.random((n_st, 2)) < 0.8, 0.0, rng.normal(0, SIGMA * dt, (n_st, 2)))
    walk = np.concatenate([np.zeros((n_st, 1)), np.cumsum(step, axis=1)], axis=1)
    st = (t.track_id >= 40).to_numpy()
    t.loc[st, "E"] += walk[t.track_id[st] - 40, t.frame[st]]
    k = compute_velocities(t, zones_gdf(), lod_rule="mean", outlier_rule="iqr25")
    per = k.lod[k.lod.interval != "all"]
    assert len(per) == 2
    # fences from Q10 = 0 / Q90 = the half-normal's median (ppf(0.75) sigma): a = 2.5 Q90;
    # the mean of the kept values: 0.2 E[x; x < a] / (0.8 + 0.2 P(x < a)) = 0.123 sigma
    a = 2.5 * norm.ppf(0.75)
    e_kept = SIGMA * np.sqrt(2 / np.pi) * (1 - np.exp(-(a**2) / 2))
    expected = 0.2 * e_kept / (0.8 + 0.2 * (2 * norm.cdf(a) - 1))
    v = k.velocities
    for _, r in per.iterrows():
        s = v[(v.zone == "stable") & (v.t_start == r.t_start)].v3d_m_per_day.to_numpy()
        assert np.percentile(s, 25) == np.percentile(s, 75) == 0.0  # tied
        assert r.lod_m_per_day == pytest.approx(expected, rel=0.1), (r.lod_m_per_day, expected)
        assert "quantiles tied" in r.warning
        assert r.n_points > 0.97 * n_st  # 1.8 % outliers, not 20 %


def _lod_of_a_small_scene():
    t = make_tracks(n_moving=30, n_stable=40, noise=0.01, seed=6)
    return compute_velocities(t, zones_gdf()), t


def test_lod_layer_in_gpkg_has_n_points_and_warning_per_interval(tmp_path):
    import pyogrio

    from timelapse_velocity.export.gpkg import write_gpkg

    k, t = _lod_of_a_small_scene()
    t3 = t.assign(reproj_px=0.1)
    path = tmp_path / "v.gpkg"
    write_gpkg(path, k.velocities, t3, k.lod, None, crs="EPSG:2056", metadata={})
    df = pyogrio.read_dataframe(path, layer="lod")
    info = pyogrio.read_info(path, layer="lod")
    fields = dict(zip(info["fields"], info["dtypes"]))
    assert fields["n_points"] == "int64" and fields["warning"] == "object"
    assert len(df) == 5 and list(df.interval)[-1] == "all"
    assert df.n_points.tolist() == [40, 40, 40, 40, 160]
    np.testing.assert_allclose(df.lod_m_per_day, k.lod.lod_m_per_day, rtol=1e-12)


def test_report_shows_the_lod_table_with_point_counts(tmp_path):
    from timelapse_velocity.export.report import write_report

    k, _ = _lod_of_a_small_scene()
    write_report(tmp_path, summary={"project": "t"}, tables={"Level of detection": k.lod})
    md = (tmp_path / "report.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| zone | interval"))
    assert "n_points" in header and "warning" in header
    assert sum(line.startswith("| stable |") for line in md.splitlines()) == 5


def test_zone_queries_fill_each_zone_up_to_the_spacing_limit():
    h, w = 400, 600
    big = np.zeros((h, w), bool)
    big[50:250, 40:300] = True  # 52,000 px: room for 300 at 8 px
    small = np.zeros((h, w), bool)
    small[300:340, 400:480] = True  # 3,200 px: 3200 / 64 = 50 points
    usable = np.ones((h, w), bool)
    usable[:, :100] = False  # the left of the big zone is unusable
    xy = zone_queries([big, small], 300, usable=usable)
    c, r = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
    in_big, in_small = big[r, c] & usable[r, c], small[r, c]
    assert (in_big | in_small).all()
    assert abs(in_big.sum() - 300) <= 6  # grid_queries' 2 % tolerance
    assert abs(in_small.sum() - 3200 / MIN_ZONE_SPACING_PX**2) <= 3
    d = np.hypot(*(xy[in_small][:, None] - xy[in_small][None]).transpose(2, 0, 1))
    assert d[d > 0].min() >= 0.9 * MIN_ZONE_SPACING_PX
    assert len(zone_queries([big, small], 0)) == 0
    tiny = np.zeros((h, w), bool)
    tiny[10:15, 10:15] = True  # 25 px: no room for one point
    assert len(zone_queries([tiny], 300)) == 0


def test_zone_pixel_masks_one_per_stable_polygon_through_the_rendering():
    import geopandas as gpd

    h, w = 60, 80
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    xyz = np.dstack([1000.0 + xx, 2000.0 - yy, np.full((h, w), 5.0)])  # E = x, N = -y
    xyz[:5] = np.nan  # no ground (sky)
    zones = gpd.GeoDataFrame(
        {"zone": ["stable", "moving", "stable"]},
        geometry=[
            shapely.box(1000, 1960, 1030, 2000),  # x 0..30, y 0..40
            shapely.box(1020, 1960, 1040, 2000),  # overlaps the first: moving wins
            shapely.box(1050, 1950, 1070, 1990),
        ],
        crs="EPSG:2056",
    )
    masks = zone_pixel_masks(xyz, zones, step=1)
    assert len(masks) == 2
    # interiors (shapely's contains: boundaries out); x = 20 lies on the moving box's edge
    exp0 = (xx > 0) & (xx <= 20) & (yy >= 5) & (yy < 40)
    assert (masks[0] == exp0).all()
    exp1 = (xx > 50) & (xx < 70) & (yy > 10) & (yy < 50)
    assert (masks[1] == exp1).all()
    coarse = zone_pixel_masks(xyz, zones, step=2)  # every 2nd px looked up
    assert (coarse[1] != exp1).mean() < 0.05


# --- real data: the authors' quantised 3D points of Wcam04, first batch --------------------
#: weeks left out of the "regular" LoD: the late-July event and the late-September weeks
#: where all ground moves (see test_kinematics.test_real_authors_points_weekly_...)
IRREGULAR_WEEKS = ["07-25", "08-01", "09-19", "09-26", "10-03"]
CAMERA_C = np.array([2628621.7, 1104518.2, 2799.2])  # the DLT fit of the folder's README


@pytest.mark.real
@real
def test_real_wcam04_lod_cannot_collapse_and_matches_the_published_lod():
    from timelapse_velocity.zones import read_zones

    tracks = authors_tracks3d()
    zones = read_zones(REAL / "zones_derived.gpkg", layer="zones")
    first = tracks[tracks.valid].groupby("track_id").first()
    rng_m = np.linalg.norm(first[["E", "N", "H"]].to_numpy() - CAMERA_C, axis=1)
    stable = shapely.contains_xy(
        zones[zones.zone == "stable"].geometry.union_all(), first.E, first.N
    )
    published = (0.007, 0.010)  # m/day, Hendrickx et al. 2025
    for name, keep in (
        ("all stable", first.index),
        # far stable ground (> 250 m): mostly exact zeros, IQR = 0 in most weeks
        ("far stable", first.index[~stable | (rng_m > 250)]),
    ):
        k = compute_velocities(
            tracks[tracks.track_id.isin(keep)], zones, lod_rule="mean", outlier_rule="iqr25"
        )
        per = k.lod[k.lod.interval != "all"]
        assert len(per) == 18 and (per.lod_m_per_day > 0).all(), name
        regular = ~per.t_start.dt.strftime("%m-%d").isin(IRREGULAR_WEEKS)
        med = per[regular].lod_m_per_day.median()  # measured 0.0085 (all), 0.0091 (far)
        assert published[0] <= med <= published[1], (name, med)
        v = k.velocities
        s = v[v.zone == "stable"]
        naive = []  # the plain rule: fences from Q25/Q75
        for _, g in s.groupby("t_start"):
            x = g.v3d_m_per_day.to_numpy()
            q1, q3 = np.percentile(x, [25, 75])
            naive.append(x[(x >= q1 - 1.5 * (q3 - q1)) & (x <= q3 + 1.5 * (q3 - q1))].mean())
        n_zero = int(np.sum(np.array(naive) == 0))
        if name == "far stable":
            assert n_zero >= 8, n_zero  # measured 10 of 18 weeks at 0 m/day
            assert per.warning.str.contains("quantiles tied").sum() == n_zero
            assert (per.n_points >= 30).all()  # measured 55-73 per week
        else:
            assert n_zero == 0 and (per.warning == "").all()
    # mad (median 0, MAD 0 in 8 weeks) no longer collapses either
    km = compute_velocities(tracks, zones, lod_rule="mad")
    per = km.lod[km.lod.interval != "all"]
    assert (per.lod_m_per_day > 0.01).all()  # measured 0.024-0.16
    assert per.warning.str.contains("MAD = 0").sum() >= 5


# --- the all-ground-outside-moving rule and the config keys --------------------------------
def test_outside_moving_ground_gives_the_lod_without_a_stable_polygon():
    t = make_tracks(n_moving=40, n_stable=120, noise=0.01, seed=7)
    full = zones_gdf()
    moving_only = full[full.zone == "moving"].reset_index(drop=True)
    ref = compute_velocities(t, full)  # stable polygon = that ground
    k = compute_velocities(t, moving_only, lod_ground="outside_moving")
    assert k.settings["lod_zone_source"] == "outside_moving"
    assert set(k.velocities.zone) == {"moving", "unassigned"}
    np.testing.assert_allclose(k.lod.lod_m_per_day, ref.lod.lod_m_per_day, rtol=1e-12)
    assert (k.lod.n_points[:-1] == 120).all()
    # the default still needs a stable polygon (here it falls back to derived zones)
    assert compute_velocities(t, moving_only).settings["lod_zone_source"] == "derived"
    with pytest.raises(Exception, match="lod_ground"):
        compute_velocities(t, full, lod_ground="everything")


def test_config_keys_stable_points_and_lod_ground(tmp_path):
    from test_config import FULL, write

    from timelapse_velocity.config import load_project
    from timelapse_velocity.errors import ConfigError

    (tmp_path / "images").mkdir()
    for name in ("uav_2023.laz", "points.csv", "zones.gpkg", "survey.csv"):
        (tmp_path / name).write_bytes(b"x")
    p = load_project(write(tmp_path, FULL))
    assert p.tracking.stable_points == 300 and p.kinematics.lod_ground == "stable"
    text = (
        FULL.replace("patch = 5", "patch = 5\nstable_points = 0")
        + '\n[kinematics]\nlod_ground = "outside_moving"\n'
    )
    p = load_project(write(tmp_path, text))
    assert p.tracking.stable_points == 0 and p.kinematics.lod_ground == "outside_moving"
    with pytest.raises(ConfigError, match=r"\[kinematics.lod_ground\].*one of"):
        load_project(write(tmp_path, FULL + '\n[kinematics]\nlod_ground = "all"\n'))
    with pytest.raises(ConfigError, match=r"\[tracking.stable_points\]"):
        load_project(write(tmp_path, FULL.replace("patch = 5", "patch = 5\nstable_points = -1")))
