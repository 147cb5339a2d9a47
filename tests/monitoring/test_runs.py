"""Recorded runs end to end: the built-in drift run (in a process pool, order kept), an image folder with
TUM files through `verf monitor`, real-time replay, and the command's input errors."""

import json

import numpy as np
import pytest

from verf.cli import main
from verf.errors import DatasetError, InvalidInputError
from verf.io import write_image
from verf.monitoring import MonitoringConfig
from verf.monitoring.drift import DriftPlan, drift_errors, make_drift_run
from verf.monitoring.recorded import image_folder_times
from verf.monitoring.runner import monitor_run, monitor_to_folder
from verf.monitoring.tum import write_tum
from verf.scenes import build_scene


@pytest.fixture(scope="module")
def tiny_scene():
    return build_scene("tiny")


def test_drift_errors_follow_the_plan():
    n = 100
    d, R, ev = drift_errors(n, DriftPlan(), np.random.default_rng(0))
    e = np.linalg.norm(d, axis=1)
    r0, r1 = ev["relocalisations"]
    assert e[: ev["drift_start"]].max() < 0.8 and e[r0 - 1] > 2.0  # small, then drifted well past epsilon
    assert e[r0] < 0.2 and e[r1] < 0.2  # relocalisations snap back (0.1 epsilon plus one wander step)
    assert np.all(e[ev["jump"]:r1] > 2.5)  # the 3 epsilon jump
    assert np.all(np.diff(e[ev["drift_start"] + 2:r0]) > -0.1)  # drift grows, with noise
    with pytest.raises(InvalidInputError):
        drift_errors(5, DriftPlan(), np.random.default_rng(0))


def test_drift_run_in_a_pool_matches_one_process(tmp_path, tiny_scene):
    run = make_drift_run("tiny-drift", seed=1, n_frames=12, scene=tiny_scene)
    pos, _ = run.true_errors()
    one = monitor_run(run, MonitoringConfig(), workers=1, progress=False)
    s = monitor_to_folder(run, MonitoringConfig(), tmp_path / "out", workers=2, progress=False, command="test")
    pool = s["results"]
    assert [r.index for r in pool] == list(range(12))
    assert [r.decision for r in pool] == [r.decision for r in one]
    for a, b in zip(pool, one):  # same frames in the same order (RANSAC may differ in the last digits)
        assert a.timestamp == b.timestamp and a.position_est == b.position_est
        for m in a.verdicts:
            assert a.verdicts[m]["confidence"] == pytest.approx(b.verdicts[m]["confidence"], abs=0.05)
    np.testing.assert_allclose([r.true_error for r in pool], pos)
    a, b = run.events["dropout"]
    assert all(r.decision == "cannot-verify" for r in pool[a:b])  # blank frames are never 'good'
    jump = run.events["jump"]
    assert pool[jump].decision == "reject"
    files = {p.name for p in (tmp_path / "out").iterdir()}
    assert files == {"frames.jsonl", "frames.csv", "summary.json", "timeline.png", "report.md"}
    summary = json.loads((tmp_path / "out" / "summary.json").read_text(),
                         parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert summary["score"]["n_bad_spans"] >= 1 and summary["machine"]["cores"] >= 1 and summary["command"] == "test"
    assert set(summary["bar"]) >= {"alert_within_3_frames_of_crossing", "dropout_reported_blind", "passed"}
    assert "The issue's bar (room-drift)" in (tmp_path / "out" / "report.md").read_text()
    assert len((tmp_path / "out" / "frames.csv").read_text().splitlines()) == 13


def test_a_frame_without_an_estimate_keeps_the_state_of_the_decided_frame_before(tiny_scene):
    """Frames 3 and 5 are 5 epsilon off, frame 4 has no estimate: the alert rises at frame 5 (2 of the last 3
    verified frames rejected), so frame 4 keeps frame 3's state (no alert), in the real-time replay as in batch."""
    from verf.monitoring.runner import replay_realtime

    run = make_drift_run("tiny-drift", seed=1, n_frames=12, scene=tiny_scene)
    run.world_from_est = [np.array(T, float) for T in run.world_from_gt]
    for i in (3, 5):
        run.world_from_est[i][:3, 3] += [5 * run.epsilon, 0.0, 0.0]
    run.world_from_est[4] = None
    run.events = {}
    batch = monitor_run(run, MonitoringConfig(), workers=1, progress=False)
    live = []
    real, _ = replay_realtime(run, MonitoringConfig(), budget_s=60.0, max_queue=12, speed=50.0, progress=False,
                              on_frame=lambda r, image: live.append((r.index, r.alert, r.blind, image is not None)))
    for results in (batch, real):
        assert [r.decision for r in results[3:6]] == ["reject", None, "reject"]
        assert [r.alert for r in results[2:6]] == [False, False, False, True]
    assert [(i, a, b) for i, a, b, _ in live] == [(r.index, r.alert, r.blind) for r in real]  # in frame order
    assert [has_photo for i, *_, has_photo in live] == [i != 4 for i in range(12)]


def test_image_folder_with_tum_files(tmp_path, tiny_scene):
    scene = tiny_scene
    rng = np.random.default_rng(2)
    folder = tmp_path / "images"
    folder.mkdir()
    n = 5
    times = 1305031102.175304 + 0.1 * np.arange(n)
    for i in range(n):
        write_image(folder / f"{times[i]:.6f}.png", scene.sensor_image(scene.views[i], rng))
    truth = scene.views[:n]
    est = truth.copy()
    est[2:4, 0, 3] += 4 * scene.epsilon  # frames 2 and 3 are 4 epsilon off
    order = [3, 0, 4, 1, 2]  # the estimate file is unsorted, and its stamps are 5 ms late
    write_tum(tmp_path / "est.txt", times[order] + 0.005, est[order])
    write_tum(tmp_path / "gt.txt", times, truth)
    (tmp_path / "K.json").write_text(json.dumps(scene.intrinsics.to_dict()))
    args = ["--images", str(folder), "--trajectory", str(tmp_path / "est.txt"), "--intrinsics", str(tmp_path / "K.json"),
            "--map", "builtin:tiny", "--epsilon", str(scene.epsilon), "--ground-truth", str(tmp_path / "gt.txt"),
            "--workers", "1"]
    rc = main(["monitor", str(tmp_path / "out"), *args])
    assert rc == 2
    frames = [json.loads(x) for x in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert [f["decision"] for f in frames] == ["accept", "accept", "reject", "reject", "accept"]
    assert [f["alert"] for f in frames] == [False, False, False, True, True]
    np.testing.assert_allclose([f["true_error_over_epsilon"] for f in frames], [0, 0, 4, 4, 0], atol=1e-6)
    score = json.loads((tmp_path / "out" / "summary.json").read_text())["score"]
    assert score["detection_delay_frames"] == [1] and score["missed_spans"] == 0 and score["false_alarms"] == 0
    # the same run replayed in real time, with a generous budget: nothing skipped
    rc = main(["monitor", str(tmp_path / "rt"), *args[:-2], "--realtime", "--budget-ms", "60000", "--max-queue", "8",
               "--speed", "20"])  # without --workers, which a real-time replay does not read
    s = json.loads((tmp_path / "rt" / "summary.json").read_text())
    assert rc == 2 and s["frames_checked"] == n and s["frames_skipped"] == 0 and s["realtime"]["max_queue_seen"] <= 8
    # too tight a tolerance: no frame pairs with an estimate, and a run in which nothing is checked is refused
    rc = main(["monitor", str(tmp_path / "tight"), *args, "--tolerance", "0.001"])
    assert rc == 1 and not (tmp_path / "tight" / "summary.json").exists()


def test_image_folder_names(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "frame_001.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="time stamp"):
        image_folder_times(tmp_path / "a")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x.png").write_bytes(b"")
    (tmp_path / "b" / "rgb.txt").write_text("# timestamp filename\n2.5 x.png\n")
    t, p = image_folder_times(tmp_path / "b")
    assert list(t) == [2.5] and p[0].name == "x.png"
    with pytest.raises(DatasetError, match="no images"):
        image_folder_times(tmp_path)
    (tmp_path / "b" / "y.png").write_bytes(b"")
    for text, match in (("2.5 x.png\nnan y.png\n", r"rgb.txt:2: the time stamp 'nan' is not a finite number"),
                        ("2.5 x.png\n2.5 y.png\n", "the images x.png and y.png share the time stamp 2.5")):
        (tmp_path / "b" / "rgb.txt").write_text(text)
        with pytest.raises(DatasetError, match=match):
            image_folder_times(tmp_path / "b")


@pytest.mark.parametrize("argv, match", [
    ([], "exactly one of"),
    (["--scene", "room-drift", "--bag", "x.bag"], "exactly one of"),
    (["--bag", "x.bag"], "--map and --epsilon"),
    (["--images", "imgs", "--map", "builtin:tiny", "--epsilon", "0.05"], "--trajectory"),
    (["--bag", "missing.mcap", "--map", "builtin:tiny", "--epsilon", "0.05"], "bag not found"),
    (["--scene", "room-drift", "--k", "4", "--n", "3"], "cannot exceed"),
    (["--images", "imgs", "--trajectory", "t.txt", "--intrinsics", "1,1,1,1,8,8", "--map", "builtin:tiny",
      "--epsilon", "0.05", "--cam-from-body", "1 2 3"], "16 numbers"),
    (["--scene", "room-drift", "--cam-from-body", "1 2 3"], "drop --cam-from-body"),
    (["--scene", "room-drift", "--realtime", "--max-queue", "0"], "--max-queue must be at least 1 frame"),
])
def test_cli_errors(tmp_path, capsys, argv, match):
    assert main(["monitor", str(tmp_path / "out"), *argv]) == 1
    assert match in capsys.readouterr().err


def test_image_folder_with_a_distorted_camera(tmp_path, tiny_scene):
    """--intrinsics with OpenCV distortion: each frame is undistorted before its check, so photos taken through the
    lens get the decisions the pinhole photos get (true pose accepted, 4 epsilon off rejected)."""
    import cv2

    scene = tiny_scene
    K = scene.intrinsics
    dist = np.array([-0.25, 0.08, 0.001, -0.001, 0.0])
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float32), np.arange(K.height, dtype=np.float32))
    at = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K.K, dist, P=K.K)
    at = at.reshape(K.height, K.width, 2)
    rng = np.random.default_rng(2)
    folder = tmp_path / "images"
    folder.mkdir()
    times = 100.0 + np.arange(3)
    for i in range(3):
        pinhole = scene.sensor_image(scene.views[i], rng)
        write_image(folder / f"{times[i]:.6f}.png",
                    cv2.remap(pinhole, at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    est = scene.views[:3].copy()
    est[1, 0, 3] += 4 * scene.epsilon
    write_tum(tmp_path / "est.txt", times, est)
    (tmp_path / "K.json").write_text(json.dumps({**K.to_dict(), **dict(zip(("k1", "k2", "p1", "p2", "k3"), dist))}))
    rc = main(["monitor", str(tmp_path / "out"), "--images", str(folder), "--trajectory", str(tmp_path / "est.txt"),
               "--intrinsics", str(tmp_path / "K.json"), "--map", "builtin:tiny", "--epsilon", str(scene.epsilon),
               "--workers", "1", "--k", "1", "--n", "1"])
    frames = [json.loads(x) for x in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert [f["decision"] for f in frames] == ["accept", "reject", "accept"] and rc == 2


def test_a_corrupt_or_odd_sized_frame_is_cannot_verify_and_the_run_goes_on(tmp_path, tiny_scene):
    """A faulty camera's file (truncated, or another size) fails its own frame, named, not the whole run, in the
    pool and in the real-time replay."""
    scene = tiny_scene
    rng = np.random.default_rng(4)
    folder = tmp_path / "images"
    folder.mkdir()
    times = 50.0 + np.arange(4)
    for i in (0, 3):
        write_image(folder / f"{times[i]:.6f}.png", scene.sensor_image(scene.views[i], rng))
    (folder / f"{times[1]:.6f}.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    write_image(folder / f"{times[2]:.6f}.png", np.zeros((40, 30, 3), np.float32))
    write_tum(tmp_path / "est.txt", times, scene.views[:4])
    (tmp_path / "K.json").write_text(json.dumps(scene.intrinsics.to_dict()))
    args = ["--images", str(folder), "--trajectory", str(tmp_path / "est.txt"), "--intrinsics", str(tmp_path / "K.json"),
            "--map", "builtin:tiny", "--epsilon", str(scene.epsilon), "--workers", "1"]
    rc = main(["monitor", str(tmp_path / "out"), *args])
    frames = [json.loads(x) for x in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert [f["decision"] for f in frames] == ["accept", "cannot-verify", "cannot-verify", "accept"]
    assert f"{times[1]:.6f}.png: cannot decode image" in frames[1]["reason"]
    assert f"{times[2]:.6f}.png" in frames[2]["reason"] and "30x40" in frames[2]["reason"]
    assert rc == 3  # two frames in a row that cannot be checked: blind
    rc = main(["monitor", str(tmp_path / "rt"), *args[:-2], "--realtime", "--budget-ms", "60000", "--max-queue", "8",
               "--speed", "20"])  # without --workers, which a real-time replay does not read
    frames = [json.loads(x) for x in (tmp_path / "rt" / "frames.jsonl").read_text().splitlines()]
    assert [f["decision"] for f in frames] == ["accept", "cannot-verify", "cannot-verify", "accept"]
    assert f"{times[1]:.6f}.png: cannot decode image" in frames[1]["reason"] and "30x40" in frames[2]["reason"]
    assert frames[2]["blind"] and rc == 3


def test_cam_from_body_file_deeply_nested_or_named_is_one_line(tmp_path, capsys):
    base = ["--images", "imgs", "--trajectory", "t.txt", "--intrinsics", "1,1,1,1,8,8", "--map", "builtin:tiny",
            "--epsilon", "0.05"]
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    assert main(["monitor", str(tmp_path / "out"), *base, "--cam-from-body", str(tmp_path / "deep.json")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("verf: error:") and "Traceback" not in err and "RecursionError" not in err
    (tmp_path / "named.json").write_text(json.dumps({"cam_from_body": [[1, 0, 0, 0]] * 3}))
    assert main(["monitor", str(tmp_path / "out"), *base, "--cam-from-body", str(tmp_path / "named.json")]) == 1
    assert "cam_from_body in" in capsys.readouterr().err
