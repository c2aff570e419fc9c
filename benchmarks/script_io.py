"""What the benchmark scripts share: printing and saving their JSON, the real-data check, the
scene folders of a family run."""

from __future__ import annotations

import sys
from pathlib import Path


def emit(text: str, out: Path | None) -> None:
    """Print a script's JSON ``text`` and, with ``out``, also write it there (one final
    newline; the folder made when missing)."""
    print(text)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")


def require_real_data(real: Path) -> None:
    """Exit with a message naming ``real`` when the real Wcam04 images are not there."""
    if not (real / "images").is_dir():
        sys.exit(f"real data not found at {real}: set TLV_REAL_DATA")


def scene_dirs(paths) -> list[Path]:
    """The scene folders (with ``truth/scene.json``) among ``paths`` and directly below
    them (the ``s*`` folders of a family run), in name order."""
    out = []
    for p in map(Path, paths):
        if (p / "truth" / "scene.json").is_file():
            out.append(p)
        else:
            out += sorted(q for q in p.glob("s*") if (q / "truth" / "scene.json").is_file())
    return out
