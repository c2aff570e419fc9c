"""Time-lapse Velocity: surface velocities from one fixed time-lapse webcam.

Track points through the image sequence, register the camera to a coloured point
cloud, back-project the tracks into CH1903+/LV95 and derive velocities (m/day),
levels of detection and validation tables against GNSS / total-station surveys.
"""
__version__ = "0.1.0"
