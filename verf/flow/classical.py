"""Classical dense flow from OpenCV: DIS (default) and Farneback."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from verf.config_checks import check_types
from verf.errors import InvalidImageError, InvalidInputError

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
    """Speed/accuracy preset; 'medium' measured best for the monitor (benchmarks/studies/flow_backends.py)."""
    finest_scale: int | None = None
    """Override the preset's finest pyramid level (0: full resolution, 1: half, 2: quarter; None keeps the
    preset's: medium 1, fast and ultrafast 2). The flow's cost and precision are set mostly here."""
    patch_size: int | None = None
    """Override the preset's patch size, pixels (8 in every preset)."""
    patch_stride: int | None = None
    """Override the preset's patch stride, pixels (medium 3, fast and ultrafast 4)."""
    gradient_descent_iterations: int | None = None
    """Override the preset's inverse-search iterations per patch (medium 25, fast 16, ultrafast 12)."""
    variational_iterations: int | None = None
    """Override the preset's variational refinement iterations (medium and fast 5, ultrafast 0)."""
    variational_alpha: float | None = None
    """Override the smoothness weight of the variational refinement (20 in every preset). Dense flow smooths away
    part of the parallax, and PnP explains what is missing with a rotation: on LLFF fern's training views, VERF-PnP's
    offset (median absolute relative error, translation variant, 100 tests) was 1.53 % off with 20, 1.24 % with 10
    and 1.79 % with 40 for every flow (benchmarks/studies/pnp_bias.py --sensor-views train --dis-alpha A)."""
    variational_delta: float | None = None
    """Override the colour-constancy weight of the variational refinement (5 in every preset)."""
    variational_gamma: float | None = None
    """Override the gradient-constancy weight of the variational refinement (10 in every preset)."""

    def __post_init__(self) -> None:
        check_types(self)
        bounds = {"finest_scale": (0, 6), "patch_size": (2, 64), "patch_stride": (1, 64),
                  "gradient_descent_iterations": (1, 1000), "variational_iterations": (0, 1000)}
        for name, (lo, hi) in bounds.items():
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi):
                raise InvalidInputError(f"DISConfig.{name} must be an integer in [{lo}, {hi}] or None, got {v!r}")
        for name in ("variational_alpha", "variational_delta", "variational_gamma"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1e4):
                raise InvalidInputError(f"DISConfig.{name} must be a number in [0, 10000] or None, got {v!r}")
        if self.patch_stride is not None and self.patch_size is not None and self.patch_stride > self.patch_size:
            raise InvalidInputError(f"DISConfig.patch_stride ({self.patch_stride}) must not exceed patch_size "
                                    f"({self.patch_size}): patches would leave gaps")

    def setup(self) -> "DISFlow":
        """The backend."""
        return DISFlow(self)


class DISFlow:
    """OpenCV DIS flow. Safe to call from several threads at once: each thread gets its own DIS object (an OpenCV
    DIS object keeps per-call buffers), so a check can run two flows at once on two cores."""

    name = "dis"
    thread_safe = True

    def __init__(self, config: DISConfig = DISConfig()):
        self.config = config
        self._local = threading.local()
        self._dis()  # build this thread's now: a setting OpenCV refuses fails here, not in the first check

    def _dis(self):
        """This thread's DIS object, made on its first call."""
        dis = getattr(self._local, "dis", None)
        if dis is None:
            config = self.config
            dis = self._local.dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[config.preset])
            for value, setter in ((config.finest_scale, dis.setFinestScale), (config.patch_size, dis.setPatchSize),
                                  (config.patch_stride, dis.setPatchStride),
                                  (config.gradient_descent_iterations, dis.setGradientDescentIterations),
                                  (config.variational_iterations, dis.setVariationalRefinementIterations)):
                if value is not None:
                    setter(int(value))
            for value, setter in ((config.variational_alpha, dis.setVariationalRefinementAlpha),
                                  (config.variational_delta, dis.setVariationalRefinementDelta),
                                  (config.variational_gamma, dis.setVariationalRefinementGamma)):
                if value is not None:
                    setter(float(value))
        return dis

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        _check_pair(image0, image1)
        return self._dis().calc(to_gray_u8(image0), to_gray_u8(image1), None).astype(np.float32)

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

    def __post_init__(self) -> None:
        check_types(self)

    def setup(self) -> "FarnebackFlow":
        """The backend."""
        return FarnebackFlow(self)


class FarnebackFlow:
    name = "farneback"
    thread_safe = True  # one stateless OpenCV call per flow

    def __init__(self, config: FarnebackConfig = FarnebackConfig()):
        self.config = config

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        _check_pair(image0, image1)
        c = self.config
        return cv2.calcOpticalFlowFarneback(
            to_gray_u8(image0), to_gray_u8(image1), None, c.pyr_scale, c.levels, c.winsize, c.iterations, c.poly_n,
            c.poly_sigma, 0,
        ).astype(np.float32)
