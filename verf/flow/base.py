"""Dense optical flow behind a small interface.

``flow(image0, image1)`` returns a field F of shape (H, W, 2), float32, with
image0(x) ~ image1(x + F(x)) for pixel x = (u, v): the flow is defined on
image0's pixel grid and points to where that pixel went in image1.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class FlowBackend(Protocol):
    """A dense flow. A backend with a true ``thread_safe`` attribute may be called from two threads at once, and a
    check then runs its forward and backward flows together (``verf.parallel``); without it, one at a
    time."""

    name: str

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        """image0, image1: float32 RGB (H, W, 3) in [0, 1]. Returns flow (H, W, 2) float32."""
        ...
