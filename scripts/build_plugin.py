#!/usr/bin/env python3
"""Build the QGIS plugin zip: ``dist/timelapse_velocity_qgis-<version>.zip``.

One top folder ``timelapse_velocity_qgis/`` holding the plugin sources
(qgis_plugin/timelapse_velocity_qgis), ``metadata.txt`` and ``LICENSE`` copied from the
repository root, a generated ``icon.png`` and the pure-Python core vendored under ``ext/``
(``ext/timelapse_velocity``, used when the package is not installed; its binary
dependencies must be installed in QGIS's Python, see docs/qgis.md). The zip is
reproducible: sorted entries, fixed timestamps, no __pycache__.

Usage: python scripts/build_plugin.py [--out dist] [--no-vendor]
"""

from __future__ import annotations

import argparse
import configparser
import io
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PLUGIN = "timelapse_velocity_qgis"
SOURCE = REPO / "qgis_plugin" / PLUGIN
CORE = REPO / "core" / "timelapse_velocity"
CORE_DATA = ("py.typed", "*.qml")  # non-Python files the core needs (package-data)
EPOCH = (2020, 1, 1, 0, 0, 0)


def plugin_version(metadata: Path = REPO / "metadata.txt") -> str:
    """``[general] version`` of metadata.txt; ValueError when missing."""
    cp = configparser.ConfigParser(interpolation=None)
    if not cp.read(metadata, encoding="utf-8") or not cp.has_option("general", "version"):
        raise ValueError(f"{metadata}: expected a [general] section with version=")
    return cp.get("general", "version").strip()


def make_icon(size: int = 64) -> bytes:
    """A simple PNG icon: a mountain with a red velocity arrow on a sky-blue tile (a plain
    blue tile when Pillow is missing)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        return _plain_png(size, (120, 180, 230))

    s = size / 64.0
    img = Image.new("RGBA", (size, size), (0, 0, 0, 0))
    d = ImageDraw.Draw(img)
    d.rounded_rectangle([0, 0, size - 1, size - 1], radius=int(10 * s), fill=(120, 180, 230))
    d.polygon(
        [(2 * s, 58 * s), (24 * s, 16 * s), (34 * s, 32 * s), (42 * s, 22 * s), (62 * s, 58 * s)],
        fill=(110, 100, 90),
    )
    d.polygon([(24 * s, 16 * s), (30 * s, 27 * s), (18 * s, 27 * s)], fill=(250, 250, 250))
    d.line([(16 * s, 40 * s), (40 * s, 50 * s)], fill=(220, 30, 30), width=max(2, int(4 * s)))
    d.polygon([(46 * s, 53 * s), (35 * s, 54 * s), (40 * s, 44 * s)], fill=(220, 30, 30))
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _plain_png(size: int, rgb) -> bytes:
    """A one-colour RGB PNG written by hand (zlib + CRC chunks)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    raw = b"".join(b"\x00" + bytes(rgb) * size for _ in range(size))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def _files(root: Path, patterns=("*.py",)) -> list[Path]:
    out = set()
    for pat in patterns:
        out.update(p for p in root.rglob(pat) if "__pycache__" not in p.parts)
    return sorted(out)


def plugin_entries(vendor: bool = True) -> dict[str, bytes]:
    """Archive name -> content of every file in the zip."""
    top = PLUGIN + "/"
    entries = {
        top + p.relative_to(SOURCE).as_posix(): p.read_bytes()
        for p in _files(SOURCE, ("*.py", "*.qml", "*.png", "*.svg"))
    }
    entries[top + "metadata.txt"] = (REPO / "metadata.txt").read_bytes()
    entries[top + "LICENSE"] = (REPO / "LICENSE").read_bytes()
    if top + "icon.png" not in entries:
        entries[top + "icon.png"] = make_icon()
    if vendor:
        for p in _files(CORE, ("*.py",) + CORE_DATA):
            entries[top + "ext/timelapse_velocity/" + p.relative_to(CORE).as_posix()] = (
                p.read_bytes()
            )
    return entries


def build_plugin(out_dir: Path = REPO / "dist", *, vendor: bool = True) -> Path:
    """Write the zip into ``out_dir`` -> its path."""
    version = plugin_version()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{PLUGIN}-{version}.zip"
    tmp = path.with_suffix(".zip.part")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in sorted(plugin_entries(vendor).items()):
            info = zipfile.ZipInfo(name, EPOCH)
            info.external_attr = 0o644 << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
    tmp.replace(path)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "dist"), help="output folder (default dist/)")
    ap.add_argument(
        "--no-vendor",
        action="store_true",
        help="leave the core out (it must then be pip-installed)",
    )
    args = ap.parse_args(argv)
    path = build_plugin(Path(args.out), vendor=not args.no_vendor)
    with zipfile.ZipFile(path) as zf:
        n = len(zf.namelist())
    print(f"{path} ({n} files, {path.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
