import numpy as np
import pytest

from verf.camera import Intrinsics, check_image
from verf.errors import InvalidImageError, InvalidInputError


def test_scaled_keeps_pixel_centres():
    K = Intrinsics(400.0, 400.0, 251.5, 188.5, 504, 378)  # centred principal point at 504x378
    half = K.scaled(252, 189)
    assert half.cx == pytest.approx(125.5) and half.cy == pytest.approx(94.0)
    assert half.fx == pytest.approx(200.0)
    # A point at the principal point stays at the principal point under any resize.
    u = (K.cx + 0.5) * 0.5 - 0.5
    assert u == pytest.approx(half.cx)


@pytest.mark.parametrize("kw", [dict(fx=-1.0), dict(fx=np.nan), dict(width=0), dict(height=5), dict(width=10.5)])
def test_bad_intrinsics(kw):
    args = dict(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80) | kw
    with pytest.raises(InvalidInputError):
        Intrinsics(**args)


def test_intrinsics_dict_round_trip():
    K = Intrinsics(401.0, 402.0, 250.3, 190.1, 504, 378)
    assert Intrinsics.from_dict(K.to_dict()) == K
    with pytest.raises(InvalidInputError, match="missing"):
        Intrinsics.from_dict({"fx": 1.0})


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((0, 0, 3), np.float32), "at least 8x8"),
        (np.zeros((20, 20), np.float32), r"\(H, W, 3\)"),
        (np.full((20, 20, 3), np.nan, np.float32), "NaN"),
        (np.full((20, 20, 3), 3.0, np.float32), r"\[0, 1\]"),
        (np.zeros((20, 20, 3), np.int32), "dtype"),
        ([[1, 2, 3]], "numpy array"),
    ],
)
def test_check_image_rejects(image, match):
    with pytest.raises(InvalidImageError, match=match):
        check_image(image)


def test_check_image_size_mismatch_says_how_to_fix():
    with pytest.raises(InvalidImageError, match="Intrinsics.scaled"):
        check_image(np.zeros((30, 40, 3), np.float32), shape=(20, 40))


def test_check_image_accepts_uint8():
    out = check_image(np.full((10, 10, 3), 255, np.uint8))
    assert out.dtype == np.float32 and out.max() == 1.0
