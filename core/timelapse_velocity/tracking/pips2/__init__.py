"""PIPs++ (Zheng et al. 2023) point tracker: model, strict checkpoint loading, Tracker adapter.

Importing this package does not import torch; the model (:mod:`.model`) does, and the other
submodules import it when called.
"""

from __future__ import annotations

from .checkpoint import load_pips2, make_official_layout_checkpoint
from .tracker import DEMO, PAPER, Pips2Tracker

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
    raise AttributeError(name)
