"""COLMAP models: the fixture COLMAP wrote from fern's photos (benchmarks/make_colmap_fixture.py), text copies of it,
models written with pycolmap for each camera model, and bad models."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from helpers import shared_data_dir  # noqa: E402

from verf.datasets import colmap_points, detect_format, load_colmap, load_dataset, load_llff  # noqa: E402
from verf.datasets.colmap import SUPPORTED_MODELS, colmap_poses  # noqa: E402
from verf.errors import DatasetError  # noqa: E402
from verf.poses import rotation_angle_deg  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "colmap_fern" / "sparse" / "0"


def fern_images() -> Path:
    root = shared_data_dir()
    p = root / "llff" / "fern" / "images_8" if root else None
    if p is None or not p.is_dir():
        pytest.skip("fern's images_8 not found in the shared data folder (set VERF_SHARED_DATA)")
    return p


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R src + t - dst|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def text_copy(tmp_path: Path) -> Path:
    out = tmp_path / "text_model"
    out.mkdir()
    pycolmap.Reconstruction(str(FIXTURE)).write_text(str(out))
    return out


# --------------------------------------------------------------------------- the model alone (no images needed)


def test_fixture_is_a_colmap_model_with_rigs_and_frames():
    names = sorted(p.name for p in FIXTURE.iterdir())
    assert names == ["cameras.bin", "frames.bin", "images.bin", "points3D.bin", "rigs.bin"]
    names, poses, cams = colmap_poses(FIXTURE)
    assert names == [f"image{i:03d}.png" for i in range(20)]
    assert poses.shape == (20, 4, 4)
    assert {c.model for c in cams} == {"SIMPLE_RADIAL"}
    K = cams[0].intrinsics
    assert (K.width, K.height) == (504, 378)
    cam = next(iter(pycolmap.Reconstruction(str(FIXTURE)).cameras.values()))
    assert K.cx == pytest.approx(cam.principal_point_x - 0.5) and K.cy == pytest.approx(cam.principal_point_y - 0.5)
    assert cams[0].dist[0] == pytest.approx(cam.params[3]) and not np.any(cams[0].dist[1:])


def test_poses_and_camera_reproduce_colmaps_own_projection():
    """Every observed point projected with verf's pose, K and OpenCV distortion lands where COLMAP's own camera model
    puts it (minus COLMAP's half-pixel), and near COLMAP's keypoint."""
    rec = pycolmap.Reconstruction(str(FIXTURE))
    names, poses, cams = colmap_poses(FIXTURE)
    by_name = {im.name: im for im in rec.images.values()}
    worst, resid = 0.0, []
    for name, T, cam in zip(names, poses, cams):
        im = by_name[name]
        obs = [p for p in im.points2D if p.has_point3D()]
        X = np.array([rec.points3D[p.point3D_id].xyz for p in obs])
        cam_from_world = np.linalg.inv(T)
        rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
        ours, _ = cv2.projectPoints(X, rvec, cam_from_world[:3, 3], cam.intrinsics.K, cam.dist)
        theirs = np.array([rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * x) for x in X])
        worst = max(worst, float(np.abs(ours.reshape(-1, 2) - (theirs - 0.5)).max()))
        resid.append(np.linalg.norm(ours.reshape(-1, 2) - (np.array([p.xy for p in obs]) - 0.5), axis=1))
    assert worst < 1e-6
    resid = np.concatenate(resid)
    assert len(resid) > 5000 and np.median(resid) < 1.0  # COLMAP's mean reprojection error is 0.70 px


def test_points_are_the_models_points():
    xyz, rgb = colmap_points(FIXTURE)
    rec = pycolmap.Reconstruction(str(FIXTURE))
    assert xyz.shape == (rec.num_points3D(), 3) and rgb.shape == xyz.shape
    assert rgb.dtype == np.float32 and 0.0 <= rgb.min() and rgb.max() <= 1.0 and rgb.std() > 0.05
    some = next(iter(rec.points3D.values()))
    assert np.any(np.all(np.isclose(xyz, some.xyz), axis=1))
    # the points lie in front of every camera that sees them: the pose is world_from_cam, not its inverse
    _, poses, _ = colmap_poses(FIXTURE)
    z = (xyz - poses[0][:3, 3]) @ poses[0][:3, 2]
    assert np.mean(z > 0) > 0.99


def test_text_copy_reads_the_same(tmp_path):
    txt = text_copy(tmp_path)
    assert (txt / "rigs.txt").is_file() and (txt / "frames.txt").is_file()
    n1, p1, c1 = colmap_poses(FIXTURE)
    n2, p2, c2 = colmap_poses(txt)
    assert n1 == n2 and np.allclose(p1, p2, atol=1e-9)
    assert c1[0].intrinsics == c2[0].intrinsics
    assert detect_format(txt) == "colmap"
    # a model from before COLMAP 3.12 (no rigs, no frames) reads too
    (txt / "rigs.txt").unlink()
    (txt / "frames.txt").unlink()
    n3, p3, _ = colmap_poses(txt)
    assert n3 == n1 and np.allclose(p3, p1, atol=1e-9)


def test_unsupported_camera_model_names_the_file_and_model(tmp_path):
    txt = text_copy(tmp_path)
    cameras = txt / "cameras.txt"
    lines = cameras.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line and not line.startswith("#"))
    cam_id, _, w, h, f, cx, cy, _k = lines[i].split()
    lines[i] = f"{cam_id} OPENCV_FISHEYE {w} {h} {f} {f} {cx} {cy} 0.01 0 0 0"  # hand-edited: a fisheye camera
    cameras.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        colmap_poses(txt)
    assert "OPENCV_FISHEYE" in str(e.value) and str(cameras) in str(e.value)
    assert "SIMPLE_RADIAL" in str(e.value)  # says what is supported


def test_broken_models_are_dataset_errors(tmp_path):
    bad = tmp_path / "truncated"
    shutil.copytree(FIXTURE, bad)
    data = (bad / "images.bin").read_bytes()
    (bad / "images.bin").write_bytes(data[:1000])
    with pytest.raises(DatasetError, match="cannot read the COLMAP model"):
        colmap_poses(bad)
    garbled = text_copy(tmp_path)
    (garbled / "cameras.txt").write_text("1 PINHOLE wide 378 400 400 250 190\n")
    with pytest.raises(DatasetError, match="cannot read the COLMAP model"):
        colmap_poses(garbled)
    with pytest.raises(DatasetError, match="not a COLMAP model"):
        colmap_poses(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        colmap_poses(tmp_path / "nowhere")


def test_missing_images_folder_says_where_it_looked(tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(FIXTURE, scene / "sparse" / "0")
    assert detect_format(scene) == "colmap" and detect_format(scene / "sparse" / "0") == "colmap"
    with pytest.raises(DatasetError, match=r"scene/images"):
        load_dataset(scene)
    (scene / "images").mkdir()
    with pytest.raises(DatasetError, match="image000.png"):
        load_dataset(scene)


# --------------------------------------------------------------------------- each camera model, written by pycolmap

W, H = 160, 120
COLMAP_PARAMS = {  # COLMAP pixel convention; principal point off centre on purpose
    "SIMPLE_PINHOLE": [150.0, 90.3, 52.7],
    "PINHOLE": [150.0, 141.0, 90.3, 52.7],
    "SIMPLE_RADIAL": [150.0, 90.3, 52.7, -0.12],
    "RADIAL": [150.0, 90.3, 52.7, -0.12, 0.05],
    "OPENCV": [150.0, 141.0, 90.3, 52.7, -0.12, 0.05, 0.004, -0.003],
}


def write_model(root: Path, model: str, image_scale: int = 1) -> "pycolmap.Camera":
    """A one-image model with the given camera, and its image: a 16-bit ramp whose R and G hold the pixel's own
    OpenCV coordinates (u / (w - 1), v / (h - 1)), so an undistorted image tells where each pixel was sampled."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, model, 100.0, W, H)
    cam.params = COLMAP_PARAMS[model]
    rec.add_camera_with_trivial_rig(cam)
    image = pycolmap.Image(name="ramp.png", camera_id=1, image_id=1)
    pose = pycolmap.Rigid3d(np.hstack([cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], [[0.3], [-0.1], [2.0]]]))
    rec.add_image_with_trivial_frame(image, pose)
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True)
    rec.write_binary(str(model_dir))
    w, h = W * image_scale, H * image_scale
    u, v = np.meshgrid(np.arange(w) / (w - 1), np.arange(h) / (h - 1))
    bgr = np.stack([np.zeros_like(u), v, u], axis=2)
    (root / "images").mkdir()
    assert cv2.imwrite(str(root / "images" / "ramp.png"), np.round(bgr * 65535).astype(np.uint16))
    return cam


@pytest.mark.parametrize("model,image_scale", [(m, 1) for m in SUPPORTED_MODELS] + [("OPENCV", 2)])
def test_each_camera_model_undistorts_onto_its_own_K(tmp_path, model, image_scale):
    cam = write_model(tmp_path, model, image_scale)
    ds = load_dataset(tmp_path)  # scene/sparse/0 + scene/images
    assert detect_format(tmp_path) == "colmap" and ds.name == tmp_path.name
    K = ds.intrinsics[0]
    w, h = W * image_scale, H * image_scale
    s = image_scale
    assert (K.width, K.height) == (w, h)
    assert K.cx == pytest.approx(cam.principal_point_x * s - 0.5)
    assert K.cy == pytest.approx(cam.principal_point_y * s - 0.5)
    assert K.fx == pytest.approx(cam.focal_length_x * s) and K.fy == pytest.approx(cam.focal_length_y * s)
    # where COLMAP's own camera model says the ray of each output pixel meets the photo
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    src = cam.img_from_cam(rays) * s - 0.5  # COLMAP pixels at the camera's size -> OpenCV pixels of the photo
    got = np.stack([ds.images[0][..., 0] * (w - 1), ds.images[0][..., 1] * (h - 1)], axis=-1).reshape(-1, 2)
    inside = np.all((src >= 1) & (src <= [w - 2, h - 2]), axis=1)
    assert inside.mean() > 0.8
    err = np.abs(got[inside] - src[inside]).max()
    assert err < 0.02, f"{model}: undistorted pixels sampled up to {err:.3f} px from where COLMAP projects them"
    if model not in ("SIMPLE_PINHOLE", "PINHOLE"):
        assert np.abs(src[inside] - np.stack([u, v], -1).reshape(-1, 2)[inside]).max() > 1.0  # distortion was real


def test_images_of_another_aspect_ratio_are_refused(tmp_path):
    write_model(tmp_path, "PINHOLE")
    cv2.imwrite(str(tmp_path / "images" / "ramp.png"), np.zeros((H, W + 40, 3), np.uint8))
    with pytest.raises(DatasetError, match="aspect"):
        load_colmap(tmp_path / "sparse" / "0")


# --------------------------------------------------------------------------- with fern's photos (shared data)


def test_fern_model_loads_with_images_and_matches_llff_poses():
    images = fern_images()
    ds = load_colmap(FIXTURE, images_dir=images)
    assert len(ds) == 20 and ds.image_size == (378, 504)
    assert ds.points is not None and len(ds.points) == len(ds.point_colors) > 1000
    assert ds.near_far is not None and np.all(ds.near_far[:, 0] > 0) and np.all(ds.near_far[:, 1] > ds.near_far[:, 0])
    assert ds.held_out_indices().tolist() == [0, 8, 16]
    llff = load_llff(images.parent)
    assert ds.image_names == llff.image_names
    C_colmap, C_llff = ds.world_from_cam[:, :3, 3], llff.world_from_cam[:, :3, 3]
    s, R, t = umeyama(C_colmap, C_llff)
    resid = np.linalg.norm(s * C_colmap @ R.T + t - C_llff, axis=1)
    spread = np.sqrt(((C_llff - C_llff.mean(0)) ** 2).sum(1).mean())
    # measured with pycolmap 4.2.1: mean 0.95 %, max 1.6 % of the camera spread; 0.33 deg rotation
    assert resid.mean() < 0.02 * spread and resid.max() < 0.04 * spread
    rot = [rotation_angle_deg((R @ ds.world_from_cam[i, :3, :3]).T @ llff.world_from_cam[i, :3, :3])
           for i in range(len(ds))]
    assert max(rot) < 1.0
    # the same photos scaled by s: depth bounds agree with LLFF's within the two calibrations' difference
    assert np.median(ds.near_far[:, 0] * s / llff.near_far[:, 0]) == pytest.approx(1.0, abs=0.3)


def test_fern_scene_layout_through_load_dataset(tmp_path):
    images = fern_images()
    scene = tmp_path / "fern_colmap"
    shutil.copytree(FIXTURE, scene / "sparse" / "0")
    (scene / "images").symlink_to(images)
    ds = load_dataset(scene)
    assert ds.name == "fern_colmap" and len(ds) == 20
    direct = load_colmap(FIXTURE, images_dir=images)
    assert np.allclose(ds.world_from_cam, direct.world_from_cam)
    # SIMPLE_RADIAL was undistorted: the photo changed, most near the corners
    raw = cv2.cvtColor(cv2.imread(str(images / "image000.png")), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    diff = np.abs(ds.images[0] - raw).mean(axis=2)
    assert diff[:40, :40].mean() > diff[170:210, 230:270].mean()


# --------------------------------------------------------------------------- a built-in scene exported as a COLMAP model


def test_exported_scene_reads_back_with_exact_truth(tmp_path):
    from verf.cli import main
    from verf.scenes import build_scene

    out = tmp_path / "tiny_colmap"
    assert main(["scene-export", "tiny", str(out), "--format", "colmap", "--frames", "6"]) == 0
    assert detect_format(out) == "colmap"
    ds = load_dataset(out)
    scene = build_scene("tiny")
    assert len(ds) == 6 and ds.image_names == [f"view_{i:04d}.png" for i in range(6)]
    assert np.abs(ds.world_from_cam - scene.views[:6]).max() < 1e-12
    assert ds.intrinsics[0] == scene.intrinsics  # off-centre principal point (124.9, 94.8) kept through COLMAP's +0.5
    assert scene.intrinsics.cx != (scene.intrinsics.width - 1) / 2
    # the 3D points lie on the world's surface, and each track's keypoints are its projections
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_points3D() > 1000 and rec.compute_mean_track_length() > 1.5
    assert rec.compute_mean_reprojection_error() < 1e-6
    K = scene.intrinsics
    on_surface = np.zeros(len(ds.points), bool)
    for T in ds.world_from_cam:
        z_true = scene.world.render_depth(K, T)
        Xc = (ds.points - T[:3, 3]) @ T[:3, :3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K.fx * Xc[:, 0] / Xc[:, 2] + K.cx)
            v = np.round(K.fy * Xc[:, 1] / Xc[:, 2] + K.cy)
        inside = (Xc[:, 2] > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        i = np.nonzero(inside)[0]
        on_surface[i] |= np.abs(z_true[v[i].astype(int), u[i].astype(int)] - Xc[i, 2]) < 0.01 * Xc[i, 2]
    assert on_surface.mean() > 0.99  # each point is seen, on the surface, by some view
    # a text copy of the export reads the same
    txt = tmp_path / "txt"
    txt.mkdir()
    rec.write_text(str(txt))
    assert np.allclose(load_colmap(txt, images_dir=out / "images").world_from_cam, ds.world_from_cam, atol=1e-12)


@pytest.mark.slow  # about 10 s, most of it importing torch
def test_exported_model_reaches_map_fit_and_evaluate(tmp_path):
    """The path `verf map-fit` and `verf evaluate --dataset` take: load_dataset, a map fitted on the training views
    (near/far from the model's points), then the held-out views as sensor images."""
    from verf.datasets.evaluation import photo_source
    from verf.maps.mpi_fit import MPIFitConfig, fit_mpi
    from verf.scenes import build_scene
    from verf.scenes.export import export_colmap

    out = export_colmap(build_scene("tiny"), tmp_path / "tiny_colmap", n_images=9, n_points=900)
    ds = load_dataset(out)
    assert ds.near_far is not None and np.all(ds.near_far[:, 0] > 0.3)
    cfg = MPIFitConfig(planes=4, color_groups=2, steps=2, minutes=None, batch_rays=256, upsample_at=(), device="cpu",
                       texture_scale=0.1, max_texture_factor=1.0, checkpoint_every_s=1e9)
    fit_mpi(ds, cfg, tmp_path / "map.pt", train_indices=ds.train_indices(), progress=False)
    src, views = photo_source(out, tmp_path / "map.pt", "held-out", epsilon=0.05)
    assert views == [0, 8] and len(src.images) == 9 and src.units.startswith("COLMAP")
