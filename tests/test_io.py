"""The CLI's file readers (verf.io): every bad file is a typed, actionable error; images arrive unchanged in [0, 1]."""

import json

import cv2
import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.datasets import base as dataset_base
from verf.errors import DatasetError, ImageFileError, InvalidImageError, InvalidInputError, InvalidPoseError
from verf.io import read_image, read_intrinsics, read_pose

RNG = np.random.default_rng(0)
T = np.eye(4)
T[:3, 3] = [1.0, 2.0, 3.0]


# --------------------------------------------------------------------------- images


def test_float_tiff_is_taken_as_it_is_not_divided_by_255(tmp_path):
    img = RNG.random((20, 24, 3)).astype(np.float32)
    cv2.imwrite(str(tmp_path / "f.tiff"), img[:, :, ::-1])
    out = read_image(tmp_path / "f.tiff")
    assert out.dtype == np.float32 and out.shape == (20, 24, 3)
    np.testing.assert_allclose(out, img, atol=1e-7)  # RGB order kept, no 1/255 darkening
    cv2.imwrite(str(tmp_path / "f64.tiff"), img[:, :, ::-1].astype(np.float64))
    np.testing.assert_allclose(read_image(tmp_path / "f64.tiff"), img, atol=1e-7)


def test_float_tiff_out_of_range_is_refused_not_clipped(tmp_path):
    cv2.imwrite(str(tmp_path / "hdr.tiff"), np.full((10, 10, 3), 7.5, np.float32))
    with pytest.raises(ImageFileError, match=r"\[0, 1\]"):
        read_image(tmp_path / "hdr.tiff")
    bad = np.zeros((10, 10, 3), np.float32)
    bad[0, 0] = np.nan
    cv2.imwrite(str(tmp_path / "nan.tiff"), bad)
    with pytest.raises(ImageFileError, match="NaN"):
        read_image(tmp_path / "nan.tiff")


def test_int32_tiff_is_a_typed_error_not_a_cv2_error(tmp_path):  # fuzz root cause 7
    cv2.imwrite(str(tmp_path / "i.tiff"), (RNG.random((10, 12, 3)) * 1000).astype(np.int32))
    with pytest.raises(ImageFileError, match="int32 pixels are not supported"):
        read_image(tmp_path / "i.tiff")


def test_alpha_is_composited_over_white_by_the_cli_and_the_datasets(tmp_path):
    bgra = np.zeros((10, 12, 4), np.uint8)
    bgra[..., 2] = 255  # red
    bgra[:, :6, 3] = 255  # left half opaque, right half transparent
    bgra[:, 6:, 3] = 0
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    out = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(out[:, :6], np.broadcast_to([1.0, 0.0, 0.0], (10, 6, 3)))
    np.testing.assert_allclose(out[:, 6:], 1.0)  # transparent -> white, not the (black) colour underneath
    assert dataset_base.read_image is read_image  # one reader for both
    np.testing.assert_array_equal(dataset_base.read_image(tmp_path / "a.png"), out)


def test_half_transparent_16_bit_and_gray_alpha(tmp_path):
    from PIL import Image

    Image.fromarray(np.stack([np.full((10, 12), 100, np.uint8), np.full((10, 12), 51, np.uint8)], -1), "LA").save(
        tmp_path / "la.png")
    out = read_image(tmp_path / "la.png")
    expected = 100 / 255 * 0.2 + (1 - 0.2)
    np.testing.assert_allclose(out, expected, atol=1e-6)
    g16 = np.full((10, 12), 65535 // 5, np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), g16)
    np.testing.assert_allclose(read_image(tmp_path / "g16.png"), (65535 // 5) / 65535, atol=1e-6)


@pytest.mark.parametrize("content", [b"", b"not an image", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40])
def test_undecodable_images_are_typed_for_cli_and_datasets(tmp_path, content):
    (tmp_path / "x.png").write_bytes(content)
    with pytest.raises(InvalidImageError, match="cannot decode"):
        read_image(tmp_path / "x.png")
    with pytest.raises(DatasetError):  # the same error is a DatasetError for the loaders
        dataset_base.read_image(tmp_path / "x.png")


def test_a_corrupt_png_gets_our_message_and_nothing_from_libpng(tmp_path, capfd):
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8))
    good = buf.tobytes()
    bad_checksum = good[:60] + bytes([good[60] ^ 0xFF]) + good[61:]  # a flipped byte inside the image data
    for name, content in (("crc.png", bad_checksum), ("cut.png", good[: len(good) // 2])):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ImageFileError, match="corrupt or truncated PNG"):
            read_image(tmp_path / name)
    assert "libpng" not in capfd.readouterr().err
    (tmp_path / "good.png").write_bytes(good)
    assert read_image(tmp_path / "good.png").shape == (40, 50, 3)


def test_missing_image_and_unusable_names(tmp_path):
    for name in (tmp_path / "nope.png", tmp_path / ("a" * 5000 + ".png"), tmp_path):
        with pytest.raises(ImageFileError, match="not found"):
            read_image(name)


# --------------------------------------------------------------------------- poses


def test_pose_round_trips_json_and_text(tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"world_from_cam": T.tolist()}))
    np.testing.assert_array_equal(read_pose(tmp_path / "p.json"), T)
    (tmp_path / "p.txt").write_text(" ".join(map(str, T[:3].ravel())))  # 3x4 text
    np.testing.assert_array_equal(read_pose(tmp_path / "p.txt"), T)


@pytest.mark.parametrize(
    "name, content, exc, match",
    [
        ("p.json", b"\xff\xfe\x00garbage", InvalidInputError, "not UTF-8"),  # fuzz root cause 5
        ("p.txt", b"1 2 3 \xe9", InvalidInputError, "not UTF-8"),
        ("p.json", b"[" * 100000 + b"]" * 100000, InvalidInputError, "nested too deeply|not valid JSON"),  # cause 6
        ("p.json", b"{\"world_from_cam\": " + b"[" * 3000 + b"1" + b"]" * 3000 + b"}", InvalidInputError,
         "nested too deeply|4x4|numbers"),
        ("p.json", b"{\"world_from_cam\": [[true, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}",
         InvalidInputError, "only numbers"),
        ("p.json", b"{\"world_from_cam\": [[\"1\", 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}",
         InvalidInputError, "only numbers"),
        ("p.json", b"{\"world_from_cam\": [[1, 0], [0, 1, 0, 0]]}", InvalidInputError, "list of numbers|only numbers"),
        ("p.json", b"{\"world_from_cam\": null}", InvalidInputError, "only numbers"),
        ("p.json", b"{\"pos\": 1}", InvalidInputError, "world_from_cam"),
        ("p.json", b"{", InvalidInputError, "not valid JSON"),
        ("p.json", b"[[NaN, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", InvalidPoseError, "NaN"),
        ("p.json", b"[[1e400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", InvalidPoseError, "NaN or inf"),
        ("p.txt", b"1 2 3", InvalidInputError, "4x4"),
        ("p.txt", b"1 2 x", InvalidInputError, "cannot parse"),
    ],
)
def test_bad_pose_files_are_typed(tmp_path, name, content, exc, match):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(exc, match=match):
        read_pose(tmp_path / name)


def test_huge_and_missing_pose_files(tmp_path):
    (tmp_path / "big.txt").write_bytes(b"1 " * (1 << 20))
    with pytest.raises(InvalidInputError, match="bytes"):
        read_pose(tmp_path / "big.txt")
    with pytest.raises(InvalidInputError, match="not found"):
        read_pose(tmp_path / "nope.json")
    with pytest.raises(InvalidInputError, match="not found"):
        read_pose(tmp_path)


# --------------------------------------------------------------------------- intrinsics


def test_inline_and_file_intrinsics(tmp_path):
    K = Intrinsics(400.0, 401.0, 251.5, 188.5, 504, 378)
    assert read_intrinsics("400,401,251.5,188.5,504,378") == K
    assert read_intrinsics(" 400, 401 ,251.5,188.5, 504.0 ,378") == K
    (tmp_path / "k.json").write_text(json.dumps(K.to_dict()))
    assert read_intrinsics(str(tmp_path / "k.json")) == K


@pytest.mark.parametrize(
    "spec, match",
    [
        ("inf,400,251.5,188.5,504,378", "fx must be finite"),  # fuzz root cause 4
        ("400,400,251.5,188.5,1e400,378", "width must be finite"),
        ("400,400,nan,188.5,504,378", "cx must be finite"),
        ("400,400,251.5,188.5,504,inf", "height must be finite"),
        ("400,400,251.5,188.5,252.7,378", "whole number"),  # never truncated
        ("400,400,251.5,188.5,504", "6 comma-separated"),
        ("400,400,251.5,188.5,504,abc", "numbers"),
        ("missing/intrinsics.json", "not found"),
        ("a" * 5000, "6 comma-separated"),
    ],
)
def test_bad_inline_intrinsics_are_typed(spec, match):
    with pytest.raises(InvalidInputError, match=match):
        read_intrinsics(spec)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"[400, 400, 251.5, 188.5, 504, 378]", "JSON object"),
        (b'{"fx": 400, "fy": 400, "cx": 1, "cy": 1, "width": null, "height": 10}', "width"),
        (b'{"fx": "abc", "fy": 400, "cx": 1, "cy": 1, "width": 10, "height": 10}', "fx"),
        (b'{"fx": 400, "fy": 400, "cx": 1, "cy": 1, "width": Infinity, "height": 10}', "width must be finite"),
        (b'{"fx": 400, "fy": 400, "cx": 1, "cy": 1, "width": 1e400, "height": 10}', "width must be finite"),
        (b"\xff\xfe{}", "not UTF-8"),
        (b"[" * 100000, "nested too deeply|not valid JSON"),
        (b"{}", "missing"),
    ],
)
def test_bad_intrinsics_files_are_typed(tmp_path, content, match):
    (tmp_path / "k.json").write_bytes(content)
    with pytest.raises(InvalidInputError, match=match):
        read_intrinsics(str(tmp_path / "k.json"))
