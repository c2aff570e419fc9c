"""PIPs++ (Zheng et al. 2023) point tracker: model, strict checkpoint loading, Tracker adapter.

Importing this package does not import torch; the submodules do.
"""

from __future__ import annotations

__all__ = [
    "Pips2",
    "load_pips2",
    "make_official_layout_checkpoint",
    "Pips2Tracker",
    "PAPER",
    "DEMO",
]


def __getattr__(name):
    if name == "Pips2":
        from .model import Pips2

        return Pips2
    if name in ("load_pips2", "make_official_layout_checkpoint"):
        from . import checkpoint

        return getattr(checkpoint, name)
    if name in ("Pips2Tracker", "PAPER", "DEMO"):
        from . import tracker

        return getattr(tracker, name)
    raise AttributeError(name)
