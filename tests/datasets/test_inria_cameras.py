"""INRIA cameras.json: known cameras written the way the reference trainer writes them, read back, re-rendered."""

from __future__ import annotations

import json

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.datasets import load_dataset
from verf.datasets.detect import detect_format
from verf.datasets.inria_cameras import load_inria_cameras
from verf.errors import DatasetError
from verf.io import write_image
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats
from verf.poses import invert, look_at


def inria_camera_to_json(i: int, name: str, R_colmap: np.ndarray, t_colmap: np.ndarray, w: int, h: int,
                         fovx: float, fovy: float) -> dict:
    """INRIA's ``camera_to_JSON`` applied to a COLMAP camera (world-to-camera R, t), step by step.

    dataset_readers: ``R = qvec2rotmat(qvec).T`` (stored transposed), ``T = tvec``;
    graphics_utils.getWorld2View2: ``Rt[:3, :3] = R.T, Rt[:3, 3] = T``; camera_to_JSON:
    ``W2C = inv(Rt)``, ``position = W2C[:3, 3]``, ``rotation = W2C[:3, :3]``,
    ``fx = fov2focal(FovX, width)``.
    """
    R = R_colmap.T
    Rt = np.eye(4)
    Rt[:3, :3], Rt[:3, 3] = R.T, t_colmap
    W2C = np.linalg.inv(Rt)
    fov2focal = lambda fov, px: px / (2 * np.tan(fov / 2))  # noqa: E731
    return {"id": i, "img_name": name, "width": w, "height": h, "position": W2C[:3, 3].tolist(),
            "rotation": W2C[:3, :3].tolist(), "fy": fov2focal(fovy, h), "fx": fov2focal(fovx, w)}


def scene() -> GaussianSplats:
    rng = np.random.default_rng(3)
    n = 400
    return GaussianSplats(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), np.exp(rng.uniform(-2.5, -1.5, (n, 3))),
                          rng.uniform(0.4, 1.0, n), rng.uniform(-1.5, 1.5, (n, 1, 3)))


def test_known_cameras_round_trip(tmp_path):
    w, h = 96, 72
    fovx, fovy = 1.0, 0.8
    fx, fy = w / (2 * np.tan(fovx / 2)), h / (2 * np.tan(fovy / 2))
    K_true = Intrinsics(fx, fy, (w - 1) / 2, (h - 1) / 2, w, h)  # the principal point at the image centre
    m = GaussianMap(scene(), GaussianRenderConfig(background=(1.0, 1.0, 1.0)))
    (tmp_path / "images").mkdir()
    truths, entries = [], []
    for i in range(3):
        a = 2 * np.pi * i / 3
        world_from_cam = look_at(np.array([5 * np.cos(a), 5 * np.sin(a), 1.0]), np.zeros(3), up=(0, 0, 1.0))
        cam_from_world = invert(world_from_cam)  # what COLMAP stores (qvec, tvec)
        entries.append(inria_camera_to_json(i, f"frame_{i:03d}", cam_from_world[:3, :3], cam_from_world[:3, 3],
                                            w, h, fovx, fovy))
        write_image(tmp_path / "images" / f"frame_{i:03d}.png", m.render(K_true, world_from_cam))
        truths.append(world_from_cam)
    (tmp_path / "cameras.json").write_text(json.dumps(entries))
    assert detect_format(tmp_path) == "inria_cameras"
    ds = load_dataset(tmp_path)
    assert ds.image_names == ["frame_000.png", "frame_001.png", "frame_002.png"]
    np.testing.assert_allclose(ds.world_from_cam, np.stack(truths), atol=1e-9)
    for K, img, T in zip(ds.intrinsics, ds.images, ds.world_from_cam):
        assert K == pytest.approx(K_true) or (K.cx == pytest.approx(K_true.cx) and K.fx == pytest.approx(K_true.fx))
        # Re-rendered at the loaded camera, the image is the stored one (up to 8-bit PNG rounding).
        np.testing.assert_allclose(m.render(K, T), img, atol=1.0 / 255 + 1e-6)
    # A mirrored convention (OpenGL axes or a transposed rotation) would not reproduce the image.
    flip = ds.world_from_cam[0].copy()
    flip[:3, 1:3] *= -1
    assert np.abs(m.render(ds.intrinsics[0], flip) - ds.images[0]).mean() > 0.05


def test_downscaled_images_scale_the_intrinsics(tmp_path):
    w, h = 96, 72
    e = inria_camera_to_json(0, "a", np.eye(3), np.zeros(3), w, h, 1.0, 0.8)
    (tmp_path / "cameras.json").write_text(json.dumps([e]))
    write_image(tmp_path / "a.jpg", np.full((36, 48, 3), 0.5, np.float32))
    ds = load_inria_cameras(tmp_path / "cameras.json")
    K = ds.intrinsics[0]
    assert (K.width, K.height) == (48, 36)
    assert K.cx == pytest.approx((48 - 1) / 2) and K.fx == pytest.approx(e["fx"] / 2)


def test_bad_cameras_json(tmp_path):
    p = tmp_path / "cameras.json"
    p.write_text("{not json")
    with pytest.raises(DatasetError, match="JSON"):
        load_inria_cameras(p)
    p.write_text("[]")
    with pytest.raises(DatasetError, match="non-empty"):
        load_inria_cameras(p)
    p.write_text(json.dumps([{"id": 0, "img_name": "x", "width": 10, "height": 10, "fx": 5, "fy": 5,
                              "position": [0, 0, 0], "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}]))
    with pytest.raises(DatasetError):
        load_inria_cameras(p)
    p.write_text(json.dumps([{"id": 0, "img_name": "x", "width": 10, "height": 10, "fx": 5, "fy": 5,
                              "position": [0, 0, 0], "rotation": np.eye(3).tolist()}]))
    with pytest.raises(DatasetError, match="none of the 1 cameras"):
        load_inria_cameras(p)
