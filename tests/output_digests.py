"""Canonical digests of a run's output folder, shared by the determinism, resume and
golden-output tests.

Most files are compared byte for byte. A few carry wall-clock or machine-local values and are
compared canonically (``CANONICAL`` says why); the stage states, the lock, temporary files
and the content-addressed tracking cache ``work/batches/`` are left out.

Run ``python tests/output_digests.py --write`` to record the golden digests of the small
sample scene on this machine (``tests/fixtures/output_digests.json``), after a change that
is meant to change the outputs.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

_WRITTEN = re.compile(rb"written \d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00")
#: how much stabilisation / tracking reused from their caches (run history, not data)
_CACHE_COUNTS = re.compile(rb"(n_(?:[a-z]+_)?(?:computed|reused)): \d+")

#: files compared canonically (the rest byte for byte) and why
CANONICAL = {
    "report.md": "the 'written <UTC time>' line and the stabilisation cache counts",
    "report.html": "the 'written <UTC time>' line and the stabilisation cache counts",
    "camera.json": "registration iteration timings ('seconds')",
    "tracks3d.laz": "LAS header creation date (day of the run)",
    "frames.parquet": "absolute image paths (column 'path')",
    "stabilize.parquet": "absolute image paths and file signatures of the incremental "
    "stabilisation cache (columns 'path', 'signature', 'settings_key')",
}
PATH_COLUMNS = ("path", "signature", "settings_key")
#: folder prefixes and names that are run bookkeeping, not outputs
SKIPPED_PREFIXES = ("work/state/", "work/batches/")


def canonical_bytes(path: Path) -> bytes:
    """The file's bytes with the fields of ``CANONICAL`` neutralised."""
    data = path.read_bytes()
    if path.name in ("report.md", "report.html"):
        return _CACHE_COUNTS.sub(rb"\1: <n>", _WRITTEN.sub(b"written <time>", data))
    if path.name == "camera.json":
        d = json.loads(data)
        for it in d.get("iterations") or []:
            it.pop("seconds", None)
        return json.dumps(d, sort_keys=True).encode()
    if path.suffix in (".laz", ".las"):
        b = bytearray(data)
        b[90:94] = b"\0\0\0\0"  # header: creation day of year (u16), year (u16)
        return bytes(b)
    if path.name in ("frames.parquet", "stabilize.parquet"):
        import pandas as pd

        df = pd.read_parquet(path)
        if "path" in df:
            df["path"] = [Path(p).name for p in df["path"]]
        df = df.drop(columns=[c for c in PATH_COLUMNS[1:] if c in df])
        return df.to_json(orient="records", date_format="iso", double_precision=15).encode()
    return data


def output_files(out: Path) -> dict[str, Path]:
    """relative path -> file, for every output under ``out`` (bookkeeping left out)."""
    from timelapse_velocity.pipeline import is_temp_name

    res = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if (
            p.is_file()
            and not rel.startswith(SKIPPED_PREFIXES)
            and p.name != ".lock"
            and not is_temp_name(p.name)
        ):
            res[rel] = p
    return res


def digest(out: Path) -> dict[str, str]:
    """relative path -> sha256 of the canonical bytes of every output under ``out``."""
    return {
        rel: hashlib.sha256(canonical_bytes(p)).hexdigest() for rel, p in output_files(out).items()
    }


GOLDEN = Path(__file__).parent / "fixtures" / "output_digests.json"
#: the libraries whose versions decide the bytes (floating point, codecs, fonts)
PLATFORM_LIBRARIES = (
    "numpy",
    "scipy",
    "cv2",
    "pandas",
    "pyarrow",
    "rasterio",
    "numba",
    "laspy",
    "lazrs",
    "pyproj",
    "matplotlib",
    "shapely",
    "torch",
)


def platform_key() -> dict[str, str]:
    """What the golden bytes depend on: Python, the numerical libraries, the CPU's flags."""
    import importlib
    import platform

    key = {"python": platform.python_version(), "machine": platform.machine()}
    for name in PLATFORM_LIBRARIES:
        try:
            key[name] = str(getattr(importlib.import_module(name), "__version__", "?"))
        except ImportError:
            key[name] = "absent"
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = " ".join(sorted(line.split(":", 1)[1].split()))
                break
    except OSError:
        pass
    key["cpu_flags_sha256"] = hashlib.sha256(flags.encode()).hexdigest()[:16]
    return key


def main() -> None:
    import argparse
    import subprocess
    import sys
    import tempfile

    sys.path.insert(0, str(Path(__file__).parent))
    from test_determinism import build_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"write {GOLDEN.name}")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        toml = build_scene(Path(tmp) / "run")
        subprocess.run(
            [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml), "-q"], check=True
        )
        record = {"platform": platform_key(), "files": digest(toml.parent / "out")}
    text = json.dumps(record, indent=1, sort_keys=True) + "\n"
    if args.write:
        GOLDEN.write_text(text)
        print(f"wrote {GOLDEN} ({len(record['files'])} files)")
    else:
        print(text)


if __name__ == "__main__":
    main()
