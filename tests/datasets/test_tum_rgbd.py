"""TUM RGB-D folders: real files in the benchmark's layout (rgb.txt, depth.txt, 16-bit depth PNGs, groundtruth.txt),
written here with known poses, depth and time offsets, then read back."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from verf.datasets import detect_format, load_dataset, load_tum_rgbd
from verf.datasets.tum_rgbd import read_depth
from verf.errors import DatasetError
from verf.monitoring.tum import write_tum
from verf.poses import axis_angle

W, H = 96, 72
K = {"fx": 80.0, "fy": 82.0, "cx": 50.3, "cy": 33.6, "width": W, "height": H}


def ramp_bgr(t: float) -> np.ndarray:
    """A 16-bit colour frame whose R and G hold the pixel's own coordinates u / (W - 1), v / (H - 1); B holds t."""
    u, v = np.meshgrid(np.arange(W) / (W - 1), np.arange(H) / (H - 1))
    return np.round(np.stack([np.full_like(u, t % 1.0), v, u], axis=2) * 65535).astype(np.uint16)


def depth_png(k: int) -> np.ndarray:
    """Depth of frame k in TUM units (5000 per metre): 1 m + 1 mm per column + 1 cm per frame; a hole at the corner."""
    u = np.arange(W)[None, :].repeat(H, 0)
    d = 5000 + 5 * u + 50 * k
    d[:4, :4] = 0
    return d.astype(np.uint16)


def true_pose(t: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle(np.array([0.2, 1.0, 0.1]), 0.3 * t)
    T[:3, 3] = [0.5 * t, 0.1 * np.sin(t), 1.0]
    return T


def write_folder(root: Path, n: int = 20, dist: dict | None = None, depth_offset: float = 0.004,
                 intrinsics: dict | None = None) -> dict:
    """n colour frames at 30 Hz, depth stamped ``depth_offset`` s later, ground truth at 100 Hz (a few ms off)."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t0 = 1305031102.175304
    rgb_t = t0 + np.arange(n) / 30.0
    rgb_lines, depth_lines = ["# color images", "# timestamp filename"], ["# depth maps", "# timestamp filename"]
    for k, t in enumerate(rgb_t):
        name = f"rgb/{t:.6f}.png"
        assert cv2.imwrite(str(root / name), ramp_bgr(k / n))
        rgb_lines.append(f"{t:.6f} {name}")
        td = t + depth_offset
        dname = f"depth/{td:.6f}.png"
        assert cv2.imwrite(str(root / dname), depth_png(k))
        depth_lines.append(f"{td:.6f} {dname}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt_t = np.arange(t0 - 0.5, rgb_t[-1] + 0.5, 0.01) + 0.0013
    write_tum(root / "groundtruth.txt", gt_t, [true_pose(t - t0) for t in gt_t])
    (root / "intrinsics.json").write_text(json.dumps({**K, **(dist or {}), **(intrinsics or {})}))
    return {"rgb_t": rgb_t, "gt_t": gt_t, "t0": t0}


def test_round_trip_pairs_by_time_and_reads_depth_in_metres(tmp_path):
    info = write_folder(tmp_path)
    assert detect_format(tmp_path) == "tum_rgbd"
    ds = load_dataset(tmp_path)
    assert len(ds) == 20 and ds.units.startswith("metres")
    assert np.allclose(ds.timestamps, info["rgb_t"])
    gt_t = info["gt_t"]
    for k, t in enumerate(info["rgb_t"]):
        nearest = gt_t[np.argmin(np.abs(gt_t - t))]
        assert np.allclose(ds.world_from_cam[k], true_pose(nearest - info["t0"]), atol=1e-8)
        expected = depth_png(k).astype(np.float64) / 5000.0
        assert np.allclose(ds.depths[k], expected, atol=1e-6)
        assert ds.depths[k][0, 0] == 0.0  # missing stays missing
        assert ds.images[k][0, 0, 2] == pytest.approx(k / 20, abs=1e-4)  # depth k is paired with colour k
    assert ds.intrinsics[0].cx == K["cx"] and ds.intrinsics[0].fy == K["fy"]
    assert ds.image_names[0] == f"{info['rgb_t'][0]:.6f}.png"
    assert ds.held_out_indices().tolist() == [0, 8, 16]
    assert np.allclose(ds.near_far[0], np.percentile(ds.depths[0][ds.depths[0] > 0], [0.1, 99.9]))


def test_stride_and_held_out_rule_apply_to_the_frames_used(tmp_path):
    info = write_folder(tmp_path, n=30)
    ds = load_dataset(tmp_path, stride=3)
    assert len(ds) == 10 and np.allclose(ds.timestamps, info["rgb_t"][::3])
    assert ds.held_out_indices().tolist() == [0, 8]
    assert ds.images[1][0, 0, 2] == pytest.approx(3 / 30, abs=1e-4)
    with pytest.raises(DatasetError, match="stride"):
        load_tum_rgbd(tmp_path, stride=0)


def test_depth_scale_stated_in_the_intrinsics_file_or_as_an_argument(tmp_path):
    write_folder(tmp_path, intrinsics={"depth_scale": 1000})
    ds = load_tum_rgbd(tmp_path)
    assert ds.depths[0][10, 10] == pytest.approx((5000 + 50) / 1000.0)
    ds = load_tum_rgbd(tmp_path, depth_scale=5000)
    assert ds.depths[0][10, 10] == pytest.approx((5000 + 50) / 5000.0)


def test_explicit_trajectory_and_intrinsics_files(tmp_path):
    info = write_folder(tmp_path)
    other = tmp_path / "other.tum"
    shifted = [true_pose(t - info["t0"]) @ np.diag([1, 1, 1, 1.0]) for t in info["rgb_t"]]
    for T in shifted:
        T[:3, 3] += [0, 0, 5]
    write_tum(other, info["rgb_t"] + 0.001, shifted)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({**K, "fx": 90.0}))
    ds = load_tum_rgbd(tmp_path, trajectory=other, intrinsics=cam)
    assert np.allclose(ds.world_from_cam[:, 2, 3], np.array([T[2, 3] for T in shifted]))
    assert ds.intrinsics[0].fx == 90.0


def test_distortion_is_removed_from_colour_and_depth_alike(tmp_path):
    dist = {"k1": 0.2, "k2": 0.05, "p1": 0.003, "p2": -0.002, "k3": 0.0}
    write_folder(tmp_path, n=2, dist=dist)
    ds = load_tum_rgbd(tmp_path)
    Kmat = np.array([[K["fx"], 0, K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(u - K["cx"]) / K["fx"], (v - K["cy"]) / K["fy"], np.ones_like(u)], -1).reshape(-1, 3)
    coeffs = np.array([dist[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    src, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), Kmat, coeffs)
    src = src.reshape(H, W, 2)
    inside = np.all((src >= 1) & (src <= [W - 2, H - 2]), axis=2)
    assert inside.mean() > 0.7 and np.abs(src - np.stack([u, v], -1))[inside].max() > 1.0
    col_u = ds.images[0][..., 0] * (W - 1)
    assert np.abs(col_u - src[..., 0])[inside].max() < 0.02  # colour: bilinear, exactly where the lens put it
    dep_u = (ds.depths[0] * 5000 - 5000) / 5  # depth encodes its source column
    ok = inside & (ds.depths[0] > 0)
    assert np.abs(dep_u - np.round(src[..., 0]))[ok].max() <= 1.0  # depth: nearest neighbour, never blended
    assert set(np.unique(np.round(ds.depths[0][ok] * 5000) % 5)) == {0}  # only values the sensor wrote
    outside = np.any((src < -1) | (src > [W, H]), axis=2)
    assert outside.any() and np.all(ds.depths[0][outside] == 0)  # nothing seen there: missing, not invented


# --------------------------------------------------------------------------- bad input


def test_missing_depth_file_is_named(tmp_path):
    write_folder(tmp_path, n=4)
    victim = sorted((tmp_path / "depth").iterdir())[2]
    victim.unlink()
    with pytest.raises(DatasetError) as e:
        load_tum_rgbd(tmp_path)
    assert str(victim) in str(e.value) and "16-bit PNG" in str(e.value)


def test_eight_bit_depth_is_refused(tmp_path):
    write_folder(tmp_path, n=4)
    victim = sorted((tmp_path / "depth").iterdir())[1]
    cv2.imwrite(str(victim), (depth_png(0) // 256).astype(np.uint8))
    with pytest.raises(DatasetError) as e:
        load_tum_rgbd(tmp_path)
    assert str(victim) in str(e.value) and "uint8" in str(e.value) and "16-bit single-channel" in str(e.value)
    with pytest.raises(DatasetError, match="16-bit"):
        read_depth(sorted((tmp_path / "rgb").iterdir())[0], 5000)  # a colour frame is not depth either


def test_frames_with_no_pose_within_tolerance_are_dropped_and_counted(tmp_path):
    info = write_folder(tmp_path, n=20)
    gt_t = info["gt_t"]
    gap = (gt_t > info["rgb_t"][5] - 0.021) & (gt_t < info["rgb_t"][7] + 0.021)  # the tracker lost frames 5, 6, 7
    write_tum(tmp_path / "groundtruth.txt", gt_t[~gap], [true_pose(t - info["t0"]) for t in gt_t[~gap]])
    with pytest.warns(UserWarning, match="dropped 3 of 20"):
        ds = load_tum_rgbd(tmp_path)  # as TUM's associate.py: a motion-capture gap drops its frames
    assert len(ds) == 17 and not np.any(np.isin(ds.timestamps, info["rgb_t"][5:8]))
    kept = np.delete(np.arange(20), [5, 6, 7])
    kept_gt = gt_t[~gap]
    nearest = [kept_gt[np.argmin(np.abs(kept_gt - info["rgb_t"][k]))] for k in kept]
    np.testing.assert_allclose(ds.world_from_cam, [true_pose(t - info["t0"]) for t in nearest], atol=1e-8)
    with pytest.raises(DatasetError) as e:
        load_tum_rgbd(tmp_path, skip_unmatched=False)
    msg = str(e.value)
    assert "3 of 20" in msg and "groundtruth.txt" in msg and "ground-truth pose" in msg
    assert f"{info['rgb_t'][5]:.6f}" in msg
    assert load_tum_rgbd(tmp_path, max_time_diff=0.1).timestamps.size == 20


def test_a_trajectory_that_misses_most_frames_is_refused(tmp_path):
    info = write_folder(tmp_path, n=20)
    gt_t = info["gt_t"]
    late = gt_t > info["rgb_t"][10] + 0.021  # a trajectory that starts after half the run: not a gap
    write_tum(tmp_path / "groundtruth.txt", gt_t[late], [true_pose(t - info["t0"]) for t in gt_t[late]])
    with pytest.raises(DatasetError) as e:
        load_tum_rgbd(tmp_path)
    msg = str(e.value)
    assert "11 of 20" in msg and "groundtruth.txt" in msg and "same recording" in msg and "50%" in msg


def test_frames_with_no_depth_within_tolerance_are_counted(tmp_path):
    write_folder(tmp_path, n=10)
    lines = (tmp_path / "depth.txt").read_text().splitlines()
    (tmp_path / "depth.txt").write_text("\n".join(lines[:5] + lines[7:]) + "\n")  # the depth of frames 3, 4 dropped
    with pytest.raises(DatasetError, match=r"2 of 10 colour frames have no depth image in .*depth\.txt within 0.02 s"):
        load_tum_rgbd(tmp_path, skip_unmatched=False)
    with pytest.warns(UserWarning, match="dropped 2 of 10"):
        ds = load_tum_rgbd(tmp_path)
    kept = (0, 1, 2, 5, 6, 7, 8, 9)
    assert [round(ds.depths[k][10, 10] * 5000) for k in range(len(ds))] == [5050 + 50 * k for k in kept]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(load_tum_rgbd(tmp_path, max_time_diff=0.04)) == 10  # a looser tolerance pairs the neighbours


def test_missing_and_malformed_files(tmp_path):
    write_folder(tmp_path, n=3)
    (tmp_path / "intrinsics.json").rename(tmp_path / "cam.json")
    with pytest.raises(DatasetError, match=r"TUM RGB-D folder without its camera: write .*intrinsics\.json \(fx fy cx cy width height"):
        load_tum_rgbd(tmp_path)
    (tmp_path / "cam.json").write_text(json.dumps({**K, "k1": "big"}))
    with pytest.raises(DatasetError, match="k1 must be a finite number"):
        load_tum_rgbd(tmp_path, intrinsics=tmp_path / "cam.json")
    (tmp_path / "cam.json").write_text(json.dumps({**K, "width": W * 2}))
    with pytest.raises(DatasetError, match="intrinsics are for"):
        load_tum_rgbd(tmp_path, intrinsics=tmp_path / "cam.json")
    (tmp_path / "intrinsics.json").write_text(json.dumps(K))
    (tmp_path / "groundtruth.txt").rename(tmp_path / "gt.tum")
    with pytest.raises(DatasetError, match=r"ground truth trajectory.*groundtruth\.txt"):
        load_tum_rgbd(tmp_path)
    assert len(load_tum_rgbd(tmp_path, trajectory=tmp_path / "gt.tum")) == 3
    (tmp_path / "gt.tum").rename(tmp_path / "groundtruth.txt")
    victim = sorted((tmp_path / "depth").iterdir())[0]
    cv2.imwrite(str(victim), np.zeros((H // 2, W // 2), np.uint16))
    with pytest.raises(DatasetError, match="registered to the colour camera"):
        load_tum_rgbd(tmp_path)
    (tmp_path / "rgb.txt").write_text("1305031102.1 \n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:1: expected 'timestamp filename'"):
        load_tum_rgbd(tmp_path)
    (tmp_path / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match="lists no colour images"):
        load_tum_rgbd(tmp_path)


# --------------------------------------------------------------------------- a built-in scene exported as a TUM RGB-D run


def test_exported_room_run_reads_back_with_exact_truth_and_sensor_like_depth(tmp_path):
    from verf.cli import main
    from verf.scenes import build_scene

    out = tmp_path / "tiny_rgbd"
    assert main(["scene-export", "tiny", str(out), "--format", "tum-rgbd", "--frames", "9"]) == 0
    assert detect_format(out) == "tum_rgbd"
    ds = load_dataset(out)
    scene = build_scene("tiny")
    assert len(ds) == 9 and ds.intrinsics[0] == scene.intrinsics
    assert np.abs(ds.world_from_cam - scene.views[:9]).max() < 1e-8  # TUM files carry 9 decimals
    depth_t = np.array([float(line.split()[0]) for line in (out / "depth.txt").read_text().splitlines()
                        if not line.startswith("#")])
    assert np.allclose(depth_t - ds.timestamps, 0.004, atol=2e-6)  # depth stamped 4 ms after colour
    errs, missing = [], []
    for k in (0, 4, 8):
        true = scene.world.render_depth(scene.intrinsics, scene.views[k]).astype(np.float64)
        d = ds.depths[k]
        ok = d > 0
        missing.append(1 - ok.mean())
        err = np.abs(d[ok] - true[ok])
        near, far = ok & (true < 2.0), ok & (true > 4.0)
        errs.append((np.median(err), np.median(np.abs(d - true)[near]), np.median(np.abs(d - true)[far])))
        # missing at depth edges: pixels next to a jump of > 10 % have (almost) no depth
        jump = np.zeros_like(ok)
        jump[:, 1:] |= np.abs(np.diff(true, axis=1)) > 0.1 * true[:, 1:]
        assert jump.sum() > 20 and ok[jump].mean() < 0.05
        assert np.allclose(np.round(d[ok] * 5000), d[ok] * 5000, atol=1e-3)  # quantised to the PNG's 1/5000 m
    med, near, far = np.array(errs).mean(axis=0)
    assert 0.002 < med < 0.05  # noisy, but depth
    assert far > 3 * near  # noise grows with depth (squared: 2x the distance, more than 3x the error)
    assert 0.05 < np.mean(missing) < 0.5
    assert (out / "map.npz").is_file() and json.loads((out / "export.json").read_text())["epsilon"] == 0.05


def test_depth_sensor_model_on_a_step():
    """Two fronto-parallel planes, 1 m (left) and 3 m (right): the step loses its depth, noise and steps grow with z^2."""
    from verf.camera import Intrinsics
    from verf.scenes.export import DepthSensorModel

    Kc = Intrinsics(200.0, 200.0, 99.5, 74.5, 200, 150)
    true = np.where(np.arange(200)[None, :] < 100, 1.0, 3.0).repeat(150, 0).astype(np.float32)
    colour = np.full((150, 200, 3), 0.5, np.float32)
    colour[:20, :20] = 0.02  # a dark patch
    model = DepthSensorModel(random_drop=0.0)
    d = model.apply(true, colour, Kc, np.random.default_rng(1))
    assert np.all(d[:, 99:101] == 0)  # both sides of the step
    assert (d[20:, 2:98] > 0).mean() > 0.99 and (d[:, 102:198] > 0).mean() > 0.99
    assert 0.3 < (d[:20, :20] == 0).mean() < 0.9  # dark: often missing
    e1, e3 = d[20:, 2:98] - 1.0, d[:, 102:198] - 3.0
    assert abs(np.median(e1)) < 0.002 and abs(np.median(e3)) < 0.02
    assert 5 < np.std(e3[e3 != -3]) / np.std(e1[e1 != -1]) < 15  # ~ (3 - 0.4)^2 / (1 - 0.4)^2 with the base term
    levels3 = np.unique(np.round(d[:, 102:198], 4))
    assert np.min(np.diff(levels3[levels3 > 0])) > 0.015  # disparity quantisation: ~26 mm steps at 3 m
    d_hole = DepthSensorModel(max_depth_m=2.0).apply(true, colour, Kc, np.random.default_rng(1))
    assert np.all(d_hole[:, 100:] == 0)  # beyond the range
    d_inf = model.apply(np.full_like(true, np.inf), colour, Kc, np.random.default_rng(1))
    assert np.all(d_inf == 0)  # nothing hit: no depth


@pytest.mark.slow  # about 10 s: 12 frames through VERF-Light and VERF-PnP
def test_verf_monitor_runs_on_an_exported_rgbd_folder(tmp_path):
    """issue 20 item 5: the same folder with an estimate trajectory; monitoring uses the colour frames (rgb.txt)."""
    from verf.cli import main
    from verf.monitoring.tum import read_tum

    folder = tmp_path / "tiny_rgbd"
    assert main(["scene-export", "tiny", str(folder), "--format", "tum-rgbd"]) == 0
    gt = read_tum(folder / "groundtruth.txt")
    est = gt.world_from_cam.copy()
    est[6:, :3, 3] += [0.2, 0.0, 0.0]  # the estimate jumps 4 epsilon away at frame 6
    write_tum(tmp_path / "est.tum", gt.timestamps + 0.002, est)
    run = tmp_path / "run"
    main(["monitor", str(run), "--images", str(folder), "--trajectory", str(tmp_path / "est.tum"),
          "--intrinsics", str(folder / "intrinsics.json"), "--map", str(folder / "map.npz"), "--epsilon", "0.05",
          "--ground-truth", str(folder / "groundtruth.txt"), "--workers", "1"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == 12 and summary["frames_without_estimate"] == 0
    assert summary["alert_raised"] and summary["frame_of_first_alert"] >= 6


def test_exported_run_through_a_real_kinect_lens_reads_back_undistorted(tmp_path):
    """TUM freiburg1's distortion on the exported camera: the files hold distorted colour and depth; the reader's
    undistortion brings the depth back onto the pinhole truth, which the raw files are not."""
    from verf.scenes import build_scene
    from verf.scenes.export import TUM_FR1_DISTORTION, export_tum_rgbd

    scene = build_scene("tiny")
    out = export_tum_rgbd(scene, tmp_path / "fr1_like", n_frames=3, distortion=TUM_FR1_DISTORTION)
    cam = json.loads((out / "intrinsics.json").read_text())
    assert [cam[k] for k in ("k1", "k2", "p1", "p2", "k3")] == list(TUM_FR1_DISTORTION)
    ds = load_tum_rgbd(out)
    depth_files = [line.split()[1] for line in (out / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    for k in range(3):
        true = scene.world.render_depth(scene.intrinsics, scene.views[k])
        d = ds.depths[k]
        ok = d > 0
        assert ok.mean() > 0.6 and (np.abs(d - true) < 0.03 * true)[ok].mean() > 0.98
        raw = read_depth(out / depth_files[k], 5000.0)
        rim = np.zeros_like(ok)
        rim[:20], rim[-20:], rim[:, :20], rim[:, -20:] = True, True, True, True
        raw_ok, und_ok = rim & (raw > 0), rim & ok
        assert (np.abs(raw - true) < 0.03 * true)[raw_ok].mean() < (np.abs(d - true) < 0.03 * true)[und_ok].mean() - 0.1
