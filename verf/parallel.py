"""Two independent pieces of work at once, on the machine's two cores (issue 22's "two cores" lever).

OpenCV (DIS flow, warps), torch and verf's ``nogil`` numba kernels release the GIL, so work on a second Python
thread runs beside the first. Used by a check (the sensor gate beside the render at the estimate; the forward and
backward flows) and by the mesh map (the two halves of its pixels). Only work whose result cannot depend on the other
piece runs this way, so a verdict is the same, bit for bit, with the lever on or off (tests/monitors/test_parallel.py). A fresh thread per call (about
0.1 ms against a check's 150-300 ms) rather than a pool: a pool's threads do not survive the fork of an evaluation's
worker processes.

``ENABLED`` turns the lever off (``verf.parallel.ENABLED = False``): benchmarks/check_time.py times both.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

ENABLED = True
"""Run independent pieces of a check at once. False: one after the other, in the same order."""


@dataclass
class Done:
    """A piece of work that has run: its value or the exception it raised, and its own wall time (seconds)."""

    value: Any = None
    error: BaseException | None = None
    seconds: float = 0.0

    def get(self) -> Any:
        """The value, or the piece's exception raised again here."""
        if self.error is not None:
            raise self.error
        return self.value


def _run(fn: Callable[[], Any], into: Done, catch: type[BaseException]) -> None:
    t = time.perf_counter()
    try:
        into.value = fn()
    except catch as e:  # handed to the caller by Done.get
        into.error = e
    finally:
        into.seconds = time.perf_counter() - t


def both(here: Callable[[], Any], beside: Callable[[], Any]) -> tuple[Done, Done]:
    """Run ``here`` on this thread and ``beside`` on a second one at the same time (one after the other when
    ``ENABLED`` is False); both have finished when this returns. Neither's error (an ``Exception``) escapes:
    ``Done.get`` raises it, so a caller that needs only one of the two answers can ignore the other's failure. An
    interrupt (KeyboardInterrupt, SystemExit) is raised at once. ``here`` keeps the calling thread, so a map that
    must render on it (an OpenGL or CUDA context) still can."""
    a, b = Done(), Done()
    if not ENABLED:
        _run(here, a, Exception)
        _run(beside, b, Exception)
        return a, b
    thread = threading.Thread(target=_run, args=(beside, b, BaseException), name="verf-beside", daemon=True)
    thread.start()
    try:
        _run(here, a, Exception)
    finally:
        thread.join()
    if b.error is not None and not isinstance(b.error, Exception):
        raise b.error
    return a, b


__all__ = ["ENABLED", "Done", "both"]
