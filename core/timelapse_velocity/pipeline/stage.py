"""A pipeline stage, declared once in its module under ``pipeline/stages/``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


def no_inputs(project) -> list:
    """The input files of a stage that reads only upstream artifacts: none."""
    return []


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline.

    ``run(ctx) -> (outputs: list[Path], summary: dict)`` does the work and writes the
    outputs under the output folder. The fingerprint that decides whether it reruns holds
    the config ``sections`` (less the ``section.key`` names in ``ignore``), the signatures
    of the files ``inputs(project)`` names (None entries are dropped), the tokens of the
    ``upstream`` stages (whose results it reads) and the entries of ``extra(ctx)``, if any.
    """

    name: str
    run: Callable[..., tuple[list[Path], dict]]
    sections: tuple[str, ...]
    upstream: tuple[str, ...]
    inputs: Callable[..., list] = no_inputs
    extra: Callable[..., dict] | None = None
    ignore: tuple[str, ...] = ()
