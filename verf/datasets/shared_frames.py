"""Decoded frames held in memory, shared with worker processes through one temporary file instead of a copy each.

A process pool (``verf evaluate --dataset``, ``verf monitor --dataset`` and ``--bag``) sends its source to every
worker. With the frames inside, that is one pickled copy per worker: about 2.6 GB each for 700 Kinect frames as
float32. ``ArrayImages`` writes them once to a file that every worker maps read-only. (Python's
``multiprocessing.shared_memory`` would do the same through /dev/shm, which containers often cap at 64 MB.)
"""

from __future__ import annotations

import mmap
import os
import re
import threading
import weakref
from contextlib import contextmanager
from pathlib import Path

import numpy as np


class ArrayImages:
    """Images held in memory: uint8 RGB (decoded bag messages), or float32 RGB in [0, 1] (a dataset reader's
    undistorted images), returned as float32 RGB.

    Sent to worker processes, the frames are not copied into each: the first pickling writes them once to a
    temporary file (removed when this object goes, or by the next run after a crash), and every worker maps that file
    read-only, so the pool shares one copy through the page cache. The file is in the temporary folder (``TMPDIR``);
    where that is a tmpfs, the file is one more copy in memory. Where it cannot be written (too little free space),
    each worker gets its own copy, as said once on stderr."""

    def __init__(self, images):
        self.images = list(images)
        self._shared: tuple[str, list] | None = None  # (file, [(offset, shape, dtype), ...]) once written
        self._mapped = False  # a worker's: the images are views of the shared file
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> np.ndarray:
        im = self.images[i]
        if im.dtype == np.float32:
            return np.array(im) if self._mapped else im  # a copy of a mapped frame: it is the caller's to change
        return im.astype(np.float32) / 255.0

    __getitem__ = load  # a sequence of frames, as a dataset's list of images is

    def __getstate__(self):
        with self._lock:
            if _BY_COPY[0] and not self._mapped:
                return {"images": self.images}
            if self._shared is None and not self._mapped:
                self._shared = _write_frames(self.images)
                if self._shared is not None:
                    weakref.finalize(self, _remove, self._shared[0])  # also at exit
        if self._shared is None:
            return {"images": self.images}
        return {"file": self._shared[0], "layout": self._shared[1]}

    def __setstate__(self, state):
        self._lock = threading.Lock()
        if "images" in state:
            self.images, self._shared, self._mapped = state["images"], None, False
            return
        self._shared, self._mapped = (state["file"], state["layout"]), True
        self.images = []
        if not state["layout"]:
            return
        size = max(off + int(np.prod(shape)) * np.dtype(dtype).itemsize for off, shape, dtype in state["layout"])
        with open(state["file"], "rb") as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
        self.images = [np.ndarray(shape, np.dtype(dtype), buffer=mm, offset=off) if mm is not None
                       else np.zeros(shape, np.dtype(dtype)) for off, shape, dtype in state["layout"]]


_BY_COPY = [False]


@contextmanager
def frames_by_copy():
    """Pickle ArrayImages with their frames inside while this lasts: for workers that may run on another machine
    (a Ray cluster), where the shared file does not exist."""
    before, _BY_COPY[0] = _BY_COPY[0], True
    try:
        yield
    finally:
        _BY_COPY[0] = before


FRAMES_FILE_PREFIX = "verf-frames-"
"""Shared frames files are named ``verf-frames-HOST-PID-XXXX.bin`` in the temporary folder, PID the process on HOST
that wrote them: a file whose process is gone (killed before it could remove it) is removed by the next run on that
host that writes one. (Containers that share a temporary folder have their own host names.)"""
FRAMES_ALIGN = 64
"""Each frame starts at a multiple of this many bytes of the file (aligned float32 views, whatever came before)."""


def _write_frames(images) -> tuple[str, list] | None:
    """Write the frames one after another to a temporary file; -> (its path, their layout); None (copies instead)
    when it cannot be written."""
    import shutil
    import sys
    import tempfile

    _remove_orphans(Path(tempfile.gettempdir()))
    arrays = [np.ascontiguousarray(im) for im in images]
    layout, offset = [], 0
    for a in arrays:
        layout.append((offset, a.shape, a.dtype.str))
        offset += -(-a.nbytes // FRAMES_ALIGN) * FRAMES_ALIGN
    path = None
    try:
        free = shutil.disk_usage(tempfile.gettempdir()).free
        if offset > 0.9 * free:
            raise OSError(f"{offset / 1e9:.2f} GB needed, {free / 1e9:.2f} GB free in {tempfile.gettempdir()}")
        fd, path = tempfile.mkstemp(prefix=f"{FRAMES_FILE_PREFIX}{_host()}-{os.getpid()}-", suffix=".bin")
        with os.fdopen(fd, "wb") as f:
            for (off, _, _), a in zip(layout, arrays):
                f.seek(off)
                f.write(a.reshape(-1).view(np.uint8).data)
            f.truncate(offset)
    except OSError as e:
        print(f"warning: the frames could not be written for the worker processes to share ({e}); each worker "
              "gets its own copy", file=sys.stderr)
        if path is not None:
            _remove(path)
        return None
    return path, layout


def _host() -> str:
    import socket

    return re.sub(r"[^A-Za-z0-9]+", "_", socket.gethostname())[:40] or "host"


def _remove_orphans(folder: Path) -> None:
    """Remove shared frames files of this host whose writing process no longer runs (on Linux and macOS: testing a
    process with signal 0 is not possible on Windows)."""
    if os.name != "posix":
        return
    prefix = f"{FRAMES_FILE_PREFIX}{_host()}-"
    for f in folder.glob(f"{prefix}*-*.bin"):
        try:
            pid = int(f.name[len(prefix):].split("-", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _alive(pid):
            _remove(str(f))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass

