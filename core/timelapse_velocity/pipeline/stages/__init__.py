"""The stage registry: every stage in pipeline order, each declared in its own module."""

from __future__ import annotations

from ..stage import Stage
from . import export, frames, georeference, kinematics, register, stabilize, track, validate

#: the stages in the order they run
REGISTRY: tuple[Stage, ...] = tuple(
    m.STAGE
    for m in (frames, register, stabilize, track, georeference, kinematics, validate, export)
)

#: name -> Stage
BY_NAME: dict[str, Stage] = {s.name: s for s in REGISTRY}
