"""A TUM RGB-D benchmark sequence as downloaded has no intrinsics.json: verf refuses it before loading, naming the
file to write and, for a sequence named after its Kinect setup, the calibration the benchmark publishes."""

import json

import numpy as np
import pytest

from verf.cli import main
from verf.datasets.tum_calibration import TUM_RGBD_INTRINSICS, benchmark_setup, published_intrinsics
from verf.datasets.tum_rgbd import read_intrinsics


@pytest.mark.parametrize("name, setup", [
    ("rgbd_dataset_freiburg1_desk", "freiburg1"), ("rgbd_dataset_freiburg2_pioneer_slam", "freiburg2"),
    ("rgbd_dataset_freiburg3_long_office_household", "freiburg3"), ("fr3_office", "freiburg3"),
    ("my_run", None), ("freiburg12_other", None), ("fr4_office", None)])
def test_the_setup_is_read_from_the_sequence_name(tmp_path, name, setup):
    assert benchmark_setup(tmp_path / name) == setup
    assert (published_intrinsics(tmp_path / name) is None) == (setup is None)


def test_each_published_calibration_is_a_file_the_tum_reader_takes(tmp_path):
    for setup, cam in TUM_RGBD_INTRINSICS.items():
        (tmp_path / f"{setup}.json").write_text(json.dumps(cam))
        K, dist, scale = read_intrinsics(tmp_path / f"{setup}.json")
        assert (K.width, K.height) == (640, 480) and 510 < K.fx < 540 and scale is None
        np.testing.assert_array_equal(dist, [cam[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    assert not TUM_RGBD_INTRINSICS["freiburg3"]["k1"]  # published undistorted
    assert TUM_RGBD_INTRINSICS["freiburg1"]["k3"] == pytest.approx(1.163314)


def test_a_sequence_without_its_camera_is_refused_with_the_file_to_write(tmp_path, capsys):
    exported = tmp_path / "export"
    assert main(["scene-export", "tiny", str(exported), "--format", "tum-rgbd", "--frames", "3"]) == 0
    capsys.readouterr()
    for name in ("rgbd_dataset_freiburg2_desk", "my_run"):
        run = tmp_path / name
        exported.rename(run)
        (run / "intrinsics.json").rename(tmp_path / "K.json")
        assert main(["map-check", str(run / "map.npz"), str(run)]) == 1
        err = capsys.readouterr().err
        assert f"write {run / 'intrinsics.json'}" in err and "--data.intrinsics FILE" in err
        assert ('"fx": 520.90862' in err) == (name != "my_run")
        assert not (run / "map").exists()  # refused before any work
        assert main(["map-check", str(run / "map.npz"), str(run), "--data.intrinsics", str(tmp_path / "K.json"),
                     "--out", str(tmp_path / f"{name}-check")]) == 0
        capsys.readouterr()
        (tmp_path / "K.json").rename(run / "intrinsics.json")
        exported = run
    assert main(["monitor", str(tmp_path / "m"), "--dataset", str(exported), "--trajectory", str(tmp_path / "x.txt"),
                 "--map", str(exported / "map.npz"), "--epsilon", "0.05"]) == 1  # has its camera again: on to the
    assert "x.txt" in capsys.readouterr().err                                  # next problem, the trajectory


def test_a_run_too_long_for_the_free_memory_is_refused_with_the_stride_that_fits(tmp_path, capsys, monkeypatch):
    """The frames of the exported tiny run (12 at 252x189, 0.76 MB each as float32 colour and depth) against a
    machine with 5 MB free: refused before loading, with the stride that leaves them 40 % of it; that stride runs."""
    from verf.datasets import tum_rgbd

    run = tmp_path / "run"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    capsys.readouterr()
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: 5_000_000)
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1"]) == 1
    err = capsys.readouterr().err
    assert "holds 12 frames, about 9 MB" in err and "has 5 MB free: give --data.stride 6 (2 frames, 2 MB)" in err
    assert not (run / "map").exists()
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1", "--data.stride", "6"]) == 0
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: None)  # unknown: not refused
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1", "--out", str(tmp_path / "c")]) == 0


def test_the_memory_check_counts_one_copy_for_a_pool_and_a_frame_too_large_for_any_stride(tmp_path, capsys,
                                                                                          monkeypatch):
    """A pool's workers share one copy of the frames (verf.datasets.shared_frames), so the check counts it once,
    with any --workers: 12 frames (9 MB) do not fit a 10 MB machine and are refused with the stride that fits, with
    one worker or two, in evaluate and in monitor; on a 15 MB machine two of monitor's workers go on (to the missing
    trajectory). A machine with 0.9 MB free cannot hold one frame, whatever the stride."""
    from verf.datasets import tum_rgbd

    run = tmp_path / "run"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    capsys.readouterr()
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: 10_000_000)
    argv = ["monitor", str(tmp_path / "m"), "--dataset", str(run), "--trajectory", str(tmp_path / "est.txt"),
            "--map", str(run / "map.npz"), "--epsilon", "0.05"]
    for cmd in (["evaluate", str(tmp_path / "e"), "--dataset", str(run), "--map", str(run / "map.npz")], argv):
        for workers in ("1", "2"):
            assert main([*cmd, "--workers", workers]) == 1
            err = capsys.readouterr().err
            assert "about 9 MB as verf holds them (float32 colour and depth)" in err, err
            assert "give --data.stride 3 (4 frames, 3 MB)" in err and "worker" not in err
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: 15_000_000)
    assert main([*argv, "--workers", "2"]) == 1  # shared: the frames fit; on to the missing trajectory
    err = capsys.readouterr().err
    assert "est.txt" in err and "worker processes" not in err
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: 900_000)
    assert main(["map-check", str(run / "map.npz"), str(run), "--data.stride", "12"]) == 1
    assert "not even one frame fits" in capsys.readouterr().err


@pytest.mark.parametrize("extra, said", [({"skew": 0.4}, "skew 0.4: verf's pinhole has no skew"),
                                         ({"k4": 0.01}, "k4 not read"),
                                         ({"distortion_model": "equidistant"}, "distortion_model: 'equidistant' not read")])
def test_a_tum_camera_with_skew_or_another_lens_is_refused_as_intrinsics_is(tmp_path, capsys, extra, said):
    """The folder's intrinsics.json (or --data.intrinsics) gets the checks `verf check --intrinsics` makes, in every
    command that reads the folder, before its frames load."""
    run = tmp_path / "run"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    capsys.readouterr()
    camera = json.loads((run / "intrinsics.json").read_text())
    (run / "intrinsics.json").write_text(json.dumps({**camera, **extra}))
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1"]) == 1
    err = capsys.readouterr().err
    assert said in err and str(run / "intrinsics.json") in err and "Traceback" not in err
    other = tmp_path / "K.json"
    other.write_text(json.dumps({**camera, **extra}))
    (run / "intrinsics.json").write_text(json.dumps(camera))
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1", "--data.intrinsics", str(other)]) == 1
    assert said in capsys.readouterr().err
    assert main(["map-check", str(run / "map.npz"), str(run), "--max-views", "1"]) == 0  # the clean file is read


def test_the_reader_itself_refuses_what_the_commands_refuse(tmp_path, monkeypatch):
    """A library user who calls the TUM reader gets the same refusals as the commands: the missing camera with the
    file to write, a camera with skew, and a run too long for the free memory with the stride that fits."""
    from verf.datasets import tum_rgbd
    from verf.datasets.options import DatasetOptions, read_dataset
    from verf.errors import DatasetError

    run = tmp_path / "rgbd_dataset_freiburg1_desk"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    camera = json.loads((run / "intrinsics.json").read_text())
    (run / "intrinsics.json").write_text(json.dumps({**camera, "skew": 0.4}))
    with pytest.raises(DatasetError, match="skew 0.4: verf's pinhole has no skew"):
        tum_rgbd.load_tum_rgbd(run)
    (run / "intrinsics.json").unlink()
    with pytest.raises(DatasetError, match="without its camera: write .*intrinsics.json.*freiburg1.s colour camera"):
        read_dataset(run)
    (run / "intrinsics.json").write_text(json.dumps(camera))
    monkeypatch.setattr(tum_rgbd, "free_memory_bytes", lambda: 10_000_000)
    with pytest.raises(DatasetError, match="give --data.stride 3"):
        tum_rgbd.load_tum_rgbd(run)
    assert len(read_dataset(run, DatasetOptions(stride=3))) == 4
