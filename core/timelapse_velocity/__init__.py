"""Time-lapse Velocity: surface velocities from one fixed time-lapse webcam.

Track points through the image sequence, register the camera to a coloured point
cloud, back-project the tracks into CH1903+/LV95 and derive velocities (m/day),
levels of detection and validation tables against GNSS / total-station surveys.

The library functions of docs/library.md are importable from here (loaded on first use,
so that ``import timelapse_velocity`` stays light)::

    from timelapse_velocity import track_sequence, resect, compute_velocities
"""

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it (PEP 562 lazy attributes)
_LIBRARY = {
    "track_sequence": "sequence_tracking",
    "SequenceOptions": "sequence_tracking",
    "SequenceTracks": "sequence_tracking",
    "Camera": "camera",
    "resect": "resection",
    "read_pointcloud": "pointcloud",
    "backproject_tracks": "georeference",
    "compute_velocities": "kinematics",
    "VelocityOptions": "velocity_options",
    "read_zones": "zones",
    "zones_from_polygons": "zones",
    "zones_from_point_ids": "zones",
    "zones_from_raster": "zones",
    "zones_in_image": "zones",
    "label_points": "zones",
    "moving_pixels": "zones",
}
__all__ = ["__version__", *_LIBRARY]


def __getattr__(name):
    module = _LIBRARY.get(name)
    if module is None:
        raise AttributeError(f"module 'timelapse_velocity' has no attribute {name!r}")

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LIBRARY))
