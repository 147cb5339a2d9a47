"""verf map-fit on an RGB-D run: a Gaussian map fused from the depth of an exported room run (Kinect-like noisy
depth, exact poses), read back as an INRIA .ply, scored at a held-out frame against its photo and the true depth."""

import dataclasses
import json

import numpy as np
import pytest

from verf.datasets import load_dataset
from verf.errors import DatasetError, InvalidInputError
from verf.io import load_map
from verf.maps.rgbd_fusion import RGBDFusionConfig, fuse_rgbd, select_keyframes, smooth_depth

FAST = RGBDFusionConfig(voxel_size=0.06, max_keyframes=12, fit_views=6, fit_iterations=30, refine_minutes=0.0)
"""Coarse voxels and few keyframes, no refinement: the test fuses in seconds."""
REFINE = dataclasses.replace(FAST, refine_minutes=1.0, refine_steps=12)
"""... then 12 refinement steps."""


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
    with pytest.raises(InvalidInputError):
        RGBDFusionConfig(refine_minutes=-1.0)
    with pytest.raises(InvalidInputError):
        RGBDFusionConfig(refine_sh_degree=4)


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
    from verf.datasets.options import DatasetOptions, read_dataset

    calls = []
    monkeypatch.setattr(cli, "_closing_map_check", lambda m, d, data: calls.append((m, d, data)) or 0)
    out = tmp_path / "map.ply"
    assert cli.main(["map-fit", str(room_run), str(out), "--rgbd.voxel-size", "0.08", "--rgbd.max-keyframes", "6",
                     "--rgbd.fit-views", "3", "--rgbd.fit-iterations", "10", "--steps", "3"]) == 0
    assert len(load_map(str(out)).splats) > 500
    assert calls == [(out, room_run, DatasetOptions())]  # the closing check, on the dataset read alike
    record = json.loads(out.with_name(out.name + ".fit.json").read_text())
    ds = read_dataset(room_run)
    assert record["train_names"] == [ds.image_names[i] for i in record["train_indices"]]  # the frames, by name
    refine = record["refine"]
    assert refine["ran"] and refine["steps"] == 3 and refine["minutes"] <= 3.0  # --steps: the refinement's steps
    assert not out.with_name(out.name + ".refine").exists()


def test_map_fit_cli_refinement_options(room_run, tmp_path, monkeypatch, capsys):
    """--rgbd.refine-minutes 0 turns the refinement off; --minutes bounds the whole run; the options have help."""
    from verf import cli
    from verf.maps import rgbd_fusion

    seen = []
    monkeypatch.setattr(rgbd_fusion, "fuse_rgbd", lambda ds, cfg, out, **kw: seen.append((cfg, kw)))
    monkeypatch.setattr(cli, "_closing_map_check", lambda m, d, data: 0)
    assert cli.main(["map-fit", str(room_run), str(tmp_path / "m.ply"), "--rgbd.refine-minutes", "0"]) == 0
    assert cli.main(["map-fit", str(room_run), str(tmp_path / "m.ply"), "--minutes", "7", "--rgbd.refine-minutes",
                     "2.5", "--rgbd.refine-max-side", "320"]) == 0
    (off, kw_off), (on, kw_on) = seen
    assert off.refine_minutes == 0.0 and on.refine_minutes == 2.5 and on.refine_max_side == 320
    assert on.refine_steps is None and 6.5 < kw_on["total_minutes"] <= 7.0
    assert 9.0 < kw_off["total_minutes"] <= 10.0  # --rgbd.map-fit-minutes (10) below the default --minutes (20)
    with pytest.raises(SystemExit):
        cli.main(["map-fit", "--help"])
    help_text = capsys.readouterr().out
    for option in ("--rgbd.refine-minutes", "--rgbd.refine-steps", "--rgbd.refine-max-side",
                   "--rgbd.refine-lr-means", "--rgbd.refine-sh-degree", "--rgbd.map-fit-minutes"):
        assert option in help_text


@pytest.fixture(scope="module")
def refined(room_run, fused, tmp_path_factory):
    """The fused map refined for 12 steps, the indices the fit was given recorded."""
    from verf.maps import gaussian_fit

    ds, _, _ = fused
    given = []
    real = gaussian_fit.fit_gaussians

    def spy(dataset, config, out_path, train_indices=None, **kw):
        given.append(np.asarray(train_indices).copy())
        return real(dataset, config, out_path, train_indices=train_indices, **kw)

    mp = pytest.MonkeyPatch()
    mp.setattr(gaussian_fit, "fit_gaussians", spy)
    try:
        out = tmp_path_factory.mktemp("refined") / "map.ply"
        report = fuse_rgbd(ds, REFINE, out, progress=False)
    finally:
        mp.undo()
    return out, report, given


def _train_mse(ds, path, views):
    m = load_map(str(path))
    return float(np.mean([np.mean((m.render_full(ds.intrinsics[i], ds.world_from_cam[i]).rgb.astype(np.float64)
                                   - ds.images[i]) ** 2) for i in views]))


def test_refinement_lowers_the_training_error(fused, refined):
    ds, fused_path, fused_report = fused
    out, report, _ = refined
    r = report.refine
    assert r["ran"] and r["steps"] == 12 and r["seconds"] > 0 and "no optimiser state" in r["init"]
    assert report.n_gaussians == len(load_map(str(out)).splats) == fused_report.n_gaussians  # no densification
    train = [int(i) for i in ds.train_indices()]
    before, after = _train_mse(ds, fused_path, train), _train_mse(ds, out, train)
    assert after < 0.97 * before, (before, after)
    assert r["heldout_psnr_before"] == pytest.approx(fused_report.heldout_psnr, abs=1e-9)
    assert report.heldout_psnr == pytest.approx(r["heldout_psnr_after"], abs=1e-9)
    info = json.loads(out.with_name(out.name + ".fit.json").read_text())
    assert info["representation"] == "rgbd-fusion" and info["refine"]["steps"] == 12
    assert not out.with_name(out.name + ".refine").exists()  # the fit's work files are gone


def test_refinement_never_sees_the_held_out_frames(fused, refined):
    ds, _, _ = fused
    _, report, given = refined
    assert len(given) == 1
    assert sorted(given[0].tolist()) == sorted(report.train_indices) == [i for i in range(17) if i % 8]
    assert sorted(report.refine["train_indices"]) == report.train_indices  # the fit's own record


def test_refine_off_writes_the_fused_map(fused, refined, monkeypatch, tmp_path):
    """Refinement off: the fit is not called and the map is the fused one (the refined run's 'before' PSNR)."""
    from verf.maps import gaussian_fit

    ds, fused_path, fused_report = fused
    _, report, _ = refined
    assert fused_report.refine["ran"] is False and "off" in fused_report.refine["why_not"]
    assert fused_report.heldout_psnr == pytest.approx(report.refine["heldout_psnr_before"], abs=1e-9)
    monkeypatch.setattr(gaussian_fit, "fit_gaussians", lambda *a, **k: pytest.fail("refinement ran"))
    no_time = fuse_rgbd(ds, dataclasses.replace(FAST, refine_minutes=1.0), tmp_path / "n.ply", progress=False,
                        total_minutes=0.0)  # map-fit's --minutes spent before the refinement: it is skipped
    assert no_time.refine["ran"] is False and "no time left" in no_time.refine["why_not"]
    a, b = load_map(str(fused_path)).splats, load_map(str(tmp_path / "n.ply")).splats
    assert np.array_equal(a.means, b.means) and np.array_equal(a.sh, b.sh) and np.array_equal(a.opacities, b.opacities)


def test_an_interrupt_during_the_refinement_leaves_the_fused_map(fused, monkeypatch, tmp_path):
    """Ctrl-C while refining: the fused map (minutes of work on a long run) is at OUT, with a record that says so."""
    from verf.maps import rgbd_fusion

    ds, fused_path, _ = fused

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(rgbd_fusion, "refine_splats", interrupted)
    out = tmp_path / "map.ply"
    with pytest.raises(KeyboardInterrupt):
        fuse_rgbd(ds, REFINE, out, progress=False)
    a, b = load_map(str(fused_path)).splats, load_map(str(out)).splats
    assert np.array_equal(a.means, b.means) and np.array_equal(a.sh, b.sh)
    record = json.loads(out.with_name(out.name + ".fit.json").read_text())
    assert record["refine"]["ran"] is False and "interrupted" in record["refine"]["why_not"]
    assert record["train_indices"] == [i for i in range(17) if i % 8]  # the held-out check still has its record
