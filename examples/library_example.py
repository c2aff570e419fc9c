"""The library API on the bundled sample scene, without the pipeline (docs/library.md).

    PYTHONPATH=core python examples/library_example.py [SAMPLE_DIR]

1. camera: resection from 2D-3D control points, starting from the approximate camera of
   sample_data/project.toml. The sample has no clicked control points, so they are made
   here: points of the UAV cloud projected with the true camera (truth/camera.json) plus
   0.3 px of noise, in the format of the project's ``registration.gcps`` CSV.
2. tracks: every image stabilised to the first one (the moving zone left out), a 2000-point
   grid and the survey points tracked in batches of 11 frames, shift-corrected.
3. 3D: the tracks back-projected through the rendering of the cloud by that camera.
4. velocities and LoD with zones from the polygons of zones.gpkg, from a label raster in
   LV95 (band 4 of truth/velocity.tif: 1 = moving, 0 = stable) and from lists of point ids
   (the survey points: TS11 and TS12 stand on stable ground).

Prints the median 3D velocity of the moving zone for each and the truth of the synthetic
scene at the same points; ``main()`` returns them (tests/test_library_example.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from timelapse_velocity import (
    Camera,
    SequenceOptions,
    backproject_tracks,
    compute_velocities,
    moving_pixels,
    read_pointcloud,
    read_zones,
    resect,
    track_sequence,
    zones_from_point_ids,
    zones_from_raster,
    zones_in_image,
)
from timelapse_velocity.render import render

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


def control_points(
    sample: Path, cloud, *, n: int = 60, noise_px: float = 0.3, seed: int = 0
) -> pd.DataFrame:
    """Stand-in for clicked control points: DataFrame[id, x_px, y_px, E, N, H]."""
    truth = Camera.load_json(sample / "truth" / "camera.json")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cloud.xyz), 20000, replace=False)
    px, depth = truth.project(cloud.xyz[pick])
    seen = (depth > 0) & truth.in_image(px, margin=10)
    xyz = cloud.xyz[pick][seen][:n]
    px = px[seen][:n] + rng.normal(0.0, noise_px, (len(xyz), 2))
    return pd.DataFrame(
        {
            "id": np.arange(len(xyz)),
            "x_px": px[:, 0],
            "y_px": px[:, 1],
            "E": xyz[:, 0],
            "N": xyz[:, 1],
            "H": xyz[:, 2],
        }
    )


def survey_points(sample: Path, camera: Camera, t0) -> pd.DataFrame:
    """The survey points at time ``t0`` in the reference image -> DataFrame[name, x, y]."""
    from timelapse_velocity.validation import read_survey, survey_positions_at

    survey = pd.concat(
        [
            read_survey(sample / "survey.csv", crs="EPSG:21781"),
            read_survey(sample / "gnss.csv", crs="EPSG:2056"),
        ]
    )
    pos = survey_positions_at(survey, [t0])
    px, depth = camera.project(pos[["E", "N", "H"]].to_numpy(float))
    seen = (depth > 0) & camera.in_image(px, margin=4)
    return pd.DataFrame(
        {"name": pos["point_id"][seen].astype(str), "x": px[seen, 0], "y": px[seen, 1]}
    )


def moving_velocities(kin, sample: Path, kind: str) -> dict:
    """The moving zone's ``kind`` intervals (outliers out) against the truth of the
    synthetic scene at the same places: median v3d and true median (m/day), median
    absolute error (m/day), number of intervals."""
    from timelapse_velocity.sample.scene import true_velocity_at

    v = kin.velocities
    g = v[(v["zone"] == "moving") & (v["kind"] == kind) & ~v["outlier"]]
    v0 = true_velocity_at(sample, g["E"], g["N"])
    v1 = true_velocity_at(sample, g["E"] + g["dx_m"], g["N"] + g["dy_m"])
    truth = 0.5 * (np.linalg.norm(v0, axis=1) + np.linalg.norm(v1, axis=1))
    return {
        "median_m_per_day": float(g["v3d_m_per_day"].median()),
        "truth_m_per_day": float(np.median(truth)),
        "median_abs_error_m_per_day": float(np.median(np.abs(g["v3d_m_per_day"] - truth))),
        "n": int(len(g)),
    }


def main(sample: Path = SAMPLE) -> dict:
    sample = Path(sample)
    paths = sorted((sample / "images").glob("*.jpg"))
    times = pd.to_datetime([p.stem[1:16] for p in paths], format="%y%m%d%H%M%S%f").tz_localize(
        "Europe/Zurich"
    )

    # 1. camera from 2D-3D pairs
    cloud = read_pointcloud(sample / "uav_2022.laz")
    approx = Camera.from_pose(
        1024,
        768,
        (2628620.6, 1104519.2, 2803.9),
        36.1,
        7.8,
        0.0,
        focal_length_mm=4.70,
        pixel_size_um=5.6,
    )
    gcps = control_points(sample, cloud)
    fit = resect(
        gcps[["x_px", "y_px"]].to_numpy(),
        gcps[["E", "N", "H"]].to_numpy(),
        approx,
        distortion="k1k2",
    )
    camera = fit.camera
    print(f"resection: {fit.n_inliers} of {len(gcps)} control points, RMSE {fit.rmse_px:.2f} px")

    # 2. zones and tracks
    rendering = render(cloud, camera)
    polygons = read_zones(sample / "zones.gpkg")
    in_image = zones_in_image(rendering.xyz, polygons)
    tracked = track_sequence(
        paths,
        times=times,
        points=survey_points(sample, camera, times[0]),
        exclude=moving_pixels(rendering.xyz, polygons),
        stable=in_image.mask("stable"),
        options=SequenceOptions(batch_frames=11),
    )
    h = tracked.homographies
    print(
        f"tracks: {len(tracked.queries)} grid points, {int(tracked.stable.sum())} stable, "
        f"{int(h['ok'].sum())} of {len(h)} frames stabilised"
    )

    # 3. back-projection, 4. velocities and LoD with each form of zones
    t3 = backproject_tracks(tracked.tracks, camera, rendering, rmse_px=fit.rmse_px)
    zone_sets = {
        "polygons": (polygons, "grid"),
        "raster": (
            zones_from_raster(
                sample / "truth" / "velocity.tif", {0: "stable", 1: "moving"}, band=4
            ),
            "grid",
        ),
        "point ids": (
            zones_from_point_ids(
                {
                    "moving": ["TS01", "TS02", "TS03", "TS04", "TS05", "GNSS1"],
                    "stable": ["TS11", "TS12"],
                },
                key="name",
            ),
            "named",
        ),
    }
    out = {"resection_rmse_px": fit.rmse_px, "n_grid": len(tracked.queries)}
    for label, (zones, kind) in zone_sets.items():
        kin = compute_velocities(t3, zones, focal_px=camera.focal_px, rmse_px=fit.rmse_px)
        m = moving_velocities(kin, sample, kind)
        m["lod_m_per_day"] = float(
            kin.lod.loc[kin.lod["interval"] == "all", "lod_m_per_day"].iloc[0]
        )
        print(
            f"zones from {label:9s}: moving-zone median {m['median_m_per_day']:.4f} m/day "
            f"(truth {m['truth_m_per_day']:.4f}, median error "
            f"{m['median_abs_error_m_per_day']:.4f}) over {m['n']} intervals of {kind} "
            f"points; LoD {m['lod_m_per_day']:.4f} m/day"
        )
        out[label] = m
    return out


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else SAMPLE)
