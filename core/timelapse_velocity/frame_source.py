"""The frames a tracker works on, made ahead of it: decoded, shared at batch ends, prepared.

- :class:`ReadAhead`: items ``produce(i)``, i in 0..n-1, made in order by one background
  thread while the caller works on earlier ones (OpenCV and the numba kernels release the
  GIL); the one read-ahead of this package.
- :class:`FrameSource`: a batch's grey frames (H, W) uint8, all decoded ahead (a
  :class:`ReadAhead` over the image files), the sequence handed to ``Tracker.track``.
- :class:`BoundaryFrames`: the frame two consecutive batches share (overlap 1), decoded once
  when both run in one process (:data:`BOUNDARY`, one per process).

The KLT tracker reads its pyramids of the normalised frames through a :class:`ReadAhead`
too (``ahead=1``: frame t+1's is prepared while frame t is tracked).

Frames are only read by the trackers: one array may be handed to several batches.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from . import frames as frame_files
from .errors import InputError

__all__ = ["BOUNDARY", "BoundaryFrames", "FrameSource", "ReadAhead", "gray_frame"]

_MISSING = object()


class ReadAhead:
    """Items ``produce(i)`` for i in 0..n-1, each made once and kept until :meth:`keep`
    drops it; ``ahead``: how many items past the one asked for are started in the
    background thread (None: all of them, in order, from construction on), only beyond the
    highest one made so far. Without ``background`` items are made when asked for. Safe to
    read from several threads (an item being made is waited for, not made twice)."""

    def __init__(
        self,
        produce: Callable[[int], object],
        n: int,
        *,
        ahead: int | None = 1,
        background: bool = True,
        name: str = "read-ahead",
    ):
        self.produce, self.n, self.ahead = produce, n, ahead
        self.ready: dict[int, object] = {}
        self.pending: dict = {}
        self._lock = threading.Lock()
        self.pool = ThreadPoolExecutor(1, thread_name_prefix=name) if background else None
        if self.pool is not None and ahead is None:
            self.pending = {i: self.pool.submit(produce, i) for i in range(n)}

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        if i < 0:
            i += self.n
        if not 0 <= i < self.n:
            raise IndexError(f"item {i} of {self.n}")
        with self._lock:
            item = self.ready.get(i, _MISSING)
            job = self.pending.get(i) if item is _MISSING else None
        if item is _MISSING:
            item = job.result() if job is not None else self.produce(i)
            with self._lock:
                self.ready[i] = item
                self.pending.pop(i, None)
        self._start_after(i)
        return item

    def _start_after(self, i: int) -> None:
        if self.pool is None or self.ahead is None:
            return
        with self._lock:
            for j in range(i + 1, min(i + 1 + self.ahead, self.n)):
                if j > max(self.ready, default=-1) and j not in self.pending:
                    self.pending[j] = self.pool.submit(self.produce, j)

    def keep(self, items) -> None:
        """Forget the items made that are not in ``items``."""
        with self._lock:
            for i in [i for i in self.ready if i not in items]:
                del self.ready[i]

    def close(self) -> None:
        """Stop making what nobody asked for yet (an item being made is finished first)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class BoundaryFrames:
    """Grey frames decoded at the ends of batches, kept for the batch that shares them
    (batches overlap by a frame: the last of one is the first of the next, decoded once for
    both when they run in one process). Keyed by file, modification time and size; each
    frame is handed out once, at most ``keep`` are held (the oldest is dropped first; with
    batches that do not overlap, the last ``keep`` ends stay unused). Both batches get the
    same array: trackers only read their frames."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._frames: dict = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(path):
        st = os.stat(path)
        return str(path), st.st_mtime_ns, st.st_size

    def read(self, path) -> np.ndarray:
        """The grey frame of ``path``: the one another batch left, else decoded and left for
        the batch that shares it."""
        try:
            key = self._key(path)
        except OSError:  # read_image names the file and the problem
            return frame_files.read_image(path, gray=True)
        with self._lock:
            img = self._frames.pop(key, None)
        if img is not None:
            return img
        img = frame_files.read_image(path, gray=True)
        with self._lock:
            self._frames[key] = img
            while len(self._frames) > self.keep:
                self._frames.pop(next(iter(self._frames)))
        return img


#: this process's boundary frames (shared by the batches it runs)
BOUNDARY = BoundaryFrames()


def gray_frame(image: np.ndarray) -> np.ndarray:
    """An image array as a grey frame: (H, W) or (H, W, 3) RGB -> (H, W) uint8 (RGB
    converted as OpenCV does, other dtypes clipped to 0..255)."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(np.clip(image[..., :3], 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise InputError(
            f"expected an image (H, W) or (H, W, 3), got shape {image.shape}", key="images"
        )
    return image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8)


class FrameSource(Sequence):
    """The grey frames (H, W) uint8 of ``paths``, decoded in order by one background thread
    while the caller works on the earlier ones; ``frames[i]`` waits for frame i. A file that
    cannot be read raises its InputError there. The first and the last frame go through
    ``boundary`` (default :data:`BOUNDARY`): when consecutive batches run in one process,
    their common frame is decoded once. An item of ``paths`` may also be an image array
    (:func:`gray_frame`), used as it is."""

    def __init__(self, paths, boundary: BoundaryFrames | None = None):
        self._paths = list(paths)
        self._ends = {0, len(self._paths) - 1}
        self._boundary = BOUNDARY if boundary is None else boundary
        self._frames = ReadAhead(self._decode, len(self._paths), ahead=None, name="decode")

    def _decode(self, i: int) -> np.ndarray:
        p = self._paths[i]
        if isinstance(p, np.ndarray):
            return gray_frame(p)
        if i in self._ends:
            return self._boundary.read(p)
        return frame_files.read_image(p, gray=True)

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        return self._frames[i]

    def close(self) -> None:
        """Stop decoding what nobody asked for yet and free the thread."""
        self._frames.close()
