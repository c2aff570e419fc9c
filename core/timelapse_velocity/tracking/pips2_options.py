"""Options of the PIPs++ tracker (``pips2/tracker.py``) a project sets in ``[tracking.pips2]``.

One frozen dataclass, units and limits per field; importing it does not import torch. The
checkpoint and the device are ``[tracking]`` keys (``checkpoint``, ``device``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import InputError
from ..schema import problems, setting


@dataclass(frozen=True)
class Pips2Options:
    """How PIPs++ runs on a batch (``method = "pips2"`` and the PIPs++ pass of
    ``"klt+pips2"``)."""

    iters: int = setting(16, min=1)
    """Refinement iterations per clip (16: the official code and the paper)."""
    resolution: tuple[int, int] | None = None
    """Working size ``[height, width]`` px the frames are resized to (bilinear; each at
    least 64 px), positions scaled back to the frames; None: full resolution (the paper).
    A smaller size makes PIPs++ usable on a CPU, less precise."""
    clip_frames: int | None = setting(None, min=2)
    """Longest clip given to the network at once (>= 2 frames); a longer batch is chained
    with a 1-frame overlap that carries the frame-0 template; None: the whole batch."""
    chunk_frames: int | None = setting(None, min=1)
    """Frames per encoder call (memory); None: automatic."""

    def __post_init__(self):
        for name, message in problems(self):
            raise InputError(f"PIPs++ option {name}: {message}", key=f"tracking.pips2.{name}")
        if self.resolution is not None:
            size = tuple(self.resolution)
            if len(size) != 2 or not all(float(v).is_integer() and v > 0 for v in size):
                raise InputError(
                    f"PIPs++ option resolution: expected [height, width] in whole pixels, "
                    f"got {self.resolution!r}",
                    key="tracking.pips2.resolution",
                )
            object.__setattr__(self, "resolution", tuple(int(v) for v in size))

    def tracker_options(self) -> dict:
        """The keyword options of :class:`pips2.tracker.Pips2Tracker` (``resolution``
        "full" for None)."""
        out = dataclasses.asdict(self)
        out["resolution"] = "full" if self.resolution is None else self.resolution
        return out
