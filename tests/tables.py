"""Builders of the pipeline's tables for tests that write them by hand."""

from __future__ import annotations

import pandas as pd


def grid_track_row(track_id, frame, time, *, name="", **values) -> dict:
    """A row (or, with array arguments, the columns) of tracks3d.parquet for a grid point of
    batch 0: ``track_id``, ``frame``, ``time`` and the given ``values`` (x, y, E, N, H, ...)."""
    return dict(
        batch=0, track_id=track_id, kind="grid", name=name, frame=frame, time=time, **values
    )


def point_rows(point_id, times, xyz, **columns):
    """A point's positions as survey.csv / trajectory rows: point_id, time, E, N, H (from
    ``xyz`` (n, 3) m) and the given ``columns`` (e.g. source, batch)."""
    return pd.DataFrame(
        {"point_id": point_id, "time": times, "E": xyz[:, 0], "N": xyz[:, 1], "H": xyz[:, 2]}
        | columns
    )


def write_geotiff(path, array, *, crs, transform, nodata=None) -> None:
    """A GeoTIFF of ``array`` ((rows, cols) one band or (bands, rows, cols)) with GDAL, as a
    user's raster would come (``crs`` None: no CRS)."""
    import rasterio

    arr = array if array.ndim == 3 else array[None]
    profile = dict(driver="GTiff", width=arr.shape[2], height=arr.shape[1], count=arr.shape[0])
    with rasterio.open(
        path, "w", **profile, dtype=arr.dtype, crs=crs, transform=transform, nodata=nodata
    ) as ds:
        ds.write(arr)
