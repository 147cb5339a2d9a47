"""Progress bars that do not flood a log: a live bar on a terminal; in a file or a pipe, a plain line now and then.

Every progress bar in verf (and the benchmarks) comes from ``progress_bar``, a ``tqdm`` with the same arguments.
"""

from __future__ import annotations

import sys
from typing import Any, Iterable, TextIO

from tqdm import tqdm

LOG_INTERVAL_S = 30.0
"""Seconds between two lines of progress when the output is not a terminal."""


class _Lines:
    """A stream that turns tqdm's carriage-return redraws into whole lines (a log keeps one line per update)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, s: str) -> int:
        s = s.replace("\r", "").rstrip()
        if s:
            self.stream.write(s + "\n")
        return len(s)

    def flush(self) -> None:
        self.stream.flush()


def is_terminal(stream: Any = None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def progress_bar(iterable: Iterable | None = None, **kwargs: Any) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on a terminal; elsewhere (a file, a pipe, CI) the same counts as plain lines, at
    most one every ``LOG_INTERVAL_S`` seconds, and no redraws."""
    stream = kwargs.pop("file", None) or sys.stderr
    if is_terminal(stream):
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.pop("dynamic_ncols", None)
    kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    kwargs.setdefault("maxinterval", max(kwargs["mininterval"], LOG_INTERVAL_S) * 4)
    kwargs.setdefault("bar_format", "{l_bar}{r_bar}")  # counts, no bar drawing
    return tqdm(iterable, file=_Lines(stream), **kwargs)


__all__ = ["progress_bar", "is_terminal", "LOG_INTERVAL_S"]
