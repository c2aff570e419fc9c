"""docs/library.md's snippets call the library with its real signatures: every call of a
package-level library function (and of Camera.from_pose, SequenceOptions.from_tracking,
render) binds to the function's signature; every name the first snippet imports exists."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import pytest

import timelapse_velocity
from timelapse_velocity.render import render

DOC = Path(__file__).resolve().parents[1] / "docs" / "library.md"


def _snippets() -> list[ast.Module]:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    return [ast.parse(b) for b in blocks]


def _callable(func: ast.expr):
    if isinstance(func, ast.Name):
        if func.id == "render":
            return render
        if func.id in timelapse_velocity._LIBRARY:
            return getattr(timelapse_velocity, func.id)
    if (
        isinstance(func, ast.Attribute)
        and isinstance(func.value, ast.Name)
        and func.value.id in ("Camera", "SequenceOptions")
    ):
        return getattr(getattr(timelapse_velocity, func.value.id), func.attr)
    return None


def test_the_snippets_import_what_the_package_exports():
    first = _snippets()[0]
    names = [
        a.name
        for node in ast.walk(first)
        if isinstance(node, ast.ImportFrom) and node.module == "timelapse_velocity"
        for a in node.names
    ]
    assert len(names) >= 10
    for name in names:
        assert getattr(timelapse_velocity, name) is not None


def test_every_library_call_binds_to_the_real_signature():
    calls = [
        node
        for tree in _snippets()
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and _callable(node.func) is not None
    ]
    assert len(calls) >= 12
    for call in calls:
        fn = _callable(call.func)
        args = [object()] * len(call.args)
        kwargs = {k.arg: object() for k in call.keywords if k.arg is not None}
        try:
            inspect.signature(fn).bind(*args, **kwargs)
        except TypeError as exc:
            pytest.fail(
                f"docs/library.md line {call.lineno} of its snippet: "
                f"{ast.unparse(call)[:80]}: {exc}"
            )
