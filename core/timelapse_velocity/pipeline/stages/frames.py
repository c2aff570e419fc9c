"""frames: list the images, read their times, flag and select them -> work/frames.parquet."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ...errors import InputError
from ...frames import discover_frames, list_images
from ...io_utils import write_parquet
from ..stage import Stage


def run(ctx):
    bar = ctx.progress(desc="frames", total=None)
    df = discover_frames(ctx.project.images, progress=lambda i, n: bar.update(1))
    bar.close()
    out = ctx.path("frames.parquet")
    write_parquet(df, out)
    skipped = df[(~df["ok"]) & df["selected"] | (df["reason"].str.len() > 0) & ~df["ok"]]
    summary = {
        "n_images": int(len(df)),
        "n_selected": int(df["selected"].sum()),
        "n_usable": int((df["frame"] >= 0).sum()),
        "skipped": [
            {"file": Path(p).name, "reason": r} for p, r in zip(skipped["path"], skipped["reason"])
        ],
        "first": str(df.loc[df["frame"] >= 0, "time"].min()),
        "last": str(df.loc[df["frame"] >= 0, "time"].max()),
        "fog_frames": [Path(p).name for p in df.loc[df["fog"], "path"]],
    }
    return [out], summary


def images_signature(ctx) -> dict:
    """``{"images": hash}`` of the image listing (names, sizes, modification times)."""
    images = ctx.project.images
    h = hashlib.sha256()
    try:
        for p in list_images(images.dir, images.pattern):
            st = p.stat()
            h.update(f"{p.name}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    except InputError:
        h.update(b"missing")
    return {"images": h.hexdigest()}


STAGE = Stage("frames", run, sections=("images",), upstream=(), extra=images_signature)
