"""verf map-fit on an RGB-D run: a Gaussian map fused from the depth of an exported room run (Kinect-like noisy
depth, exact poses), read back as an INRIA .ply, scored at a held-out frame against its photo and the true depth."""

import json

import numpy as np
import pytest

from verf.datasets import load_dataset
from verf.errors import DatasetError, InvalidInputError
from verf.io import load_map
from verf.maps.rgbd_fusion import RGBDFusionConfig, fuse_rgbd, select_keyframes, smooth_depth

FAST = RGBDFusionConfig(voxel_size=0.06, max_keyframes=12, fit_views=6, fit_iterations=30)
"""Coarse voxels and few keyframes: the test fuses in seconds."""


@pytest.fixture(scope="module")
def room_run(tmp_path_factory):
    """The first 17 frames of the room as a TUM RGB-D folder (held-out frames 0, 8 and 16)."""
    from verf.scenes import build_scene
    from verf.scenes.export import export_tum_rgbd

    out = tmp_path_factory.mktemp("rgbd") / "room"
    export_tum_rgbd(build_scene("room"), out, n_frames=17)
    return out


@pytest.fixture(scope="module")
def fused(room_run, tmp_path_factory):
    ds = load_dataset(room_run)
    out = tmp_path_factory.mktemp("map") / "map.ply"
    report = fuse_rgbd(ds, FAST, out, progress=False)
    return ds, out, report


def test_fused_map_loads_and_renders_the_held_out_frame(fused):
    from verf.scenes import build_scene

    ds, out, report = fused
    assert report.n_gaussians == len(load_map(str(out)).splats) > 1000
    assert set(report.keyframes) <= set(report.train_indices)
    assert not set(report.keyframes) & {0, 8, 16}  # held-out frames are never fused
    scene_map = load_map(str(out))
    i = 8
    K, T, photo = ds.intrinsics[i], ds.world_from_cam[i], ds.images[i]
    render = scene_map.render_full(K, T)
    assert render.alpha.mean() > 0.85
    psnr = -10 * np.log10(np.mean((render.rgb.astype(np.float64) - photo) ** 2))
    constant = -10 * np.log10(np.mean((photo - photo.reshape(-1, 3).mean(0)) ** 2))
    assert psnr > constant + 1.0, (psnr, constant)
    assert report.heldout_psnr_per_view[i] == pytest.approx(psnr, abs=0.05)
    # depth close to the truth where the map is opaque
    truth = build_scene("room").world.render_depth(K, T)
    ok = np.isfinite(render.depth) & np.isfinite(truth)
    assert ok.mean() > 0.8
    err = np.abs(render.depth[ok] - truth[ok])
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.3, (np.median(err), np.percentile(err, 90))
    info = json.loads(out.with_name(out.name + ".fit.json").read_text())
    assert info["representation"] == "rgbd-fusion" and 0 not in info["train_indices"]


def test_no_depth_is_a_dataset_error_that_says_what_to_do(fused, tmp_path):
    import dataclasses

    ds, _, _ = fused
    photos_only = dataclasses.replace(ds, depths=None)
    with pytest.raises(DatasetError, match="no depth images.*--representation gaussians"):
        fuse_rgbd(photos_only, FAST, tmp_path / "m.ply", progress=False)
    empty = dataclasses.replace(ds, depths=[np.zeros_like(d) for d in ds.depths])
    with pytest.raises(DatasetError, match="depth scale"):
        fuse_rgbd(empty, FAST, tmp_path / "m.ply", progress=False)
    assert not (tmp_path / "m.ply").exists()


def test_config_checks():
    with pytest.raises(InvalidInputError):
        RGBDFusionConfig(voxel_size=-1.0)
    with pytest.raises(InvalidInputError):
        RGBDFusionConfig(sh_degree=2)
    with pytest.raises(InvalidInputError):
        RGBDFusionConfig(max_keyframes="ten")


def test_smoothing_keeps_edges_and_keyframes_follow_motion():
    d = np.full((20, 20), 2.0, np.float32)
    d[:, 10:] = 4.0
    d[5, 5] = 0.0
    s = smooth_depth(d + np.float32(0.01) * np.random.default_rng(0).standard_normal(d.shape).astype(np.float32) *
                     (d > 0), 2, 0.05)
    assert s[5, 5] == 0.0
    assert np.all(np.abs(s[:, :10][d[:, :10] > 0] - 2.0) < 0.02) and np.all(np.abs(s[:, 10:] - 4.0) < 0.02)
    T = np.repeat(np.eye(4)[None], 10, 0)
    T[:, 0, 3] = np.arange(10) * 0.03
    assert list(select_keyframes(T, np.arange(10), 0.1, 5.0, 60)) == [0, 4, 8]
    assert len(select_keyframes(T, np.arange(10), 0.01, 5.0, 3)) == 3


def test_map_fit_cli_fuses_an_rgbd_folder(room_run, tmp_path, monkeypatch):
    """`verf map-fit RGBD_FOLDER map.ply` picks the fusion (auto: the dataset has depth)."""
    from verf import cli

    calls = []
    monkeypatch.setattr(cli, "map_check", lambda m, d, **kw: calls.append((m, d, kw)))
    out = tmp_path / "map.ply"
    assert cli.main(["map-fit", str(room_run), str(out), "--rgbd.voxel-size", "0.08", "--rgbd.max-keyframes", "6",
                     "--rgbd.fit-views", "3", "--rgbd.fit-iterations", "10"]) == 0
    assert len(load_map(str(out)).splats) > 500
    assert calls == [(str(out), room_run, {"max_side": cli.FIT_CHECK_MAX_SIDE})]  # the closing check, shrunk
