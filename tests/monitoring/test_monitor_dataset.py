"""`verf monitor --dataset FOLDER --trajectory est.tum`: a TUM RGB-D folder (with a lens) and a COLMAP model of the
built-in room, read by verf's dataset readers; the truth is the dataset's, the estimate is associated by time
(TUM) or by frame index (COLMAP)."""

import json

import numpy as np
import pytest

from verf.cli import main
from verf.datasets import load_dataset
from verf.errors import DatasetError, InvalidInputError
from verf.io import read_image
from verf.monitoring.cli import monitor
from verf.monitoring.recorded import dataset_run
from verf.monitoring.tum import read_tum, write_tum
from verf.scenes import build_scene
from verf.scenes.export import TUM_FR1_DISTORTION, export_colmap, export_tum_rgbd

N_EXPORT = 8


@pytest.fixture(scope="module")
def room():
    return build_scene("room")


@pytest.fixture(scope="module")
def tum(room, tmp_path_factory):
    return export_tum_rgbd(room, tmp_path_factory.mktemp("tum") / "tum", n_frames=N_EXPORT, seed=0,
                           distortion=TUM_FR1_DISTORTION)


@pytest.fixture(scope="module")
def colmap(room, tmp_path_factory):
    return export_colmap(room, tmp_path_factory.mktemp("colmap") / "colmap", n_images=N_EXPORT, seed=0)


def _moved(poses, frames, d):
    est = np.array(poses, float)
    for i in frames:
        est[i, :3, 3] += d
    return est


def _frames(out):
    return [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]


def test_tum_folder_associated_by_time(tmp_path, room, tum):
    eps = room.epsilon
    gt = read_tum(tum / "groundtruth.txt")  # stamped 1.5 ms after each colour frame
    est = _moved(gt.world_from_cam, [1, 3], [3 * eps, 0, 0])
    keep = [i for i in range(N_EXPORT) if i != 4]  # frame 4 has no estimate
    order = keep[::-1]  # an unsorted file, its stamps 5 ms after the truth's
    write_tum(tmp_path / "est.tum", gt.timestamps[order] + 0.005, est[order])
    out = tmp_path / "out"
    rc = main(["monitor", str(out), "--dataset", str(tum), "--trajectory", str(tmp_path / "est.tum"),
               "--map", str(tum / "map.npz"), "--epsilon", str(eps), "--frames", "6", "--workers", "1"])
    assert rc in (0, 2)
    frames = _frames(out)
    assert len(frames) == 6 and [f["index"] for f in frames] == list(range(6))
    rgb_t = [float(x.split()[0]) for x in (tum / "rgb.txt").read_text().splitlines() if not x.startswith("#")]
    np.testing.assert_allclose([f["timestamp"] for f in frames], rgb_t[:6])  # the frames' times are rgb.txt's
    err = [f["true_error_over_epsilon"] for f in frames]
    np.testing.assert_allclose([err[i] for i in (0, 1, 2, 3, 5)], [0, 3, 0, 3, 0], atol=1e-6)  # truth: the dataset's
    assert err[4] is None or np.isnan(err[4])
    assert frames[4]["status"] == "no-estimate" and "no estimate within" in frames[4]["reason"]
    assert frames[1]["decision"] != "accept" and frames[3]["decision"] != "accept"
    assert all(frames[i]["decision"] == "accept" for i in (0, 2, 5))
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 6 and s["frames_without_estimate"] == 1
    cam = json.loads((tum / "intrinsics.json").read_text())
    assert all(s["intrinsics"][k] == pytest.approx(cam[k]) for k in ("fx", "fy", "cx", "cy", "width", "height"))
    assert any("dataset's own poses" in n for n in s["notes"])


def test_colmap_model_timed_by_frame_index(tmp_path, room, colmap):
    eps = room.epsilon
    ds = load_dataset(colmap)
    est = _moved(ds.world_from_cam, [2], [0, 0, 3 * eps])
    write_tum(tmp_path / "est.tum", np.arange(N_EXPORT, dtype=float), est)  # first column: the frame index
    out = tmp_path / "out"
    rc = main(["monitor", str(out), "--dataset", str(colmap), "--trajectory", str(tmp_path / "est.tum"),
               "--map", str(colmap / "map.npz"), "--epsilon", str(eps), "--frames", "4", "--workers", "1"])
    assert rc in (0, 2)
    frames = _frames(out)
    assert len(frames) == 4 and [f["timestamp"] for f in frames] == [0.0, 1.0, 2.0, 3.0]
    np.testing.assert_allclose([f["true_error_over_epsilon"] for f in frames], [0, 0, 3, 0], atol=1e-6)
    assert frames[2]["decision"] != "accept"
    assert [frames[i]["decision"] for i in (0, 1, 3)] == ["accept"] * 3
    notes = json.loads((out / "summary.json").read_text())["notes"]
    assert any("frame index" in n for n in notes)


def test_dataset_run_images_are_the_readers_undistorted_ones(tmp_path, room, tum):
    ds = load_dataset(tum)
    gt = read_tum(tum / "groundtruth.txt")
    write_tum(tmp_path / "est.tum", gt.timestamps, gt.world_from_cam)
    run = dataset_run(tum, tmp_path / "est.tum", room.epsilon, str(tum / "map.npz"), 0.02)
    assert len(run) == N_EXPORT and run.intrinsics == ds.intrinsics[0]
    raw = read_image(tum / "rgb" / f"{ds.timestamps[0]:.6f}.png")
    for i in (0, 5):
        np.testing.assert_array_equal(run.images.load(i), ds.images[i])
    assert np.abs(run.images.load(0) - raw).mean() > 0.01  # the lens was removed: not the file as written
    np.testing.assert_array_equal(run.timestamps, ds.timestamps)
    assert all(np.array_equal(a, b) for a, b in zip(run.world_from_gt, ds.world_from_cam))
    # --ground-truth replaces the dataset's poses as the truth
    write_tum(tmp_path / "gt.tum", gt.timestamps, _moved(gt.world_from_cam, range(N_EXPORT), [room.epsilon, 0, 0]))
    run = dataset_run(tum, tmp_path / "est.tum", room.epsilon, str(tum / "map.npz"), 0.02,
                      ground_truth=tmp_path / "gt.tum", frames=3)
    pos, _ = run.true_errors()
    assert len(run) == 3
    np.testing.assert_allclose(pos, room.epsilon, rtol=1e-9)


@pytest.mark.parametrize("extra, match", [
    (["--images", "imgs"], r"--dataset cannot be combined with --images"),
    (["--scene", "room-drift"], r"--dataset cannot be combined with --scene"),
    (["--bag", "x.mcap"], r"--dataset cannot be combined with --bag"),
    (["--intrinsics", "1,1,0,0,4,4"], r"drop --intrinsics"),
    ([], r"--dataset needs --trajectory"),
])
def test_bad_combinations(tmp_path, capsys, extra, match):
    argv = ["--dataset", str(tmp_path), "--map", "builtin:tiny", "--epsilon", "0.05", *extra]
    assert main(["monitor", str(tmp_path / "out"), *argv]) == 1
    assert match.replace("\\", "") in capsys.readouterr().err


def test_dataset_with_images_is_a_typed_error(tmp_path):
    with pytest.raises(InvalidInputError, match="--dataset.*--images"):
        monitor(tmp_path / "out", dataset=tmp_path, images=tmp_path, trajectory=tmp_path / "est.tum",
                map="builtin:tiny", epsilon=0.05)


def test_dataset_without_frames(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "rgb.txt").write_text("# timestamp filename\n")
    (folder / "depth.txt").write_text("# timestamp filename\n")
    (folder / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n")
    (folder / "intrinsics.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 8, "cy": 8, "width": 16,
                                                        "height": 16}))
    (tmp_path / "est.tum").write_text("0 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="lists no colour images"):
        dataset_run(folder, tmp_path / "est.tum", 0.05, "builtin:tiny", 0.02)
    with pytest.raises(DatasetError, match="cannot tell the dataset format"):
        dataset_run(tmp_path, tmp_path / "est.tum", 0.05, "builtin:tiny", 0.02)


@pytest.mark.parametrize("map_spec, match", [
    ("missing.ply", "map file not found"),
    ("notes.txt", "unknown map format"),
    ("builtin:nowhere", "no built-in scene 'nowhere'"),
])
def test_a_map_that_names_nothing_is_refused_before_the_run_is_read(tmp_path, capsys, map_spec, match):
    (tmp_path / "notes.txt").write_text("not a map")
    spec = map_spec if map_spec.startswith("builtin:") else str(tmp_path / map_spec)
    # the dataset folder does not exist either: the map is checked first, before a read that can take minutes
    argv = ["--dataset", str(tmp_path / "no-such-run"), "--trajectory", str(tmp_path / "est.tum"), "--map", spec,
            "--epsilon", "0.05"]
    assert main(["monitor", str(tmp_path / "out"), *argv]) == 1
    assert match in capsys.readouterr().err


def test_a_map_file_that_cannot_be_loaded_is_a_typed_error_from_the_workers(tmp_path, room, tum):
    """A .ply that is not a splat file passes the early check (its suffix is a map's); the workers' load fails. The
    caller gets that MapLoadError, not a broken process pool."""
    from verf.errors import MapLoadError

    gt = read_tum(tum / "groundtruth.txt")
    write_tum(tmp_path / "est.tum", gt.timestamps, gt.world_from_cam)
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(MapLoadError, match="broken.ply"):
        monitor(tmp_path / "out", dataset=tum, trajectory=tmp_path / "est.tum", map=str(tmp_path / "broken.ply"),
                epsilon=room.epsilon, workers=2)


def test_a_trajectory_that_matches_no_image_is_refused_not_a_clean_run(tmp_path, capsys, room, tum):
    """Time stamps in nanoseconds, or relative to the start: no image pairs with any estimate. A run in which nothing
    is checked must not print "no alert" and exit 0."""
    gt = read_tum(tum / "groundtruth.txt")
    for name, stamps in (("nanoseconds", gt.timestamps * 1e9), ("relative", gt.timestamps - gt.timestamps[0])):
        write_tum(tmp_path / f"{name}.tum", stamps, gt.world_from_cam)
        argv = ["--dataset", str(tum), "--trajectory", str(tmp_path / f"{name}.tum"), "--map", str(tum / "map.npz"),
                "--epsilon", str(room.epsilon), "--workers", "1"]
        assert main(["monitor", str(tmp_path / name), *argv]) == 1
        err = capsys.readouterr().err
        assert "--trajectory: no image has an estimate within --tolerance" in err and "the images span" in err
    write_tum(tmp_path / "est.tum", gt.timestamps, gt.world_from_cam)
    write_tum(tmp_path / "gt.tum", gt.timestamps + 100.0, gt.world_from_cam)
    with pytest.raises(InvalidInputError, match="--ground-truth: no image has a ground-truth pose"):
        dataset_run(tum, tmp_path / "est.tum", room.epsilon, str(tum / "map.npz"), 0.02, ground_truth=tmp_path / "gt.tum")


def test_a_run_that_went_blind_exits_3(tmp_path, room, tum):
    """Quaternions written w first (a common slip): every frame's rotation is far off and cannot be verified. No
    alert is raised, but the run was not monitored: exit 3, not 0."""
    gt = read_tum(tum / "groundtruth.txt")
    lines = [x for x in (tum / "groundtruth.txt").read_text().splitlines() if x and not x.startswith("#")]
    swapped = []
    for x in lines:
        t, *xyz, qx, qy, qz, qw = x.split()
        swapped.append(" ".join([t, *xyz, qw, qx, qy, qz]))
    (tmp_path / "wxyz.tum").write_text("\n".join(swapped) + "\n")
    rc = main(["monitor", str(tmp_path / "out"), "--dataset", str(tum), "--trajectory", str(tmp_path / "wxyz.tum"),
               "--map", str(tum / "map.npz"), "--epsilon", str(room.epsilon), "--workers", "1"])
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["blind_spans"] and not summary["alert_raised"] and rc == 3
    assert len(gt) == N_EXPORT


def test_estimate_gaps_reported_and_with_a_bound_not_fully_monitored(tmp_path, room, tum, capsys):
    """Frames 3 and 4 have no estimate: summary.json and report.md give the gap and how long the estimator was
    silent (frame 2's time to frame 5's). It changes the exit code only with --max-estimate-gap under that time."""
    gt = read_tum(tum / "groundtruth.txt")
    keep = [i for i in range(N_EXPORT) if i not in (3, 4)]
    write_tum(tmp_path / "est.tum", gt.timestamps[keep], np.asarray(gt.world_from_cam)[keep])
    rgb_t = [float(x.split()[0]) for x in (tum / "rgb.txt").read_text().splitlines() if not x.startswith("#")]
    silent = rgb_t[5] - rgb_t[2]
    argv = ["--dataset", str(tum), "--trajectory", str(tmp_path / "est.tum"), "--map", str(tum / "map.npz"),
            "--epsilon", str(room.epsilon), "--workers", "1"]
    assert main(["monitor", str(tmp_path / "a"), *argv]) == 0  # every frame with an estimate accepted
    out = capsys.readouterr().out
    assert f"no estimate in 1 stretch of frames; the longest {silent:.2f} s (frames 3-4)" in out
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert [(g["first_frame"], g["last_frame"], g["frames"]) for g in s["estimate_gaps"]] == [(3, 4, 2)]
    assert s["estimate_gaps"][0]["silent_s"] == pytest.approx(silent) == s["longest_estimate_gap_s"]
    assert "| 3-4 | 2 |" in (tmp_path / "a" / "report.md").read_text()
    assert main(["monitor", str(tmp_path / "b"), *argv, "--max-estimate-gap", f"{2 * silent:g}"]) == 0
    capsys.readouterr()
    assert main(["monitor", str(tmp_path / "c"), *argv, "--max-estimate-gap", f"{silent / 2:g}"]) == 3
    assert "NO ESTIMATE in 1 stretch" in capsys.readouterr().out
    for bad in ("0", "-1", "nan"):
        assert main(["monitor", str(tmp_path / "d"), *argv, "--max-estimate-gap", bad]) == 1
        assert "--max-estimate-gap must be a positive number of seconds" in capsys.readouterr().err
