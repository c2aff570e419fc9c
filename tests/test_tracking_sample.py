"""KLT tracker and stabilisation on the synthetic sample scene, against its exact truth.

The tracker runs directly on the sample frames (not through the pipeline) with the grid
queries of the pipeline (``grid_queries(W, H, 2000, mask=default_mask(frame 0))``) in the
pipeline's batches (11 frames, overlap 1: frames 0-10 and 10-20). Truth:
``true_pixel_tracks`` (ray cast + advection + projection with each frame's jittered camera).

Definitions used by the acceptance numbers (issue 4):
- textured terrain: a grid point whose material is visible (truth finite) in every frame of
  the batch and whose ground carries less than 50 % snow in every frame of the batch
  (``snow_cover`` of the truth; the remaining snow patches of frames 0-1 and the dusting of
  frame 20 hide the rock texture);
- tracked through a batch: in every frame of the batch the position is either observed
  (``TrackResult.valid``) or interpolated between observations (FLAG_INTERPOLATED);
- clear frame: truth/frames.csv fog == 0; fog frame: fog > 0 (frames 9 and 14);
- stable point: truth velocity exactly 0 at the point's ground position.
"""

from pathlib import Path

import numpy as np
import pytest

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
BATCH_FRAMES, OVERLAP, GRID_POINTS = 11, 1, 2000

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene():
    import cv2

    from timelapse_velocity.sample.render import snow_cover
    from timelapse_velocity.sample.scene import _tracer, _View, load_truth, true_pixel_tracks
    from timelapse_velocity.stabilize import estimate_homographies
    from timelapse_velocity.tracking import batch_ranges, default_mask, grid_queries, make_tracker

    if not (SAMPLE / "truth" / "scene.json").exists():
        pytest.skip(f"sample scene absent: {SAMPLE}")
    truth = load_truth(SAMPLE)
    frames_csv, model = truth["frames"], truth["model"]
    files = [SAMPLE / "images" / f for f in frames_csv["file"]]
    grey = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    h, w = grey[0].shape
    mask = default_mask(cv2.imread(str(files[0]))[..., ::-1])
    grid = grid_queries(w, h, GRID_POINTS, mask=mask)
    tracer = _tracer(truth)
    batches = []
    for s0, s1 in batch_ranges(len(files), BATCH_FRAMES, OVERLAP):
        idx = list(range(s0, s1))
        res = make_tracker("klt").track([grey[i] for i in idx], grid)
        true = true_pixel_tracks(SAMPLE, grid, s0, idx)
        visible = np.isfinite(true).all(axis=(0, 2))
        snowless = visible.copy()
        for j, i in enumerate(idx):
            kind = frames_csv.at[i, "snow_kind"]
            if isinstance(kind, str) and kind:
                view = _View(model, tracer, truth["cameras"][i], true[j, visible])
                cover = np.ones(visible.sum())
                cover[view.hit] = snow_cover(
                    model, view.x[view.hit], view.y[view.hit], view.z[view.hit], kind
                )
                snowless[np.flatnonzero(visible)[cover >= 0.5]] = False
        v0 = _View(model, tracer, truth["cameras"][s0], grid)
        speed = np.full(len(grid), np.nan)
        speed[v0.hit] = np.linalg.norm(model.velocity3d(v0.x[v0.hit], v0.y[v0.hit]), axis=1)
        batches.append(
            {
                "frames": idx,
                "res": res,
                "true": true,
                "textured": snowless,
                "stable": visible & (speed == 0),
                "fog": frames_csv["fog"].to_numpy()[idx] > 0,
            }
        )
    H = estimate_homographies(lambda i: grey[i], len(grey), 0, mask=mask)
    return {"batches": batches, "H": H, "n_grid": len(grid)}


def _good(res):
    from timelapse_velocity.tracking import FLAG_INTERPOLATED

    return res.valid | ((res.flags & FLAG_INTERPOLATED) > 0)


def test_grid_tracks_subpixel_in_clear_frames_and_within_1px_in_fog(scene):
    for b in scene["batches"]:
        res, tex = b["res"], b["textured"]
        err = np.linalg.norm(res.xy - b["true"], axis=2)[:, tex]
        valid, good = res.valid[:, tex], _good(res)[:, tex]
        clear = ~b["fog"]
        clear[0] = False
        med_clear = [np.median(err[t][valid[t]]) for t in np.flatnonzero(clear)]
        med_fog = [np.median(err[t][good[t]]) for t in np.flatnonzero(b["fog"])]
        print(
            f"frames {b['frames'][0]}-{b['frames'][-1]}: clear-frame median error px",
            np.round(med_clear, 3),
            "fog-frame",
            np.round(med_fog, 3),
        )
        assert max(med_clear) <= 0.3  # measured 0.03-0.15 px (0.15: snow dusting)
        assert all(m <= 1.0 for m in med_fog)  # measured 0.17-0.22 px
        assert b["fog"].any() == bool(med_fog)


def test_textured_grid_points_tracked_through_each_batch(scene):
    for b in scene["batches"]:
        tex = b["textured"]
        through = _good(b["res"])[:, tex].all(axis=0).mean()
        print(
            f"frames {b['frames'][0]}-{b['frames'][-1]}: {tex.sum()} of {scene['n_grid']} "
            "grid points "
            f"on textured terrain, tracked through the batch: {through:.3f}"
        )
        assert tex.sum() >= 0.6 * scene["n_grid"]
        assert through >= 0.9  # measured 0.99 and 0.92


def test_stable_points_still_after_stabilisation_and_shift_correction(scene):
    from timelapse_velocity.stabilize import apply_homography, homography_from_row
    from timelapse_velocity.stable_motion import fit_stable_motion

    H = scene["H"]
    assert H["ok"].all()
    for b in scene["batches"]:
        res, st = b["res"], b["stable"]
        assert st.sum() >= 50
        xy = np.where(_good(res)[..., None], res.xy, np.nan)
        ref = np.stack(
            [
                apply_homography(homography_from_row(H.iloc[i]), xy[j])
                for j, i in enumerate(b["frames"])
            ]
        )
        before = np.nanmedian(np.linalg.norm(np.diff(ref[:, st], axis=0), axis=2), axis=1)
        ref = fit_stable_motion(ref, st).apply(ref)
        motion = np.nanmedian(np.linalg.norm(np.diff(ref[:, st], axis=0), axis=2), axis=1)
        print(
            f"frames {b['frames'][0]}-{b['frames'][-1]}: stable points {st.sum()}, median apparent "
            f"motion per interval px: homography only {np.round(before, 3)}, + shift "
            f"correction {np.round(motion, 3)}"
        )
        # measured 0.02-0.05 clear, 0.09 and 0.14 at the fog frames (0.11 and 0.19 with the
        # paper's shift correction)
        assert motion.max() <= 0.2
