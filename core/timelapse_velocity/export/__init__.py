"""GIS deliverables written at the end of a run (docs/ARCHITECTURE.md §5, stable names).

- ``gpkg.write_gpkg`` -> ``velocities.gpkg`` (velocities / tracks / vectors / lod /
  validation / zones layers, QGIS default styles in ``layer_styles``);
- ``rasters.write_monthly_rasters`` -> ``rasters/velocity_YYYY-MM.tif`` + ``velocity_mean.tif``
  (COG, m/day, count band);
- ``laz.write_tracks_laz`` -> ``tracks3d.laz``;
- ``tables`` -> ``validation.csv``, per-zone interval summaries (ISO 8601 times);
- ``figures`` -> PNG figures; ``report.write_report`` -> ``report.html`` / ``report.md``.

Submodules are imported on demand (``from timelapse_velocity.export import gpkg``) so
importing the package stays light.
"""

__all__ = ["gpkg", "rasters", "laz", "tables", "figures", "report"]
