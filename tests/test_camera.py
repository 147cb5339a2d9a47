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


# --- issue 7, fuzz root causes 1-3: Intrinsics validates its fields at construction -------------------------------

GOOD = dict(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(width=252.7), "whole number"),  # never truncated to 252
        (dict(height=np.float64(80.5)), "whole number"),
        (dict(width="100"), "whole number"),
        (dict(width=None), "whole number"),
        (dict(width=100 + 0j), "whole number"),
        (dict(width=[100]), "whole number"),
        (dict(width=float("nan")), "finite"),
        (dict(width=float("inf")), "finite"),
        (dict(width=True), "whole number"),
        (dict(width=10**400), "between"),
        (dict(width=40000), "between"),
        (dict(fx="abc"), "real number"),
        (dict(fx=None), "real number"),
        (dict(fx=1 + 2j), "real number"),
        (dict(fx=True), "real number"),
        (dict(fy=0.0), "positive"),
        (dict(fy=float("inf")), "finite"),
        (dict(fx=1e-300), "positive"),
        (dict(cx=float("nan")), "finite"),
        (dict(cy="40"), "real number"),
        (dict(cx=1e300), "within"),
        (dict(width=30000, height=30000), "pixels"),
    ],
)
def test_intrinsics_refuse_bad_fields_with_the_field_named(kw, match):
    with pytest.raises(InvalidInputError, match=match):
        Intrinsics(**(GOOD | kw))


def test_intrinsics_normalise_integral_and_numpy_values():
    K = Intrinsics(np.float32(100.0), np.int64(100), 50, np.float64(40.0), np.int32(100), 80.0)
    assert K == Intrinsics(**GOOD)
    assert type(K.width) is int and type(K.height) is int and K.width == 100 and K.height == 80
    assert type(K.fx) is float and type(K.fy) is float and type(K.cx) is float
    assert K.shape == (80, 100)
    assert hash(K) == hash(Intrinsics(**GOOD))  # usable as a cache key whatever the input types


@pytest.mark.parametrize(
    "d, match",
    [
        ([1, 2, 3, 4, 5, 6], "JSON object"),
        ("fx=1", "JSON object"),
        (None, "JSON object"),
        (GOOD | {"width": None}, "width"),
        (GOOD | {"fx": "abc"}, "fx"),
        (GOOD | {"width": float("inf")}, "width"),
        (GOOD | {"height": 80.5}, "whole number"),
        ({k: v for k, v in GOOD.items() if k != "cy"}, "missing cy"),
    ],
)
def test_from_dict_refuses_anything_but_a_mapping_of_numbers(d, match):
    with pytest.raises(InvalidInputError, match=match):
        Intrinsics.from_dict(d)


def test_from_dict_takes_integral_floats_as_written_by_json():
    K = Intrinsics.from_dict(GOOD | {"width": 100.0, "height": 80.0, "extra": "ignored"})
    assert K == Intrinsics(**GOOD)


@pytest.mark.parametrize(
    "K, size, match",
    [
        (np.array([["a", 0, 1], [0, 1, 1], [0, 0, 1]]), (100, 80), "real numbers"),
        (np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1]], dtype=object), (100, 80), "real numbers"),
        (np.array([[np.nan, 0, 50], [0, 100, 40], [0, 0, 1]]), (100, 80), "NaN"),
        (np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1]]) + 0j, (100, 80), "real numbers"),
        (np.eye(4), (100, 80), "3x3"),
        (np.array([[100, 0, 50], [0, 100, 40], [0.1, 0, 1]]), (100, 80), "last row"),
        (np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1]]), (100.5, 80), "whole number"),
        (np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1]]), ("100", 80), "whole number"),
        ([[100, 0, 50], [0, 100], [0, 0, 1]], (100, 80), "3x3|numeric"),
    ],
)
def test_from_K_refuses_non_numeric_or_nan(K, size, match):
    with pytest.raises(InvalidInputError, match=match):
        Intrinsics.from_K(K, *size)


def test_from_K_round_trip():
    K = Intrinsics(401.0, 402.0, 250.3, 190.1, 504, 378)
    assert Intrinsics.from_K(K.K, 504, 378) == K


@pytest.mark.parametrize("size, match", [((252.7, 189), "whole number"), (("252", 189), "whole number"),
                                         ((0, 189), "positive|between"), ((4, 4), "between"),
                                         ((float("nan"), 189), "finite")])
def test_scaled_refuses_bad_sizes(size, match):
    with pytest.raises(InvalidInputError, match=match):
        Intrinsics(**GOOD).scaled(*size)


def test_scaled_accepts_integral_floats():
    assert Intrinsics(**GOOD).scaled(50.0, np.int64(40)) == Intrinsics(**GOOD).scaled(50, 40)
