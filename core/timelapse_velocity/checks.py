"""``timelapse-velocity check``: validate a project's inputs before a long run.

Checks that the project file parses, files exist, CRSs are known, images are readable and
their timestamps parse, the point cloud has the colour asked for and the camera lies inside
its extent, and the zone and survey files read. Cheap: reads headers, decodes few images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera_config import approximate_camera, given_camera
from .config import load_project
from .crs import transform_xyz
from .errors import InputError, TimelapseVelocityError
from .frames import list_images, read_image, scan_times
from .reference_series import read_reference_series
from .validation import read_survey
from .zones import read_zones


@dataclass
class CheckReport:
    lines: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def ok(self, text):
        self.lines.append(f"ok    {text}")

    def fail(self, text):
        self.errors.append(text)

    def notice(self, text):
        """Information that is not a problem (shown, the check still passes)."""
        self.lines.append(f"note  {text}")


def _pointcloud_header(path: Path, project_crs: str, cfg_crs: str | None, colour: str):
    """(bounds (xmin, ymin, xmax, ymax) in the project CRS, n_points, crs) from a LAS header."""
    import laspy

    try:
        with laspy.open(str(path)) as f:
            h = f.header
            dims = set(h.point_format.dimension_names)
            n = h.point_count
            crs = h.parse_crs()
            mins, maxs = h.mins, h.maxs
    except Exception as exc:  # laspy raises several types for broken files
        raise InputError(
            f"cannot read the LAS/LAZ header ({exc})", path=path, key="pointcloud.path"
        ) from None
    if n == 0:
        raise InputError("the point cloud holds no points", path=path, key="pointcloud.path")
    if colour == "rgb" and not {"red", "green", "blue"} <= dims:
        raise InputError(
            "the point cloud has no RGB colour (point format "
            f'{h.point_format.id}); set pointcloud.colour = "intensity" or use a '
            "coloured cloud",
            path=path,
            key="pointcloud.colour",
        )
    src = crs.to_string() if crs is not None else cfg_crs
    if src is None:
        raise InputError(
            'the file carries no CRS; set pointcloud.crs (e.g. "EPSG:2056")',
            path=path,
            key="pointcloud.crs",
        )
    corners = np.array(
        [
            [mins[0], mins[1], mins[2]],
            [maxs[0], maxs[1], maxs[2]],
            [mins[0], maxs[1], mins[2]],
            [maxs[0], mins[1], maxs[2]],
        ]
    )
    c = transform_xyz(corners, src, project_crs)
    return (c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()), n, src


def check_project(path) -> CheckReport:
    """Run all checks; never raises for bad input (errors are collected in the report)."""
    rep = CheckReport()
    try:
        project = load_project(path)
    except TimelapseVelocityError as exc:
        rep.fail(str(exc))
        return rep
    rep.ok(f"project file {project.path} (CRS {project.project.crs})")
    im = project.images
    try:
        paths = list_images(im.dir, im.pattern)
        if not paths:
            raise InputError(f"no images match {im.pattern!r}", path=im.dir, key="images.pattern")
        times = scan_times(
            paths, timestamp=im.timestamp, fmt=im.filename_time_format, timezone=im.timezone
        )
        bad = times[times["time"].isna()]
        rep.ok(
            f"{len(paths)} images, {times['time'].min()} .. {times['time'].max()}"
            + (f", {len(bad)} with unparseable times (skipped)" if len(bad) else "")
        )
        sample = [paths[0], paths[len(paths) // 2], paths[-1]]
        sizes = set()
        for p in dict.fromkeys(sample):
            img = read_image(p, gray=True)
            sizes.add(img.shape[::-1])
        if len(sizes) > 1:
            rep.fail(
                f"images of different sizes in {im.dir}: {sorted(sizes)}; expected one "
                "size for the whole series"
            )
        else:
            rep.ok(f"images readable, size {next(iter(sizes))[0]}x{next(iter(sizes))[1]}")
    except TimelapseVelocityError as exc:
        rep.fail(str(exc))
        return rep
    w, h = next(iter(sizes))
    pc = project.pointcloud
    if project.image_plane:
        rep.notice(
            "no [pointcloud] (nor DEM): results will be in image coordinates only "
            "(pixel tracks, px/day); add a point cloud later to get metres, the tracks "
            "are reused"
        )
    try:
        if project.camera.file is not None:
            cam, _ = given_camera(project, w, h)
            rep.ok(
                f"known camera {project.camera.file.name} ({cam.width}x{cam.height} px, "
                f"focal {cam.focal_px:.1f} px): registration will be skipped"
            )
        elif not project.image_plane:
            cam = approximate_camera(project, w, h)
        if pc.path is not None:
            bounds, n, src = _pointcloud_header(pc.path, project.project.crs, pc.crs, pc.colour)
            rep.ok(f"point cloud {pc.path.name}: {n} points, CRS {src}")
            xmin, ymin, xmax, ymax = bounds
            E, N = cam.C[:2]
            margin = 500.0
            if not (xmin - margin <= E <= xmax + margin and ymin - margin <= N <= ymax + margin):
                raise InputError(
                    f"the camera position ({E:.1f}, {N:.1f}) lies outside the point cloud "
                    f"extent E {xmin:.1f}..{xmax:.1f}, N {ymin:.1f}..{ymax:.1f} (+{margin:.0f} m)",
                    path=project.path,
                    key="camera.position",
                )
            rep.ok("camera position inside the point cloud extent")
    except TimelapseVelocityError as exc:
        rep.fail(str(exc))
    if project.zones.path is not None:
        try:
            z = read_zones(
                project.zones.path,
                project_crs=project.project.crs,
                field=project.zones.field,
                layer=project.zones.layer,
            )
            vals = sorted(set(z[project.zones.field] if project.zones.field in z else z["zone"]))
            rep.ok(f"zones {project.zones.path.name}: {', '.join(map(str, vals))}")
            if "stable" not in vals:
                rep.fail(
                    f"{project.zones.path}: [zones.field] has no 'stable' polygon; the "
                    "level of detection needs one"
                )
        except TimelapseVelocityError as exc:
            rep.fail(str(exc))
    for src in project.validation.sources():
        try:
            s = read_survey(
                src.path,
                crs=src.crs,
                project_crs=project.project.crs,
                columns=src.columns or None,
                time_format=src.time_format,
                dayfirst=src.dayfirst,
                timezone=src.timezone or im.timezone,
                source=src.source,
            )
            rep.ok(f"survey {src.path.name}: {s['point_id'].nunique()} points, {len(s)} epochs")
        except TimelapseVelocityError as exc:
            rep.fail(str(exc))
    for i, ref in enumerate(project.validation.reference):
        try:
            r = read_reference_series(
                ref.path,
                columns=ref.columns or None,
                time_format=ref.time_format,
                dayfirst=ref.dayfirst,
                timezone=ref.timezone or im.timezone,
                units=ref.units,
                name=ref.name,
                key=f"validation.reference[{i}]",
            )
            rep.ok(f"reference series {ref.path.name}: {len(r)} intervals")
        except TimelapseVelocityError as exc:
            rep.fail(str(exc))
    return rep
