"""The map interface: anything that renders an RGB image of a camera at a pose.

The monitors depend on this protocol only. A map follows the pixel convention of
PROTOCOL.md: the ray of pixel (u, v) passes through K^-1 [u, v, 1], with (0, 0)
the centre of the top-left pixel.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from verf.camera import Intrinsics


@runtime_checkable
class SceneMap(Protocol):
    """Renders the scene. Implementations: ``MeshMap`` (textured mesh), ``MPIMap`` (learned)."""

    def render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """RGB float32 image of shape (intrinsics.height, intrinsics.width, 3), values in [0, 1]."""
        ...


@runtime_checkable
class DepthMap(Protocol):
    """A map that can also render metric depth along the camera z axis (for tests and ground truth)."""

    def render_depth(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """Depth float32 (H, W); +inf where a ray hits nothing."""
        ...
