"""Classical dense flow from OpenCV: DIS (default) and Farneback."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from verf.errors import InvalidImageError

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """float32 RGB [0, 1] (H, W, 3) -> uint8 grey (H, W), rounded.

    Grey first, in float, then one saturating conversion: a tenth of the time of scaling three
    channels in numpy (it ran eight times per check).
    """
    gray = cv2.cvtColor(np.asarray(image, np.float32), cv2.COLOR_RGB2GRAY)
    return cv2.convertScaleAbs(np.clip(gray, 0.0, 1.0, out=gray), alpha=255.0)


def _check_pair(image0: np.ndarray, image1: np.ndarray) -> None:
    if image0.shape != image1.shape or image0.ndim != 3 or image0.shape[2] != 3:
        raise InvalidImageError(f"flow needs two RGB images of one shape, got {image0.shape} and {image1.shape}")


@dataclass(frozen=True)
class DISConfig:
    """OpenCV's Dense Inverse Search flow (Kroeger et al. 2016)."""

    preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """Speed/accuracy preset; 'medium' measured best for the monitor (benchmarks/flow_backends.py)."""
    variational_iterations: int | None = None
    """Override the preset's variational refinement iterations (None keeps the preset's)."""

    def setup(self) -> "DISFlow":
        """The backend."""
        return DISFlow(self)


class DISFlow:
    name = "dis"

    def __init__(self, config: DISConfig = DISConfig()):
        self.config = config
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[config.preset])
        if config.variational_iterations is not None:
            self._dis.setVariationalRefinementIterations(int(config.variational_iterations))

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        _check_pair(image0, image1)
        return self._dis.calc(to_gray_u8(image0), to_gray_u8(image1), None).astype(np.float32)

    def __getstate__(self):
        return {"config": self.config}

    def __setstate__(self, state):
        self.__init__(state["config"])


@dataclass(frozen=True)
class FarnebackConfig:
    """OpenCV's Farneback polynomial-expansion flow: slower and less accurate than DIS, kept as a cross-check."""

    pyr_scale: float = 0.5
    """Scale between pyramid levels (< 1)."""
    levels: int = 5
    """Pyramid levels, the original image included."""
    winsize: int = 21
    """Averaging window, pixels: larger is more robust to noise and blurs motion edges."""
    iterations: int = 5
    """Iterations at each pyramid level."""
    poly_n: int = 7
    """Neighbourhood of the polynomial expansion, pixels (5 or 7)."""
    poly_sigma: float = 1.5
    """Gaussian standard deviation of the polynomial expansion (1.1 for poly_n 5, 1.5 for 7)."""

    def setup(self) -> "FarnebackFlow":
        """The backend."""
        return FarnebackFlow(self)


class FarnebackFlow:
    name = "farneback"

    def __init__(self, config: FarnebackConfig = FarnebackConfig()):
        self.config = config

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        _check_pair(image0, image1)
        c = self.config
        return cv2.calcOpticalFlowFarneback(
            to_gray_u8(image0), to_gray_u8(image1), None, c.pyr_scale, c.levels, c.winsize, c.iterations, c.poly_n,
            c.poly_sigma, 0,
        ).astype(np.float32)
