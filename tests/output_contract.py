"""The output contract as users rely on it (docs/ARCHITECTURE.md section 5), written out
once for the tests, independently of the code that writes it: stable field names that may be
added to but never renamed."""

#: fields of the ``velocities`` layer of velocities.gpkg
VELOCITY_FIELDS = """
track_id t_start t_end dt_days dx_m dy_m dz_m v3d_m_per_day vh_m_per_day azimuth_deg zone
above_lod sigma_m x_px y_px interpolated filled
""".split()
#: the first columns of validation.csv, in this order
VALIDATION_FIELDS = """
point_id source n_epochs first last sd_line_ref_m sd_line_img_m diff_x_m diff_y_m diff_z_m
diff_total_m diff_direction_deg centroid_offset_m v_ref_m_per_day v_img_m_per_day
""".split()
