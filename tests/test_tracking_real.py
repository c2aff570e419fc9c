"""KLT tracking on real Wcam04 frames compared with the authors' PIPs++ tracks.

First batch of the paper: 19 weekly frames (2022-06-06 .. 2022-10-10, 2048x1536), the
authors' 45x45 grid (``authors_pips_tracks/m220606170502705_raw_points1.txt``) as queries.
Per-point zone: the point's LV95 position from ``authors_3d/tracked_coordinates_1.txt``
inside the ``moving`` / ``stable`` polygon of ``zones_derived.gpkg`` (points never
referenced by the authors have no zone and are left out of the zone statistics).

Stable-area apparent motion per week: our tracks mapped to the reference frame by the
stabilisation homographies, then the paper's residual-shift correction (median stable-area
displacement per frame) applied; |position(t) - position(t-1)| median over stable points.
A "clear week" is an interval whose two frames were both stabilised (ok) and in which at
least half of the stable points were observed (not lost, not interpolated).

Run ``python tests/test_tracking_real.py docs/img/tracking_vs_pips_wcam04.png`` to redraw
the figure in docs/.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path

REAL = REAL_DATA
STEM = "m220606170502705"
N_FRAMES = 19


def first_batch(real: Path = REAL) -> tuple[list, np.ndarray]:
    """The first batch's files (19 paths), frames (grey uint8) and the authors' PIPs++
    positions (19, 2025, 2) px -> (files, frames, pips)."""
    import cv2

    files = sorted((real / "images").glob("*.jpg"))[:N_FRAMES]
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    pips = np.stack(
        [
            np.loadtxt(real / "authors_pips_tracks" / f"{STEM}_raw_points{k}.txt")
            for k in range(1, N_FRAMES + 1)
        ]
    )
    return files, frames, pips


def analyse(
    real: Path = REAL, klt_options: dict | None = None, *, fill_from_pips: bool = False
) -> dict:
    """Track the first batch (KLT, default options changed by ``klt_options``) and compare
    with PIPs++ -> dict of arrays (see keys below). ``fill_from_pips``: the frames KLT did
    not observe filled from the authors' PIPs++ tracks (``tracking.gap_fill``: what
    ``method = "klt+pips2"`` does with the official checkpoint)."""
    import cv2
    import geopandas as gpd
    import pandas as pd
    import shapely

    from timelapse_velocity.stabilize import (
        apply_homography,
        estimate_homographies,
        homography_from_row,
    )
    from timelapse_velocity.stable_motion import fit_stable_motion
    from timelapse_velocity.tracking import (
        FLAG_FILLED,
        FLAG_INTERPOLATED,
        TrackResult,
        default_mask,
        make_tracker,
    )
    from timelapse_velocity.tracking.gap_fill import fill_gaps

    files, frames, pips = first_batch(real)  # pips (S, 2025, 2)
    ids = pd.read_csv(real / "authors_3d" / "tracked_coordinates_1.txt", sep="\t")
    zones = gpd.read_file(real / "zones_derived.gpkg", layer="zones")
    pts = shapely.points(ids["X"].to_numpy(), ids["Y"].to_numpy())
    zone = np.full(pips.shape[1], "", dtype=object)
    for _, row in zones.iterrows():
        zone[ids["ID"].to_numpy()[shapely.contains(row.geometry, pts)]] = row["zone"]
    stable, moving = zone == "stable", zone == "moving"

    tracker = make_tracker("klt", **(klt_options or {}))
    res = tracker.track(frames, pips[0])
    if fill_from_pips:
        ones = np.ones(pips.shape[:2])
        res = fill_gaps(res, TrackResult(pips, ones, np.zeros_like(ones)))
    good = res.valid | ((res.flags & (FLAG_INTERPOLATED | FLAG_FILLED)) > 0)
    ours = np.where(good[..., None], res.xy, np.nan)

    mask = default_mask(cv2.imread(str(files[0]))[..., ::-1])
    H = estimate_homographies(lambda i: frames[i], len(frames), 0, mask=mask)
    Hs = [homography_from_row(H.iloc[i]) for i in range(len(frames))]

    def stabilised(xy, left_out=None):
        """Mapped to the reference frame and shift-corrected; the correction fitted without
        the positions ``left_out`` (S, N) (filled ones, as the track stage does)."""
        ref = np.stack([apply_homography(Hs[i], xy[i]) for i in range(len(xy))])
        fit = ref if left_out is None else np.where(left_out[..., None], np.nan, ref)
        return fit_stable_motion(fit, stable, targets=moving).apply(ref)

    filled = (res.flags & FLAG_FILLED) > 0
    ours_ref, pips_ref = stabilised(ours, filled), stabilised(pips)
    weekly = lambda xy: np.linalg.norm(np.diff(xy, axis=0), axis=2)  # noqa: E731 (S-1, N)
    diff = np.linalg.norm(ours - pips, axis=2)  # raw px, (S, N)
    observed = res.valid[:, stable].mean(axis=1)
    clear = (
        H["ok"].to_numpy()[1:]
        & H["ok"].to_numpy()[:-1]
        & (observed[1:] >= 0.5)
        & (observed[:-1] >= 0.5)
    )
    with np.errstate(invalid="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = {
                "dates": [f.stem[1:7] for f in files],
                "xy": ours,  # (S, N, 2) raw px, NaN where not tracked
                "filled": filled,  # (S, N)
                "pips": pips,  # (S, N, 2) raw px, the authors' PIPs++ tracks
                "queries": pips[0],
                "stable": stable,
                "moving": moving,
                "diff": diff,
                "ours_stable_week": np.nanmedian(weekly(ours_ref)[:, stable], axis=1),
                "pips_stable_week": np.nanmedian(weekly(pips_ref)[:, stable], axis=1),
                "ours_moving_week": np.nanmedian(weekly(ours_ref)[:, moving], axis=1),
                "pips_moving_week": np.nanmedian(weekly(pips_ref)[:, moving], axis=1),
                "ours_stable_cum": np.nanmedian(
                    np.linalg.norm(ours_ref - ours_ref[0], axis=2)[:, stable], axis=1
                ),
                "pips_stable_cum": np.nanmedian(
                    np.linalg.norm(pips_ref - pips_ref[0], axis=2)[:, stable], axis=1
                ),
                "diff_stable": np.nanmedian(diff[:, stable], axis=1),
                "diff_moving": np.nanmedian(diff[:, moving], axis=1),
                "tracked_stable": good[:, stable].all(axis=0).mean(),
                "tracked_moving": good[:, moving].all(axis=0).mean(),
                "observed_stable": observed,
                "clear_week": clear,
                "h_ok": H["ok"].to_numpy(),
                "h_rmse": H["rmse_px"].to_numpy(),
            }
    return out


@pytest.fixture(scope="module")
def wcam04():
    pytest.importorskip("geopandas")
    if not (REAL / "authors_pips_tracks").exists():
        pytest.skip(f"real data absent: {REAL}")
    return analyse()


@pytest.mark.slow
@pytest.mark.real
def test_wcam04_stable_area_still_and_close_to_authors_pips(wcam04):
    r = wcam04
    print("weeks:", r["dates"])
    print(
        "stable-area median apparent motion per week px, KLT:", np.round(r["ours_stable_week"], 2)
    )
    print("                                          PIPs++:", np.round(r["pips_stable_week"], 2))
    print("moving-area median motion per week px, KLT:", np.round(r["ours_moving_week"], 2))
    print("                                     PIPs++:", np.round(r["pips_moving_week"], 2))
    print("median |KLT - PIPs++| px per frame, stable:", np.round(r["diff_stable"], 2))
    print("                                    moving:", np.round(r["diff_moving"], 2))
    print("stable-area drift from frame 1 px, KLT:", np.round(r["ours_stable_cum"], 2))
    print("                                PIPs++:", np.round(r["pips_stable_cum"], 2))
    print("clear weeks:", r["clear_week"].astype(int), "homography ok:", r["h_ok"].astype(int))
    print(
        f"tracked through the batch: stable {r['tracked_stable']:.3f}, "
        f"moving {r['tracked_moving']:.3f}"
    )
    assert r["stable"].sum() >= 100 and r["moving"].sum() >= 100
    clear = r["clear_week"]
    assert clear.sum() >= 12  # most weeks are usable
    # still ground stays still: < 1 px per week after stabilisation and shift correction
    assert np.nanmax(r["ours_stable_week"][clear]) < 1.0
    assert np.nanmedian(r["ours_stable_week"][clear]) < 0.3  # measured 0.255 px
    # tracked through the 19 frames (observed or interpolated): measured 0.733 stable, 0.273
    # moving (0.715 / 0.255 before the frame after an unusable one was chained from the
    # last usable frame)
    assert r["tracked_stable"] >= 0.72 and r["tracked_moving"] >= 0.26
    # the moving area moves by a similar amount in both trackers: weekly medians within 1 px
    # in nearly every clear week (measured: 15 of 16, median difference 0.29 px); in the
    # last week (long shadows) the PIPs++ step doubles (2.38 px against 1.1-1.7 px in the
    # other weeks) while ours stays at 1.23 px (1.8 px with the paper's shift correction:
    # "auto" takes a homography there, which predicts the held-out stable tracks better)
    both = clear & np.isfinite(r["pips_moving_week"])
    diff_week = np.abs(r["ours_moving_week"][both] - r["pips_moving_week"][both])
    assert np.median(diff_week) < 0.5 and np.mean(diff_week < 1.0) >= 0.9
    # cumulative difference to PIPs++ in the stable area stays within a few px
    assert np.nanmax(r["diff_stable"]) < 3.0


@pytest.mark.slow
@pytest.mark.real
def test_wcam04_klt_filled_from_pips_follows_the_moving_area_through(wcam04):
    """``method = "klt+pips2"`` on the first batch, the authors' PIPs++ tracks standing in for
    the network (the official checkpoint is not part of the project): every point followed
    through the 19 frames, the stable ground nearly as still as with KLT alone."""
    r = analyse(fill_from_pips=True)
    print(
        f"filled from PIPs++: tracked through stable {r['tracked_stable']:.3f}, moving "
        f"{r['tracked_moving']:.3f}; stable weekly motion, median of the clear weeks "
        f"{np.nanmedian(r['ours_stable_week'][r['clear_week']]):.3f} px (KLT alone "
        f"{np.nanmedian(wcam04['ours_stable_week'][wcam04['clear_week']]):.3f}, PIPs++ "
        f"{np.nanmedian(wcam04['pips_stable_week'][wcam04['clear_week']]):.3f})"
    )
    assert np.array_equal(r["clear_week"], wcam04["clear_week"])  # KLT's observations decide
    assert r["tracked_moving"] >= 0.6 and r["tracked_stable"] >= 0.95  # measured 1.0 / 1.0
    # measured 0.295 px (KLT alone 0.256, PIPs++ alone 0.587): the points KLT gives up carry
    # the network's noise from there on
    week = r["ours_stable_week"][r["clear_week"]]
    assert np.nanmedian(week) < 0.3 and np.nanmax(week) < 1.0
    assert np.nanmedian(week) < 0.6 * np.nanmedian(wcam04["pips_stable_week"][r["clear_week"]])


def figure(r: dict, out: Path) -> None:
    """Write the comparison figure (histograms + per-week medians) to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    last = r["diff"][-1]
    bins = np.linspace(0, 6, 61)
    for sel, name, colour in (
        (r["stable"], "stable", "tab:blue"),
        (r["moving"], "moving", "tab:red"),
    ):
        v = last[sel]
        v = v[np.isfinite(v)]
        ax[0].hist(
            np.clip(v, 0, 6),
            bins=bins,
            alpha=0.6,
            color=colour,
            label=f"{name} (n={len(v)}, median {np.median(v):.2f} px)",
        )
    ax[0].set_xlabel(f"|KLT - PIPs++| in frame {len(r['dates'])} (px, clipped at 6)")
    ax[0].set_ylabel("grid points")
    ax[0].set_title("Difference after 18 weeks, raw image px")
    ax[0].legend()
    k = np.arange(1, len(r["dates"]))
    ax[1].plot(k, r["diff_stable"][1:], "o-", color="tab:blue", label="stable")
    ax[1].plot(k, r["diff_moving"][1:], "s-", color="tab:red", label="moving")
    ax[1].plot(
        k,
        r["ours_stable_cum"][1:],
        "o--",
        color="tab:green",
        label="stable, KLT drift from frame 1 (stabilised)",
    )
    ax[1].plot(
        k,
        r["pips_stable_cum"][1:],
        "x--",
        color="tab:purple",
        label="stable, PIPs++ drift from frame 1 (stabilised)",
    )
    ax[1].set_xlabel("frame (week) of the batch")
    ax[1].set_ylabel("median (px)")
    ax[1].set_title("|KLT - PIPs++| per frame, and stable-area drift")
    ax[1].legend(fontsize=7)
    x = np.arange(len(k))
    ax[2].bar(x - 0.2, r["ours_stable_week"], 0.4, color="tab:blue", label="KLT stable")
    ax[2].bar(x + 0.2, r["pips_stable_week"], 0.4, color="tab:cyan", label="PIPs++ stable")
    ax[2].plot(x, r["ours_moving_week"], "o-", color="tab:red", label="KLT moving")
    ax[2].plot(x, r["pips_moving_week"], "x--", color="tab:orange", label="PIPs++ moving")
    for i in np.flatnonzero(~r["clear_week"]):
        ax[2].axvspan(i - 0.5, i + 0.5, color="0.85", zorder=0)
    ax[2].set_xticks(
        x, [f"{a}-{b}" for a, b in zip(r["dates"][:-1], r["dates"][1:])], rotation=70, fontsize=6
    )
    ax[2].set_ylabel("median weekly motion (px)")
    ax[2].set_title(
        "Weekly apparent motion, stabilised + shift-corrected\n(grey: not a clear week)"
    )
    ax[2].legend(fontsize=7)
    fig.suptitle(
        "Wcam04, first batch (19 frames, 45x45 authors' grid): our KLT vs the authors' PIPs++"
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    result = analyse()
    for key in (
        "ours_stable_cum",
        "pips_stable_cum",
        "ours_stable_week",
        "pips_stable_week",
        "ours_moving_week",
        "pips_moving_week",
        "diff_stable",
        "diff_moving",
        "observed_stable",
        "clear_week",
        "h_ok",
        "h_rmse",
    ):
        print(key, np.round(np.asarray(result[key], float), 3).tolist())
    print(
        "tracked_stable",
        result["tracked_stable"],
        "tracked_moving",
        result["tracked_moving"],
        "n stable",
        int(result["stable"].sum()),
        "n moving",
        int(result["moving"].sum()),
    )
    print(
        "last-frame diff percentiles stable",
        np.nanpercentile(result["diff"][-1, result["stable"]], [25, 50, 75, 90]).round(2),
        "moving",
        np.nanpercentile(result["diff"][-1, result["moving"]], [25, 50, 75, 90]).round(2),
    )
    figure(result, Path(sys.argv[1] if len(sys.argv) > 1 else "tracking_vs_pips_wcam04.png"))
