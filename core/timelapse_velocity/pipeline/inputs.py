"""The project's input data as the stages read it: image mask, zones, survey, point cloud."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pandas as pd

from ..errors import InputError
from ..pointcloud import pointcloud_from_dem, read_pointcloud
from ..tracking.queries import default_mask
from ..validation import read_survey
from ..zones import read_zones

log = logging.getLogger(__name__)


def image_mask(ctx, ref_rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool usable-area mask of the reference frame: user mask or banner/sky detection."""
    cfg = ctx.project.images
    if cfg.mask is not None:
        m = cv2.imread(str(cfg.mask), cv2.IMREAD_GRAYSCALE)
        if m is None or m.shape != ref_rgb.shape[:2]:
            raise InputError(
                f"expected a readable mask image of size {ref_rgb.shape[1]}x{ref_rgb.shape[0]}",
                path=cfg.mask,
                key="images.mask",
            )
        return m > 127

    return default_mask(ref_rgb, banner_rows=cfg.banner_rows)


def load_zones(ctx):
    """Zone polygons (GeoDataFrame, project CRS) from the config, or None."""
    z = ctx.project.zones
    if z.path is None:
        return None

    return read_zones(z.path, project_crs=ctx.project.project.crs, field=z.field, layer=z.layer)


def load_survey(ctx) -> pd.DataFrame | None:
    """All survey sources of ``[validation]`` in one table (project CRS), or None."""
    parts = []
    for src in ctx.project.validation.sources():
        parts.append(
            read_survey(
                src.path,
                crs=src.crs,
                project_crs=ctx.project.project.crs,
                columns=src.columns or None,
                time_format=src.time_format,
                dayfirst=src.dayfirst,
                timezone=src.timezone or ctx.project.images.timezone,
                source=src.source,
            )
        )
    if not parts:
        return None
    return pd.concat(parts, ignore_index=True)


def load_pointcloud(ctx):
    """The project's point cloud (LAS/LAZ or DEM + orthophoto) in the project CRS, randomly
    subsampled (seed 0, reproducible) to ``pointcloud.max_points``; the counts go to the log
    and to ``ctx.cache['pointcloud_counts']`` (kept, read)."""
    pc, crs = ctx.project.pointcloud, ctx.project.project.crs
    if pc.path is not None:
        cloud = read_pointcloud(
            pc.path, crs=pc.crs, colour=pc.colour, project_crs=crs, max_points=pc.max_points
        )
    else:
        cloud = pointcloud_from_dem(pc.dem, pc.orthophoto, project_crs=crs, crs=pc.crs).subsample(
            pc.max_points, seed=0
        )
    n_read = cloud.n_source or len(cloud)
    if len(cloud) < n_read:
        log.info(
            "point cloud: %d of %d points kept (pointcloud.max_points = %d, random, seed 0)",
            len(cloud),
            n_read,
            pc.max_points,
        )
    ctx.cache["pointcloud_counts"] = (len(cloud), n_read)
    return cloud
