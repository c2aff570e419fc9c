"""Load the official PIPs++ checkpoint strictly (weights only, no pickled objects).

The official file is ``reference_model/model-<step>.pth`` of the aharley/pips2 repository
(``get_reference_model.sh``): a dict with ``model_state_dict`` (82 tensors, 17,565,410
parameters, no ``module.`` prefix).
"""

from __future__ import annotations

from pathlib import Path

from ...errors import DependencyError, InputError

CONFIG_KEY = "tracking.checkpoint"
WHERE_TO_GET = (
    "download the PIPs++ reference model (reference_model/model-<step>.pth, from "
    "get_reference_model.sh of https://github.com/aharley/pips2) and set "
    f"{CONFIG_KEY} in project.toml to its path"
)


def _torch():
    try:
        import torch
    except ModuleNotFoundError as exc:  # pragma: no cover - torch is optional
        raise DependencyError("the PIPs++ tracker needs PyTorch: pip install torch") from exc
    return torch


def _mismatch_message(path, missing, unexpected, wrong_shape, limit: int = 5) -> str:
    parts = []
    for label, items in (
        ("missing", missing),
        ("unexpected", unexpected),
        ("wrong shape", wrong_shape),
    ):
        if items:
            shown = ", ".join(items[:limit]) + (
                f", ... (+{len(items) - limit})" if len(items) > limit else ""
            )
            parts.append(f"{len(items)} {label}: {shown}")
    return (
        "not a PIPs++ checkpoint in the official layout (expected the 82 tensors of "
        "aharley/pips2 reference_model); " + "; ".join(parts)
    )


def load_pips2(path, *, device="cpu", chunk_frames: int | None = None):
    """Build :class:`Pips2` and load ``path`` with strict key and shape checks -> model (eval).

    Raises DependencyError when the file is missing (naming ``tracking.checkpoint``),
    InputError when the file is not a tensor-only checkpoint or its keys/shapes differ.
    """
    torch = _torch()
    from .model import Pips2

    p = Path(path) if path is not None else None
    if p is None or not p.is_file():
        raise DependencyError(f"{path}: [{CONFIG_KEY}] PIPs++ checkpoint not found; {WHERE_TO_GET}")
    try:
        blob = torch.load(p, map_location=device, weights_only=True)
    except Exception as exc:  # pickle.UnpicklingError, RuntimeError from torch
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise InputError(
            "cannot load as a weights-only checkpoint (objects other than tensors, dicts, "
            "lists and numbers are refused; a training checkpoint may carry a pickled "
            "scheduler). If you trust the file, extract the weights once yourself: "
            "python -c \"import torch; c = torch.load('IN.pth', weights_only=False); "
            "torch.save({'model_state_dict': c['model_state_dict']}, 'OUT.pth')\" "
            f"and point {CONFIG_KEY} to OUT.pth. ({type(exc).__name__}: {first})",
            path=p,
            key=CONFIG_KEY,
        ) from exc
    state = blob.get("model_state_dict", blob) if isinstance(blob, dict) else None
    if not isinstance(state, dict):
        raise InputError("expected a dict with 'model_state_dict'", path=p, key=CONFIG_KEY)
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}

    model = Pips2(chunk_frames=chunk_frames)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and hasattr(state[k], "shape") and tuple(state[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or wrong:
        raise InputError(_mismatch_message(p, missing, unexpected, wrong), path=p, key=CONFIG_KEY)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def make_official_layout_checkpoint(path, seed: int = 0) -> Path:
    """Write random weights in the official layout ``{"model_state_dict": ...}`` (for tests)."""
    torch = _torch()
    from .model import Pips2

    torch.manual_seed(seed)
    model = Pips2()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_state_dict": model.state_dict()}, path)
    return path
