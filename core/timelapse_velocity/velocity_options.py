"""Tuning options of :func:`kinematics.compute_velocities`: one frozen dataclass, with the
default, choices and limits of each option declared once (:func:`schema.setting`).

``compute_velocities(tracks3d, zones, options=VelocityOptions(lod_rule="mean"))``, or a
setting changed by name: ``compute_velocities(tracks3d, zones, lod_rule="mean")``; a
project's ``[kinematics]`` section builds one with ``project.kinematics.options()``.
Velocities are m/day (86 400 s).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .errors import InputError
from .schema import declared, problems, setting


@dataclass(frozen=True)
class VelocityOptions:
    """How :func:`kinematics.compute_velocities` derives velocities, outliers and the LoD."""

    lod_rule: str = setting("p95", choices=declared("kinematics", "LOD_RULES"))
    """Level of detection from the stable ground: "p95", "mean2sd", "mad" or "mean"."""
    lod_k: float = setting(2.0, gt=0)
    """The k of the "mean2sd" and "mad" rules."""
    outlier_rule: str | None = setting(None, choices=declared("kinematics", "OUTLIER_RULES"))
    """None, "iqr25" or "iqr10" (per zone and interval; outliers leave the LoD)."""
    lod_ground: str = setting("stable", choices=declared("kinematics", "LOD_GROUNDS"))
    """Which tracks give the LoD: "stable" or "outside_moving"."""
    coherence_sigma: float = setting(3.0, min=0)
    """Velocities of the LoD's ground unlike their neighbours' by more sigma are flagged
    ``incoherent`` (0: no neighbour-coherence check)."""
    interval_frames: int = setting(1, min=1)
    """Frames per velocity interval (1: each frame to the next)."""
    min_dt_days: float = setting(0.5, min=0)
    """Shorter intervals (days) are dropped."""
    noise_m_per_day: float | None = setting(None, min=0)
    """Noise level passed to the derivation of zones when no stable zone is given (None:
    estimated)."""

    def __post_init__(self):
        for name, msg in problems(self):
            raise InputError(f"kinematics option {name}: {msg}", key=f"kinematics.{name}")

    def replace(self, **changes) -> VelocityOptions:
        """A copy with some options changed (checked like the constructor's)."""
        return dataclasses.replace(self, **changes)
