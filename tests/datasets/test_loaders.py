"""Loaders: synthetic round trips of a known camera, error messages, and the real data in shared/data."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from verf.datasets import PosedImages, detect_format, load_dataset, load_llff, load_nex, load_transforms_json
from verf.datasets.llff import nerf_scale, read_poses_bounds
from verf.errors import DatasetError
from verf.poses import axis_angle, llff_to_opencv, project, rotation_angle_deg


def shared_data() -> Path:
    env = os.environ.get("VERF_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def needs(rel: str) -> Path:
    p = shared_data() / rel
    if not p.exists():
        pytest.skip(f"real data {p} not found (set VERF_SHARED_DATA to the shared/data folder)")
    return p


# --------------------------------------------------------------------------- synthetic cameras


def known_cameras() -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, C): OpenCV camera-to-world rotations (columns right, down, forward) and centres."""
    rng = np.random.default_rng(3)
    cams = []
    for k in range(3):
        R = axis_angle(rng.normal(size=3), 0.3 + 0.4 * k)
        cams.append((R, rng.normal(size=3)))
    return cams


def expected_pixel(R: np.ndarray, C: np.ndarray, X: np.ndarray, fx, fy, cx, cy) -> np.ndarray:
    """Pinhole projection written out from the axis meanings (no verf code)."""
    right, down, forward = R[:, 0], R[:, 1], R[:, 2]
    d = X - C
    return np.array([cx + fx * (d @ right) / (d @ forward), cy + fy * (d @ down) / (d @ forward)])


def probe_points(R: np.ndarray, C: np.ndarray) -> dict[str, np.ndarray]:
    right, down, forward = R[:, 0], R[:, 1], R[:, 2]
    return {
        "ahead": C + 3.0 * forward,
        "right": C + 3.0 * forward + 0.4 * right,
        "below": C + 3.0 * forward + 0.3 * down,
    }


def write_png(path: Path, w: int, h: int, value: int = 128) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), value, np.uint8)
    img[: h // 2, : w // 2] = (255, 0, 0)  # blue in BGR: top-left quadrant
    assert cv2.imwrite(str(path), img)


def make_llff(root: Path, W=320, H=240, f=300.0, near=(2.0, 3.0, 4.0)) -> Path:
    """An LLFF scene from known_cameras(): columns written by hand as [down, right, back]."""
    rows = []
    for (R, C), n in zip(known_cameras(), near):
        c2w = np.stack([R[:, 1], R[:, 0], -R[:, 2], C], axis=1)  # LLFF: down, right, back, centre
        mat = np.concatenate([c2w, np.array([[H], [W], [f]], float)], axis=1)
        rows.append(np.concatenate([mat.reshape(-1), [n, 10.0 * n]]))
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.array(rows))
    for i in range(len(rows)):
        write_png(root / "images_8" / f"image{i:03d}.png", W // 8, H // 8)
    return root


def make_transforms(root: Path, missing: int = 1, **camera) -> Path:
    """A transforms.json from known_cameras(), OpenGL columns [right, up, back] written by hand."""
    root.mkdir(parents=True, exist_ok=True)
    cam = {"fl_x": 50.0, "fl_y": 55.0, "cx": 30.0, "cy": 17.0, "w": 64, "h": 48, **camera}
    frames = []
    for i, (R, C) in enumerate(known_cameras()):
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([R[:, 0], -R[:, 1], -R[:, 2]], axis=1)
        c2w[:3, 3] = C
        frames.append({"file_path": f"images/{i:04d}.png", "transform_matrix": c2w.tolist()})
        if i >= missing:
            write_png(root / "images" / f"{i:04d}.png", int(cam["w"]), int(cam["h"]))
    (root / "transforms.json").write_text(json.dumps({**cam, "frames": frames}))
    return root


# --------------------------------------------------------------------------- round trips


def test_llff_round_trip_of_a_known_camera(tmp_path):
    ds = load_llff(make_llff(tmp_path / "scene"))
    s = 1.0 / (0.75 * 2.0)
    assert ds.scale == pytest.approx(s)
    assert ds.near_far.min() == pytest.approx(1 / 0.75)
    f = 300.0 / 8
    for i, (R, C) in enumerate(known_cameras()):
        K = ds.intrinsics[i]
        assert (K.width, K.height) == (40, 30)
        assert K.fx == pytest.approx(f) and K.fy == pytest.approx(f)
        # LLFF's principal point is the image centre: (w - 1) / 2 with pixel centres at integers
        assert (K.cx, K.cy) == pytest.approx((19.5, 14.5))
        np.testing.assert_allclose(ds.world_from_cam[i][:3, 3], C * s, atol=1e-12)
        pts = probe_points(R, C)
        uv, z = project(K.K, ds.world_from_cam[i], np.stack(list(pts.values())) * s)
        assert np.all(z > 0)
        ahead, right, below = uv
        np.testing.assert_allclose(ahead, (K.cx, K.cy), atol=1e-9)
        assert right[0] > ahead[0] + 1 and abs(right[1] - ahead[1]) < 1e-9
        assert below[1] > ahead[1] + 1 and abs(below[0] - ahead[0]) < 1e-9
        for X, got in zip(pts.values(), uv):
            np.testing.assert_allclose(got, expected_pixel(R, C, X, f, f, 19.5, 14.5), atol=1e-9)


def test_transforms_json_round_trip_of_a_known_camera(tmp_path):
    root = make_transforms(tmp_path / "cap", missing=1)
    with pytest.warns(UserWarning, match="1 of 3 frames skipped"):
        ds = load_transforms_json(root)
    assert len(ds) == 2 and ds.image_names == ["0001.png", "0002.png"]
    for j, (R, C) in enumerate(known_cameras()[1:]):
        K = ds.intrinsics[j]
        # instant-ngp / nerfstudio put the top-left pixel centre at (0.5, 0.5): OpenCV's cx is cx - 0.5
        assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((50.0, 55.0, 29.5, 16.5))
        pts = probe_points(R, C)
        uv, z = project(K.K, ds.world_from_cam[j], np.stack(list(pts.values())))
        assert np.all(z > 0)
        ahead, right, below = uv
        np.testing.assert_allclose(ahead, (29.5, 16.5), atol=1e-9)
        assert right[0] > ahead[0] + 1 and below[1] > ahead[1] + 1
        for X, got in zip(pts.values(), uv):
            np.testing.assert_allclose(got, expected_pixel(R, C, X, 50.0, 55.0, 29.5, 16.5), atol=1e-9)
    # the image is RGB: the top-left quadrant was written blue
    assert ds.images[0].dtype == np.float32 and ds.images[0].shape == (48, 64, 3)
    np.testing.assert_allclose(ds.images[0][0, 0], (0.0, 0.0, 1.0))


def test_transforms_json_camera_angle_and_downscale(tmp_path):
    angle = 2 * np.arctan(32 / 40.0)  # fl = 40 for w = 64
    root = make_transforms(tmp_path / "cap", missing=0, camera_angle_x=angle)
    data = json.loads((root / "transforms.json").read_text())
    for k in ("fl_x", "fl_y", "cx", "cy"):
        del data[k]
    (root / "transforms.json").write_text(json.dumps(data))
    ds = load_transforms_json(root / "transforms.json", downscale=2)
    K = ds.intrinsics[0]
    assert (K.width, K.height) == (32, 24)
    assert K.fx == pytest.approx(20.0) and K.fy == pytest.approx(20.0)
    assert (K.cx, K.cy) == pytest.approx((15.5, 11.5))  # image centre of 32x24, OpenCV pixel centres


def test_transforms_json_undistorts_onto_the_same_pinhole(tmp_path):
    w, h, f, cx, cy = 160, 120, 100.0, 80.0, 60.0  # transforms.json (pixel-corner) convention
    dist = np.array([0.25, -0.1, 0.002, -0.001, 0.0])
    K = np.array([[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]])  # OpenCV convention
    target = np.array([130.0, 95.0])  # where the dot must be after undistortion (OpenCV pixels)
    ray = np.array([[(target[0] - K[0, 2]) / f, (target[1] - K[1, 2]) / f, 1.0]])
    distorted, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, dist)
    du, dv = distorted.reshape(2)
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    blob = np.exp(-((uu - du) ** 2 + (vv - dv) ** 2) / (2 * 2.0**2))
    img = np.repeat((blob * 255).round().astype(np.uint8)[:, :, None], 3, axis=2)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    frame = {"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}
    cam = {"fl_x": f, "fl_y": f, "cx": cx, "cy": cy, "w": w, "h": h, "k1": 0.25, "k2": -0.1, "p1": 0.002, "p2": -0.001}
    (tmp_path / "transforms.json").write_text(json.dumps({**cam, "frames": [frame]}))
    out = load_transforms_json(tmp_path).images[0][:, :, 0].astype(np.float64)
    assert np.hypot(du - target[0], dv - target[1]) > 5  # the distortion moves the dot noticeably
    win = out * (np.hypot(uu - target[0], vv - target[1]) < 8)
    centroid = np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()
    np.testing.assert_allclose(centroid, target, atol=0.2)


def test_held_out_and_train_indices():
    ds = PosedImages("x", [np.zeros((8, 8, 3), np.float32)] * 20, [_k8()] * 20, np.stack([np.eye(4)] * 20), "m")
    assert ds.held_out_indices().tolist() == [0, 8, 16]
    assert ds.train_indices().tolist() == [i for i in range(20) if i % 8]
    # the validation split (a map's settings are chosen on it) is neither held-out nor outside the training views
    assert ds.validation_indices().tolist() == [4, 12]
    assert set(ds.validation_indices()) <= set(ds.train_indices())


def _k8():
    from verf.camera import Intrinsics

    return Intrinsics(10.0, 10.0, 3.5, 3.5, 8, 8)


def test_posed_images_rejects_inconsistent_sets():
    img, K = np.zeros((8, 8, 3), np.float32), _k8()
    with pytest.raises(DatasetError, match="world_from_cam"):
        PosedImages("x", [img, img], [K, K], np.stack([np.eye(4)]), "m")
    with pytest.raises(DatasetError, match="one size"):
        PosedImages("x", [img, np.zeros((9, 8, 3), np.float32)], [K, K], np.stack([np.eye(4)] * 2), "m")


# --------------------------------------------------------------------------- errors and detection


def test_llff_errors_are_actionable(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_llff(tmp_path / "nope")
    root = make_llff(tmp_path / "scene")
    with pytest.raises(DatasetError, match="images_4"):
        load_llff(root, factor=4)
    (root / "images_8" / "image002.png").unlink()
    with pytest.raises(DatasetError, match="2 images but poses_bounds.npy has 3 poses"):
        load_llff(root)
    (root / "images_8" / "image002.png").write_bytes(b"not a png at all")
    with pytest.raises(DatasetError, match="cannot decode"):
        load_llff(root)
    np.save(root / "poses_bounds.npy", np.zeros((3, 15)))
    with pytest.raises(DatasetError, match=r"\(N, 17\)"):
        load_llff(root)
    (root / "poses_bounds.npy").unlink()
    with pytest.raises(DatasetError, match="poses_bounds.npy"):
        load_llff(root)


def test_transforms_errors_are_actionable(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_transforms_json(tmp_path)
    (tmp_path / "transforms.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="JSON"):
        load_transforms_json(tmp_path)
    root = make_transforms(tmp_path / "cap", missing=3)
    with pytest.raises(DatasetError, match="none of the 3 frames"):
        load_transforms_json(root)


def test_nex_needs_the_original_bounds(tmp_path):
    root = tmp_path / "scene"
    (root / "images_nex").mkdir(parents=True)
    write_png(root / "images_nex" / "img001.png", 40, 30)
    np.save(root / "nex_poses_bounds_in_llff_frame.npy", np.concatenate([np.eye(3, 4).reshape(-1), [1, 2]])[None])
    np.save(root / "nex_hwf_cxcy.npy", np.array([30, 40, 50, 50, 20, 15.0]))
    with pytest.raises(DatasetError, match="poses_bounds.npy"):
        load_nex(root)


def test_load_dataset_detects_the_format(tmp_path):
    llff = make_llff(tmp_path / "llff")
    tj = make_transforms(tmp_path / "tj", missing=0)
    assert detect_format(llff) == "llff" and detect_format(tj) == "transforms_json"
    assert detect_format(tj / "transforms.json") == "transforms_json"
    assert len(load_dataset(llff)) == 3 and len(load_dataset(tj)) == 3
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the dataset format"):
        load_dataset(tmp_path / "empty")


# --------------------------------------------------------------------------- the real data


def test_real_fern():
    ds = load_llff(needs("llff/fern"))
    assert len(ds) == 20 and ds.image_size == (378, 504)
    K = ds.intrinsics[0]
    assert K.fx == pytest.approx(407.57, abs=0.01) and K.fy == pytest.approx(407.57, abs=0.01)
    assert (K.cx, K.cy) == pytest.approx((251.5, 188.5))
    assert ds.near_far[:, 0].min() == pytest.approx(1 / 0.75)
    assert ds.scale == pytest.approx(1 / (0.75 * 16.98529618), rel=1e-6)
    assert ds.held_out_indices().tolist() == [0, 8, 16]
    assert ds.image_names[0] == "image000.png" and ds.images[0].dtype == np.float32
    # forward-facing: every camera looks roughly along the mean direction
    z = ds.world_from_cam[:, :3, 2]
    assert np.all(z @ z.mean(0) / np.linalg.norm(z.mean(0)) > np.cos(np.radians(20)))


@pytest.mark.parametrize("scene, n", [("fortress", 42)])
def test_real_nex_agrees_with_llff_poses(scene, n):
    root = needs(f"llff/{scene}")
    ds = load_nex(root)
    assert len(ds) == n and ds.image_size == (378, 504)
    c2w, hwf, bounds = read_poses_bounds(root / "poses_bounds.npy")
    s = nerf_scale(bounds)
    assert ds.scale == pytest.approx(s)
    np.testing.assert_allclose(ds.near_far, bounds * s)  # LLFF's robust bounds of the same photos
    assert ds.near_far[:, 0].min() == pytest.approx(1 / 0.75)
    hwf_nex = np.load(root / "nex_hwf_cxcy.npy")
    K = ds.intrinsics[0]
    assert K.fx == pytest.approx(hwf_nex[2] * 504 / hwf_nex[1])
    assert K.cx == pytest.approx((hwf_nex[4] - 0.5 + 0.5) * 504 / hwf_nex[1] - 0.5)  # not centred
    llff = np.stack([llff_to_opencv(m) for m in c2w])
    centre_err = np.linalg.norm(ds.world_from_cam[:, :3, 3] - llff[:, :3, 3] * s, axis=1)
    assert centre_err.mean() < 0.05  # data README: 0.008-0.032 units
    angles = [rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(ds.world_from_cam, llff)]
    assert max(angles) < 1.0  # data README: a systematic 0.2-0.6 deg


def test_real_fox_skips_missing_frames():
    root = needs("instant_ngp/fox")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = load_dataset(root, downscale=8)
    assert any("17 of 67 frames skipped" in str(w.message) for w in caught)
    assert len(ds) == 50 and ds.image_size == (240, 135)
    K = ds.intrinsics[0]
    assert K.fx == pytest.approx(1375.52 / 8) and K.cx == pytest.approx((554.558 - 0.5 + 0.5) / 8 - 0.5)
    # The cameras circle the fox: the point nearest to all optical axes is in front of every camera.
    C, z = ds.world_from_cam[:, :3, 3], ds.world_from_cam[:, :3, 2]
    A = sum(np.eye(3) - np.outer(d, d) for d in z)
    b = sum((np.eye(3) - np.outer(d, d)) @ c for c, d in zip(C, z))
    focus = np.linalg.solve(A, b)
    assert np.all(np.einsum("ij,ij->i", focus - C, z) > 0)
