"""MPIMap: plane homographies, the pixel-centre convention, fitting, files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages
from verf.errors import InvalidInputError, MapLoadError
from verf.maps.base import SceneMap
from verf.maps.mpi import MPIGeometry, MPIMap, composite, load_mpi, plane_homography, pull_back
from verf.maps.mpi_fit import MPIFitConfig, fit_mpi
from verf.poses import axis_angle, invert, look_at, make_pose, project

torch.set_num_threads(1)

REF_K = Intrinsics(60.0, 62.0, 40.3, 30.6, 81, 61)  # texture grid, principal point off centre
REF_POSE = look_at(np.array([0.2, -0.1, 0.0]), np.array([0.5, 0.3, 10.0]), up=np.array([0.0, -1.0, 0.0]))
FRONT, BACK = 4.0, 10.0
BLOB = (47.3, 28.8)  # reference pixel of the pattern's centre


def logit(p):
    return np.log(p / (1 - p))


def blob_map(front_alpha_logit: float = 30.0) -> MPIMap:
    """Two planes: an opaque back plane and a front plane (opaque by default), one shared colour texture.

    The colour logits are a Gaussian around BLOB, so logit(render) is the bilinear
    interpolation of the pattern and its centroid can be read to a few 0.01 px.
    """
    u, v = np.meshgrid(np.arange(REF_K.width), np.arange(REF_K.height))
    pattern = -3.0 + 6.0 * np.exp(-((u - BLOB[0]) ** 2 + (v - BLOB[1]) ** 2) / (2 * 3.0**2))
    color = torch.as_tensor(np.stack([pattern, pattern, -pattern]), dtype=torch.float32)[None]
    alpha = torch.full((2, 1, REF_K.height, REF_K.width), front_alpha_logit)
    geometry = MPIGeometry(REF_POSE, REF_K, np.array([BACK, FRONT]))
    return MPIMap(geometry, alpha, color, device="cpu")


def centroid_of_blob(image: np.ndarray) -> np.ndarray:
    """Centroid (u, v) of the Gaussian in logit(red) - background."""
    red = np.clip(image[:, :, 0].astype(np.float64), 1e-6, 1 - 1e-6)
    m = np.clip(logit(red) + 3.0, 0.0, None)
    u, v = np.meshgrid(np.arange(image.shape[1]), np.arange(image.shape[0]))
    return np.array([(m * u).sum(), (m * v).sum()]) / m.sum()


def blob_world_point(depth: float) -> np.ndarray:
    ray = np.linalg.solve(REF_K.K, np.array([BLOB[0], BLOB[1], 1.0]))
    return (REF_POSE @ np.append(depth * ray, 1.0))[:3]


# --------------------------------------------------------------------------- geometry


def test_plane_homography_maps_points_on_the_plane():
    rng = np.random.default_rng(0)
    Ks, Kt = REF_K.K, Intrinsics(50.0, 51.0, 31.2, 22.7, 64, 48).K
    tgt_from_src = make_pose(axis_angle(rng.normal(size=3), 0.1), rng.normal(size=3) * 0.3)
    for depth in (2.0, 7.5):
        uv = rng.uniform(0, 60, size=(5, 2))
        X = depth * (np.linalg.inv(Ks) @ np.c_[uv, np.ones(5)].T).T  # on the plane z_src = depth
        expected, _ = project(Kt, invert(tgt_from_src), X)
        x = plane_homography(Ks, Kt, tgt_from_src, depth) @ np.c_[uv, np.ones(5)].T
        np.testing.assert_allclose((x[:2] / x[2]).T, expected, atol=1e-9)


def test_render_at_the_reference_reproduces_the_texture():
    mpi = blob_map()
    assert isinstance(mpi, SceneMap)
    image = mpi.render(REF_K, REF_POSE)
    assert image.dtype == np.float32 and image.shape == (REF_K.height, REF_K.width, 3)
    expected = torch.sigmoid(mpi.color[0]).permute(1, 2, 0).numpy()
    np.testing.assert_allclose(image, expected, atol=1e-5)


@pytest.mark.parametrize("dx, dy", [(0.23, 0.0), (0.0, -0.17), (0.11, 0.07)])
def test_translation_shifts_the_pattern_by_f_dx_over_depth(dx, dy):
    mpi = blob_map()
    T = REF_POSE.copy()
    T[:3, 3] += REF_POSE[:3, :3] @ np.array([dx, dy, 0.0])  # move along the camera's own x / y
    shift = centroid_of_blob(mpi.render(REF_K, T)) - centroid_of_blob(mpi.render(REF_K, REF_POSE))
    expected = -np.array([REF_K.fx * dx / FRONT, REF_K.fy * dy / FRONT])
    np.testing.assert_allclose(shift, expected, atol=0.05)


def test_pattern_lands_where_project_says_in_another_camera():
    mpi = blob_map()
    K = Intrinsics(50.0, 48.0, 28.7, 27.1, 64, 52)
    T = REF_POSE @ make_pose(axis_angle(np.array([0.3, 1.0, 0.2]), 0.05), np.array([0.15, -0.1, 0.3]))
    expected, _ = project(K.K, T, blob_world_point(FRONT)[None])
    np.testing.assert_allclose(centroid_of_blob(mpi.render(K, T)), expected[0], atol=0.05)
    # with the front plane transparent the pattern is on the back plane
    back = blob_map(front_alpha_logit=-30.0)
    expected, _ = project(K.K, T, blob_world_point(BACK)[None])
    np.testing.assert_allclose(centroid_of_blob(back.render(K, T)), expected[0], atol=0.05)


def test_training_path_matches_render():
    rng = np.random.default_rng(1)
    geometry = MPIGeometry(REF_POSE, REF_K, np.array([10.0, 6.0, 4.0, 3.0]))
    mpi = MPIMap(geometry, torch.randn(4, 1, 16, 21), torch.randn(2, 3, 16, 21), device="cpu")
    K = Intrinsics(50.0, 48.0, 28.7, 27.1, 64, 52)
    T = REF_POSE @ make_pose(axis_angle(np.array([0.3, 1.0, 0.2]), 0.05), np.array([0.2, -0.1, 0.3]))
    image = mpi.render(K, T)
    uv = np.stack([rng.integers(0, 64, 50), rng.integers(0, 52, 50)], axis=1)
    Hinv = torch.as_tensor(geometry.homographies_to_ref(K, T), dtype=torch.float32)
    grid, valid = pull_back(Hinv, torch.as_tensor(uv, dtype=torch.float32), REF_K)
    rgb = composite(*mpi.sample(grid, valid)).T.numpy()
    np.testing.assert_allclose(rgb, image[uv[:, 1], uv[:, 0]], atol=1e-5)


# --------------------------------------------------------------------------- fitting


def two_plane_scene(n_views: int = 6, w: int = 32, h: int = 24) -> PosedImages:
    """A textured back plane (z = 8) and a square occluder (z = 3), rendered exactly at a few translations."""
    K = Intrinsics(30.0, 30.0, 15.3, 11.7, w, h)
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy], axis=-1)
    images, poses = [], []
    for _ in range(n_views):
        c = np.array([*rng.uniform(-0.3, 0.3, 2), 0.0])
        back = c[:2] + 8.0 * rays
        front = c[:2] + 3.0 * rays
        img = np.stack([0.5 + 0.4 * np.sin(1.7 * back[..., 0] + k) * np.cos(1.3 * back[..., 1]) for k in range(3)], -1)
        occluder = (np.abs(front[..., 0] - 0.1) < 0.5) & (np.abs(front[..., 1]) < 0.4)
        img[occluder] = (0.9, 0.3, 0.1)
        images.append(img.astype(np.float32))
        poses.append(make_pose(np.eye(3), c))
    return PosedImages("planes", images, [K] * n_views, np.stack(poses), "m", near_far=np.tile([[2.5, 10.0]], (n_views, 1)))


def tiny_config(**kw) -> MPIFitConfig:
    base = dict(planes=4, color_groups=2, steps=60, minutes=None, batch_rays=512, lr=0.1, upsample_at=(0.3,),
                checkpoint_every_s=1e9, device="cpu")
    return MPIFitConfig(**{**base, **kw})


def test_fit_on_a_tiny_scene_lowers_the_loss_and_round_trips(tmp_path):
    ds = two_plane_scene()
    path = tmp_path / "tiny.pt"
    report = fit_mpi(ds, tiny_config(), path, train_indices=[1, 2, 3, 4, 5], progress=False)
    assert report.steps == 60 and path.is_file()
    assert np.mean(report.history[-10:]) < 0.5 * np.mean(report.history[:10])
    mpi = load_mpi(path, device="cpu")
    assert mpi.alpha.shape[-2:] == (mpi.geometry.ref_intrinsics.height, mpi.geometry.ref_intrinsics.width)
    for i in (0, 3):  # held-out view 0 and a training view
        a = mpi.render(ds.intrinsics[i], ds.world_from_cam[i])
        b = load_mpi(path, device="cpu").render(ds.intrinsics[i], ds.world_from_cam[i])
        np.testing.assert_array_equal(a, b)
        assert -10 * math.log10(np.mean((a - ds.images[i]) ** 2)) > 12.0
    assert mpi.meta["steps"] == 60 and mpi.meta["config"]["planes"] == 4


def test_interrupt_keeps_the_last_file_and_resume_continues(tmp_path, monkeypatch):
    import verf.maps.mpi_fit as fit_module

    ds = two_plane_scene()
    path = tmp_path / "run.pt"
    calls = {"n": 0}
    real = fit_module._add_tv_grad

    def interrupt_at_step_25(*args):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(fit_module, "_add_tv_grad", interrupt_at_step_25)
    with pytest.raises(KeyboardInterrupt):
        fit_mpi(ds, tiny_config(), path, progress=False)
    monkeypatch.setattr(fit_module, "_add_tv_grad", real)
    assert load_mpi(path).meta["steps"] == 24
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind
    report = fit_mpi(ds, tiny_config(), path, progress=False, resume=True)
    assert report.resumed_from_step == 24 and report.steps == 60 and len(report.history) == 36


def test_config_is_checked():
    with pytest.raises(InvalidInputError):
        MPIFitConfig(planes=6, color_groups=4)
    with pytest.raises(InvalidInputError):
        MPIFitConfig(steps=None, minutes=None)


# --------------------------------------------------------------------------- files


def test_bad_files_raise_map_load_error(tmp_path):
    mpi = blob_map()
    good = mpi.save(tmp_path / "good.pt")
    np.testing.assert_array_equal(load_mpi(good).render(REF_K, REF_POSE), mpi.render(REF_K, REF_POSE))
    data = good.read_bytes()
    cases = {
        "missing.pt": None,
        "truncated.pt": data[: len(data) // 2],
        "garbage.pt": b"\x00garbage, not a map" * 50,
        "empty.pt": b"",
    }
    for name, content in cases.items():
        if content is not None:
            (tmp_path / name).write_bytes(content)
        with pytest.raises(MapLoadError, match="cannot load MPI map"):
            load_mpi(tmp_path / name)
    torch.save({"format": "something-else", "version": 1}, tmp_path / "foreign.pt")
    with pytest.raises(MapLoadError, match="not a verf-mpi file"):
        load_mpi(tmp_path / "foreign.pt")
    payload = mpi.to_payload()
    payload["version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(MapLoadError, match="version"):
        load_mpi(tmp_path / "future.pt")
    torch.save(Intrinsics(1.0, 1.0, 0.0, 0.0, 8, 8), tmp_path / "code.pt")  # needs unpickling code
    with pytest.raises(MapLoadError) as e:
        load_mpi(tmp_path / "code.pt")
    assert "holds objects other than tensors" in str(e.value) and "weights_only=False" not in str(e.value)


# --- issue 7: fuzz root causes 9 (meta-device tensors) and 11 (camera centre on a plane) ----------------------------


def _axis_map(front_alpha_logit: float) -> MPIMap:
    """The blob map with the reference camera at the origin, axis-aligned, so a plane's depth can be hit exactly."""
    m = blob_map(front_alpha_logit)
    return MPIMap(MPIGeometry(np.eye(4), REF_K, np.array([BACK, FRONT])), m.alpha, m.color, device="cpu")


@pytest.mark.parametrize("depth", [FRONT, BACK])
def test_render_with_the_camera_centre_exactly_on_a_plane(depth):
    T = make_pose(np.eye(3), [0.0, 0.0, depth])  # the plane z_ref = depth passes through the camera centre
    K = Intrinsics(60.0, 62.0, 40.3, 30.6, 81, 61)
    img = _axis_map(30.0).render(K, T)  # used to raise numpy's LinAlgError
    assert img.shape == (61, 81, 3) and np.all(np.isfinite(img)) and 0.0 <= img.min() and img.max() <= 1.0
    if depth == FRONT:
        # The front plane is seen edge-on and covers nothing: the image is the back plane alone.
        np.testing.assert_allclose(img, _axis_map(-30.0).render(K, T), atol=1e-6)
    else:
        # On the farthest (opaque) plane every ray starts inside the scene; the render is its mean colour.
        mean = torch.sigmoid(_axis_map(30.0).color[0]).mean(dim=(1, 2)).numpy()
        np.testing.assert_allclose(img, np.broadcast_to(mean, img.shape), atol=1e-6)


def _payload_with(mpi: MPIMap, **tensors):
    payload = mpi.to_payload()
    payload["tensors"] = payload["tensors"] | tensors
    return payload


@pytest.mark.parametrize(
    "tensors, match",
    [
        (dict(alpha=torch.empty(2, 1, 61, 81, device="meta")), "meta-device"),
        (dict(color=torch.empty(1, 3, 61, 81, device="meta")), "meta-device"),
        (dict(alpha=torch.zeros(2, 1, 61, 81, dtype=torch.complex64)), "floating-point"),
        (dict(alpha=torch.zeros(2, 1, 61, 81, dtype=torch.int32)), "floating-point"),
        (dict(color=torch.full((1, 3, 61, 81), float("nan"))), "NaN"),
        (dict(alpha=torch.zeros(2, 1, 61, 81).to_sparse()), "dense"),
        (dict(alpha="not a tensor"), "tensor"),
    ],
)
def test_bad_tensors_in_a_map_file_are_map_load_errors(tmp_path, tensors, match):
    torch.save(_payload_with(blob_map(), **tensors), tmp_path / "bad.pt")
    with pytest.raises(MapLoadError, match=match):
        load_mpi(tmp_path / "bad.pt")


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m | {"ref_intrinsics": m["ref_intrinsics"] | {"width": 81.5}}, "whole number"),
        (lambda m: m | {"ref_intrinsics": [1, 2, 3]}, "JSON object"),
        (lambda m: m | {"depths": [10.0, float("nan")]}, "depths"),
        (lambda m: m | {"depths": ["a", "b"]}, "inconsistent"),
        (lambda m: m | {"depths": [4.0, 10.0]}, "decreasing"),
        (lambda m: m | {"ref_world_from_cam": "eye"}, "4x4"),
    ],
)
def test_bad_geometry_in_a_map_file_is_a_map_load_error(tmp_path, edit, match):
    import json

    payload = blob_map().to_payload()
    payload["meta"] = json.dumps(edit(json.loads(payload["meta"])))
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(MapLoadError, match=match):
        load_mpi(tmp_path / "bad.pt")


def test_deeply_nested_metadata_and_odd_format_tags(tmp_path):
    payload = blob_map().to_payload()
    payload["meta"] = "[" * 100000 + "]" * 100000
    torch.save(payload, tmp_path / "deep.pt")
    with pytest.raises(MapLoadError, match="nested too deeply|inconsistent"):
        load_mpi(tmp_path / "deep.pt")
    torch.save({"format": torch.zeros(3), "version": 1}, tmp_path / "tag.pt")
    with pytest.raises(MapLoadError, match="not a verf-mpi file"):
        load_mpi(tmp_path / "tag.pt")


def test_construction_checks_the_tensors_too():
    m = blob_map()
    with pytest.raises(InvalidInputError, match="meta-device"):
        MPIMap(m.geometry, torch.empty(2, 1, 61, 81, device="meta"), m.color, device="cpu")
    with pytest.raises(InvalidInputError, match="MPIGeometry"):
        MPIMap("geometry", m.alpha, m.color, device="cpu")


# --- issue 11: the CPU render (OpenCV warps, compiled compositing) equals the torch path ---------------------------


def _random_map(tex_w: int, tex_h: int, seed: int = 0) -> MPIMap:
    """Six planes, two colour groups, rough random logits (sharp edges test the sampling, not smoothness)."""
    g = torch.Generator().manual_seed(seed)
    alpha = torch.randn(6, 1, tex_h, tex_w, generator=g) * 3.0 - 1.0
    color = torch.randn(2, 3, tex_h, tex_w, generator=g) * 2.0
    geometry = MPIGeometry(REF_POSE, REF_K, np.array([10.0, 7.0, 5.0, 3.5, 2.5, 1.2]))
    return MPIMap(geometry, alpha, color, device="cpu")


def _poses() -> list[np.ndarray]:
    """Poses whose plane borders cross the image, with planes behind the camera, on the camera, and none of these."""
    rng = np.random.default_rng(3)
    poses = [REF_POSE]
    for _ in range(6):
        poses.append(REF_POSE @ make_pose(axis_angle(rng.normal(size=3), rng.uniform(0.02, 0.4)), rng.normal(size=3) * 0.6))
    poses.append(REF_POSE @ make_pose(np.eye(3), [0.3, -0.2, 2.0]))  # between planes: the nearest two are behind it
    poses.append(REF_POSE @ make_pose(axis_angle(np.array([0.0, 1.0, 0.0]), 1.2), [0.5, 0.0, 1.0]))  # planes seen obliquely
    poses.append(REF_POSE @ make_pose(np.eye(3), [0.1, 0.1, 3.5]))  # on a plane: seen edge-on
    return poses


@pytest.mark.parametrize("tex_w, tex_h", [(81, 61), (21, 16)])  # full size, and coarse as during a fit
def test_cpu_render_equals_the_torch_path(tex_w, tex_h):
    mpi = _random_map(tex_w, tex_h)
    K = Intrinsics(55.0, 57.0, 33.1, 24.6, 70, 50)
    for T in _poses():
        fast, ref = mpi.render(K, T), mpi.render_reference(K, T)
        assert fast.dtype == np.float32 and fast.shape == (50, 70, 3)
        np.testing.assert_allclose(fast, ref, atol=1e-4, rtol=0)
        assert np.abs(fast - ref).mean() < 1e-6


def test_cpu_render_beyond_the_farthest_plane_and_on_it():
    mpi = _random_map(81, 61)
    for z in (9.99999, 10.0, 12.0):  # just before the farthest plane, on it (its mean colour), behind it
        T = REF_POSE @ make_pose(np.eye(3), [0.2, 0.0, z])
        np.testing.assert_allclose(mpi.render(REF_K, T), mpi.render_reference(REF_K, T), atol=1e-4, rtol=0)


def test_cpu_render_sees_textures_changed_in_place():
    mpi = _random_map(81, 61)
    before = mpi.render(REF_K, REF_POSE)
    with torch.no_grad():
        mpi.color.add_(1.0)  # as an optimiser step does
    after = mpi.render(REF_K, REF_POSE)
    assert np.abs(after - before).max() > 0.01
    np.testing.assert_allclose(after, mpi.render_reference(REF_K, REF_POSE), atol=1e-4, rtol=0)
    mpi.alpha = torch.full_like(mpi.alpha, -30.0)  # replaced, as a resolution step does: only the far plane shows
    np.testing.assert_allclose(mpi.render(REF_K, REF_POSE), torch.sigmoid(mpi.color[0]).permute(1, 2, 0).numpy(),
                               atol=1e-5)


def test_cpu_render_equals_the_torch_path_at_extreme_poses():
    """Any rotation, cameras behind, between and a hair away from planes (coordinates near infinity)."""
    mpi = _random_map(81, 61, seed=1)
    K = Intrinsics(55.0, 57.0, 33.1, 24.6, 70, 50)
    rng = np.random.default_rng(5)
    for _ in range(60):
        z = rng.choice([3.5 - 1e-9, 3.5 + 1e-7, 2.5 - 1e-6, 1.2 + 1e-5, rng.uniform(-5.0, 9.0)])
        T = REF_POSE @ make_pose(axis_angle(rng.normal(size=3), rng.uniform(0.0, 3.1)), [*rng.normal(size=2) * 2.0, z])
        np.testing.assert_allclose(mpi.render(K, T), mpi.render_reference(K, T), atol=1e-4, rtol=0)


# --------------------------------------------------------------------------- depth


def _plane_map(front_alpha_logit: float) -> MPIMap:
    return blob_map(front_alpha_logit)


def _moved_pose() -> np.ndarray:
    return REF_POSE @ make_pose(axis_angle(np.array([0.1, -0.2, 0.05]) / np.linalg.norm([0.1, -0.2, 0.05]), math.radians(4.0)), np.array([0.3, -0.2, 0.5]))


@pytest.mark.parametrize("pose", ["ref", "moved"])
def test_render_with_depth_gives_the_render_and_the_depth_of_the_opaque_plane(pose):
    """An opaque front plane: every pixel's depth, back-projected, lies on that plane (reference z = FRONT)."""
    mpi = _plane_map(30.0)
    T = REF_POSE if pose == "ref" else _moved_pose()
    K = Intrinsics(58.0, 58.0, 39.0, 29.0, 80, 60)
    rgb, depth = mpi.render_with_depth(K, T)
    assert np.array_equal(rgb, mpi.render(K, T))  # the same composite, bit for bit
    assert depth.shape == (60, 80) and depth.dtype == np.float32
    u, v = np.meshgrid(np.arange(80.0), np.arange(60.0))
    on_front = np.isfinite(depth) & (np.abs(depth - FRONT) < 3.0)
    assert on_front.mean() > 0.5
    X_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1) * depth[..., None]
    X_ref = (invert(REF_POSE) @ T)[:3, :3] @ X_cam[on_front].T + (invert(REF_POSE) @ T)[:3, 3:4]
    assert np.allclose(X_ref[2], FRONT, atol=1e-3)


def test_render_with_depth_weights_plane_depths_like_colours():
    """Front alpha 1/2 at the reference camera: depth = FRONT / 2 + BACK / 2 where both planes cover the pixel."""
    _, depth = _plane_map(0.0).render_with_depth(REF_K, REF_POSE)
    assert np.allclose(depth[5:-5, 5:-5], 0.5 * FRONT + 0.5 * BACK, atol=1e-3)
    _, back = _plane_map(-40.0).render_with_depth(REF_K, REF_POSE)
    assert np.allclose(back[5:-5, 5:-5], BACK, atol=1e-3)


def test_render_with_depth_beyond_the_farthest_plane_gives_no_depth():
    mpi = _plane_map(30.0)
    T = REF_POSE @ make_pose(np.eye(3), np.array([0.0, 0.0, BACK + 1.0]))
    rgb, depth = mpi.render_with_depth(REF_K, T)
    assert depth is None and rgb.shape == (REF_K.height, REF_K.width, 3)


@pytest.mark.parametrize("shape", [(378, 504, 4), (7, 9000, 4), (1, 3, 4), (513, 741, 4)])
def test_sliced_sigmoid_is_torchs_sigmoid_bit_for_bit(shape):
    """The render squashes in slices that torch runs on the calling thread: torch's values on one thread, exactly."""
    import torch

    from verf.maps.mpi import _sigmoid_in_place, _sigmoid_rgb

    x = np.random.default_rng(1).normal(0.0, 4.0, shape).astype(np.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        whole = torch.from_numpy(x.copy()).sigmoid_().numpy()
        rgb = torch.from_numpy(x)[..., 1:].sigmoid().numpy()
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(_sigmoid_in_place(x.copy()), whole)
    assert np.array_equal(_sigmoid_rgb(x), rgb)
