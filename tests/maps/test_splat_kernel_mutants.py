"""The splat kernel on single Gaussians whose answer is known in closed form (benchmarks/mutation_check.py): the 0.99
opacity clamp, and the pixel box of an elongated Gaussian, which must reach as far as its x spread."""

import math

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats

K = Intrinsics(100.0, 100.0, 31.0, 23.0, 64, 48)


def _one(scales, opacity):
    return GaussianSplats(np.array([[0.0, 0.0, 5.0]]), [[1.0, 0.0, 0.0, 0.0]], [scales], [opacity],
                          [[[0.0, 0.0, 0.0]]])  # SH 0: colour 0.5


def test_an_opaque_gaussian_lets_one_percent_of_the_background_through():
    r = GaussianMap(_one([0.05, 0.05, 0.05], 1.0), GaussianRenderConfig(background=(1.0, 1.0, 1.0))).render_full(
        K, np.eye(4))
    assert r.alpha[23, 31] == pytest.approx(0.99, abs=1e-6)
    assert r.rgb[23, 31, 0] == pytest.approx(0.99 * 0.5 + 0.01 * 1.0, abs=1e-5)


def test_an_elongated_gaussian_reaches_its_x_spread():
    r = GaussianMap(_one([0.2, 0.01, 0.01], 0.9)).render_full(K, np.eye(4))
    sx = math.sqrt((100.0 * 0.2 / 5.0) ** 2 + 0.3)  # px, with the 0.3 px dilation
    for du in (8, 10):  # 2 and 2.5 sigma along x
        assert r.alpha[23, 31 + du] == pytest.approx(0.9 * math.exp(-0.5 * (du / sx) ** 2), rel=1e-3)
        assert r.alpha[23, 31 - du] == pytest.approx(r.alpha[23, 31 + du], abs=1e-9)
    assert r.alpha[25, 31] < 1e-3  # 2 px down is far outside its 0.58 px y spread
