"""The stage registry: one declaration per stage, in pipeline order, found by the runner only
through the registry."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

from timelapse_velocity.pipeline import STAGE_SECTIONS, STAGE_UPSTREAM, STAGES, Stage
from timelapse_velocity.pipeline.stages import BY_NAME, REGISTRY

PIPELINE = Path(__file__).resolve().parents[1] / "core" / "timelapse_velocity" / "pipeline"


def test_registry_order_and_views():
    assert STAGES == tuple(
        "frames register stabilize track georeference kinematics validate export".split()
    )
    assert all(isinstance(s, Stage) for s in REGISTRY)
    assert set(BY_NAME) == set(STAGES)
    assert STAGE_SECTIONS == {s.name: s.sections for s in REGISTRY}
    assert STAGE_UPSTREAM == {s.name: s.upstream for s in REGISTRY}


def test_each_stage_module_declares_its_stage_and_reads_only_earlier_stages():
    for i, name in enumerate(STAGES):
        module = importlib.import_module(f"timelapse_velocity.pipeline.stages.{name}")
        assert module.STAGE is BY_NAME[name]
        assert set(module.STAGE.upstream) <= set(STAGES[:i]), name


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            out.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_runner_finds_stages_through_the_registry_and_stages_not_the_runner():
    assert not any(m.startswith(".stages.") for m in _imports(PIPELINE / "runner.py"))
    for path in (PIPELINE / "stages").glob("*.py"):
        assert not any(
            m.endswith("runner") or m in ("..", "...pipeline") for m in _imports(path)
        ), path.name
    for path in (PIPELINE / "state.py", PIPELINE / "stage.py"):
        assert not any("stages" in m or "runner" in m for m in _imports(path)), path.name


def test_the_qgis_dialog_lists_the_core_stages():
    """The plugin writes the stage order out (its dialog is built without the core): it must
    be the registry's."""
    path = PIPELINE.parents[2] / "qgis_plugin" / "timelapse_velocity_qgis" / "algorithms"
    tree = ast.parse((path / "run_project.py").read_text())
    listed = next(
        ast.literal_eval(node.value)
        for node in tree.body
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "STAGES"
    )
    assert tuple(listed) == STAGES
