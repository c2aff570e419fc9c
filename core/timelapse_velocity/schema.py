"""Declared settings: a dataclass field carries its default, choices and limits once.

``setting(2.5, gt=0)`` or ``setting("klt", choices=declared("tracking", "available_trackers"))``
returns a :func:`dataclasses.field` whose metadata the project reader (:mod:`.config`) and the
options objects (e.g. ``RegistrationOptions``) check values against:

- ``choices``: a sequence (or mapping: its keys), or a zero-argument callable returning one,
  called when a value is checked so that a registry that grows later is honoured;
- ``min`` / ``max``: inclusive limits, ``gt``: an exclusive lower limit (``gt=0``: positive);
- further keywords are hints for the reader (``kind``, ``exists``, ``length``, ...).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Iterable
from typing import Any

_MISSING = dataclasses.MISSING


def setting(
    default: Any = _MISSING,
    *,
    default_factory: Any = _MISSING,
    choices=None,
    min=None,
    max=None,
    gt=None,
    **hints,
) -> Any:
    """A dataclass field with its default, ``choices`` and limits in its metadata."""
    meta = {
        k: v
        for k, v in (("choices", choices), ("min", min), ("max", max), ("gt", gt))
        if v is not None
    }
    meta.update(hints)
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def declared(module: str, name: str) -> Callable[[], tuple]:
    """Choices declared as ``name`` in ``timelapse_velocity.<module>`` (a sequence, a mapping or
    a function returning one), imported and read when a value is checked."""

    def choices() -> tuple:
        value = getattr(importlib.import_module(f"timelapse_velocity.{module}"), name)
        return tuple(value() if callable(value) else value)

    choices.__qualname__ = f"{module}.{name}"
    return choices


def same_as(cls, name: str) -> Any:
    """A field with the default and metadata of field ``name`` of dataclass ``cls`` (a config
    key that exposes an option of a domain options object)."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return dataclasses.field(
        default=f.default, default_factory=f.default_factory, metadata=f.metadata
    )


def default_of(f: dataclasses.Field) -> Any:
    """The field's default value (None when it has none)."""
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    return None


def choices_of(f: dataclasses.Field) -> tuple | None:
    """The field's allowed values (None: any); ``None`` entries are left out."""
    c = f.metadata.get("choices")
    if c is None:
        return None
    return tuple(x for x in (c() if callable(c) else c) if x is not None)


def choice_problem(f: dataclasses.Field, value) -> str | None:
    """A message when ``value`` is not one of the field's choices, else None."""
    allowed = choices_of(f)
    if allowed is None or value in allowed:
        return None
    return f"expected one of {', '.join(map(repr, allowed))}, got {value!r}"


def limit_problem(f: dataclasses.Field, value) -> str | None:
    """A message when the number ``value`` is outside the field's limits, else None."""
    m = f.metadata
    if "gt" in m and not value > m["gt"]:
        return (
            f"expected a positive number, got {value!r}"
            if m["gt"] == 0
            else f"expected a number > {m['gt']}, got {value!r}"
        )
    if "min" in m and not value >= m["min"]:
        return f"expected a number >= {m['min']}, got {value!r}"
    if "max" in m and not value <= m["max"]:
        return f"expected a number <= {m['max']}, got {value!r}"
    return None


def problems(obj, names: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """(field name, message) for each field of the dataclass instance ``obj`` whose value
    breaks its declared choices or limits (None values are not checked)."""
    out = []
    for f in dataclasses.fields(obj):
        if names is not None and f.name not in names:
            continue
        v = getattr(obj, f.name)
        if v is None:
            continue
        numeric = isinstance(v, (int, float)) and not isinstance(v, bool)
        msg = choice_problem(f, v) or (limit_problem(f, v) if numeric else None)
        if msg:
            out.append((f.name, msg))
    return out
