"""In-memory frames (a dataset's undistorted photos, a bag's decoded images) reach the worker processes of
`verf monitor` and `verf evaluate` as one shared, read-only file, not as a copy in each worker; the verdicts are
the same as with one process."""

import gc
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from verf.cli import main
from verf.datasets import shared_frames
from verf.datasets.shared_frames import ArrayImages, frames_by_copy
from verf.monitoring.tum import read_tum, write_tum
from verf.scenes import build_scene
from verf.scenes.export import export_tum_rgbd


def _frames(n=20, dtype=np.float32):
    rng = np.random.default_rng(0)
    if dtype == np.uint8:
        return [rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for _ in range(n)]
    return [rng.random((60, 80, 3), dtype=np.float32) for _ in range(n)]


@pytest.fixture(autouse=True)
def own_temp_folder(tmp_path, monkeypatch):
    """The shared files go to this test's folder, so that other runs on the machine cannot disturb the counts."""
    import tempfile

    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


@pytest.fixture
def written(monkeypatch):
    """The frame counts of every shared file written (a spy on the real writer): a run that shares writes once."""
    counts = []
    real_write = shared_frames._write_frames

    def counted(images):
        counts.append(len(images))
        return real_write(images)

    monkeypatch.setattr(shared_frames, "_write_frames", counted)
    return counts


@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
def test_pickled_frames_are_a_file_the_workers_map(dtype):
    frames = _frames(dtype=dtype)
    images = ArrayImages(frames)
    blob = pickle.dumps(images)
    assert len(blob) < 5_000 < sum(f.nbytes for f in frames)  # the file's name and layout, not the frames
    path = images._shared[0]
    assert pickle.dumps(images) == blob  # written once, whatever the number of workers
    worker = pickle.loads(blob)
    assert len(worker) == len(frames)
    for i in (0, 7, 19):
        got = worker.load(i)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, images.load(i))
        got[:] = 0  # the caller's copy: the shared frame is not changed
        assert np.array_equal(worker.load(i), images.load(i))
    del images, worker
    gc.collect()
    assert not os.path.exists(path)  # removed with the object that wrote it


def test_a_file_that_cannot_be_written_falls_back_to_copies(monkeypatch, capsys):
    import shutil
    import tempfile

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    frames = _frames(5)
    monkeypatch.setattr(tempfile, "mkstemp", full_disk)
    worker = pickle.loads(pickle.dumps(ArrayImages(frames)))
    assert "could not be written for the worker processes to share" in capsys.readouterr().err
    np.testing.assert_array_equal(worker.load(3), frames[3])
    monkeypatch.undo()
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    worker = pickle.loads(pickle.dumps(ArrayImages(frames)))  # not tried: too little room for 5 frames
    err = capsys.readouterr().err
    assert "could not be written for the worker processes to share" in err and "GB free in" in err
    np.testing.assert_array_equal(worker.load(4), frames[4])


def test_mixed_and_empty_frames_and_a_worker_pickled_again(own_temp_folder):
    frames = [np.zeros((3, 5, 3), np.uint8), np.ones((7, 9, 3), np.float32), np.zeros((0, 4, 3), np.float32),
              np.full((2, 2, 3), 0.5, np.float32)]
    images = ArrayImages(frames)
    worker = pickle.loads(pickle.dumps(images))
    assert all(im.flags.aligned for im in worker.images)  # float32 after 45 bytes of uint8: padded
    for i in range(len(frames)):
        np.testing.assert_array_equal(worker.load(i), images.load(i))
    again = pickle.loads(pickle.dumps(worker))  # the same file, not a second one
    np.testing.assert_array_equal(again.load(3), frames[3])
    assert len(list(own_temp_folder.glob("verf-frames-*"))) == 1
    parent = ArrayImages([np.zeros((0, 4, 3), np.float32)])  # the file lives as long as the object that wrote it
    assert pickle.loads(pickle.dumps(parent)).load(0).shape == (0, 4, 3)


def test_a_file_left_by_a_killed_run_is_removed_by_the_next(own_temp_folder):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = own_temp_folder / f"verf-frames-{shared_frames._host()}-{int(dead.stdout)}-abc.bin"
    orphan.write_bytes(b"x" * 100)
    mine = own_temp_folder / f"verf-frames-{shared_frames._host()}-{os.getpid()}-def.bin"  # this process is alive: kept
    mine.write_bytes(b"x")
    pickle.dumps(ArrayImages(_frames(2)))
    assert not orphan.exists() and mine.exists()


def test_two_workers_decide_as_one(tmp_path, written):
    import tempfile

    room = build_scene("room")
    tum = export_tum_rgbd(room, tmp_path / "tum", n_frames=8, seed=0)
    gt = read_tum(tum / "groundtruth.txt")
    est = np.array(gt.world_from_cam, float)
    est[[2, 5], 0, 3] += 3 * room.epsilon
    write_tum(tmp_path / "est.tum", gt.timestamps, est)
    argv = ["--dataset", str(tum), "--trajectory", str(tmp_path / "est.tum"), "--map", str(tum / "map.npz"),
            "--epsilon", str(room.epsilon)]
    runs = {}
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        assert main(["monitor", str(out), *argv, "--workers", str(w)]) in (0, 2, 3)
        runs[w] = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    keys = ("index", "decision", "alert", "blind")
    assert [[f[k] for k in keys] for f in runs[1]] == [[f[k] for k in keys] for f in runs[2]]
    for a, b in zip(runs[1], runs[2]):
        for m in a["verdicts"]:
            assert a["verdicts"][m]["confidence"] == pytest.approx(b["verdicts"][m]["confidence"], abs=1e-9)
    assert runs[1][2]["decision"] != "accept" and runs[1][0]["decision"] == "accept"
    assert written == [8]  # the two-worker run wrote its 8 frames once; the one-process run, never
    gc.collect()
    assert not list(Path(tempfile.gettempdir()).glob("verf-frames-*"))  # and removed them


def test_evaluate_workers_share_the_photos_and_decide_as_one(tmp_path, written):
    """`verf evaluate --dataset` with two workers: the photos are written once for the pool, and every test's
    verdict is the one a single process gives."""
    import tempfile

    run = tmp_path / "run"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    tables = {}
    for w in (1, 2):
        out = tmp_path / f"e{w}"
        assert main(["evaluate", str(out), "--dataset", str(run), "--map", str(run / "map.npz"), "--n-tests", "4",
                     "--variants", "translation", "--methods", "verf-light", "verf-pnp", "--workers", str(w)]) == 0
        rows = json.loads((out / "results.json").read_text())["variants"]["translation"]["rows"]
        tables[w] = [(r["test"], [(r[f"{m}.verified"], r[f"{m}.confidence"]) for m in ("verf-light", "verf-pnp")])
                     for r in rows]
    assert len(tables[1]) == 4 and tables[1] == tables[2]
    assert written == [12]  # the exported run's 12 frames, once, for the two-worker run only
    gc.collect()
    assert not list(Path(tempfile.gettempdir()).glob("verf-frames-*"))


def test_frames_go_by_copy_to_workers_that_may_be_elsewhere(own_temp_folder):
    """A Ray cluster's actors may run on other machines, which cannot map this one's file (verf.evaluation.runner)."""
    frames = _frames(3)
    with frames_by_copy():
        state = ArrayImages(frames).__getstate__()
    assert "images" in state and not list(own_temp_folder.glob("verf-frames-*"))
    images = ArrayImages(frames)  # the file lives as long as the object that wrote it
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(images)).load(2), frames[2])
    assert len(list(own_temp_folder.glob("verf-frames-*"))) == 1  # outside it, shared again
