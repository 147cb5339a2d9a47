"""`verf monitor --rerun-connect`: the run streamed live to a Rerun viewer, here Rerun's own receiver
(`rerun --port P --save FILE`, the viewer's server without its window), read back with Rerun's reader. A viewer
that is not there is refused before the run; one that goes away during it loses the live view, not the run."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

rr = pytest.importorskip("rerun")
pytest.importorskip("rerun.chunk")

from test_rerun import column, read_recording  # noqa: E402  (the same reader as the file recordings)
from verf.cli import main  # noqa: E402
from verf.errors import BackendUnavailableError, InvalidInputError  # noqa: E402
from verf.monitoring.rerun_log import check_viewer, viewer_url  # noqa: E402

RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Receiver:
    """`rerun --port P --save FILE`: a gRPC server that writes what it receives to FILE."""

    def __init__(self, path: Path):
        self.port, self.path = _free_port(), path
        self.proc = subprocess.Popen([RERUN, "--port", str(self.port), "--save", str(path)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                break
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("rerun's receiver did not start")
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def read(self) -> dict:
        self.stop()
        with warnings.catch_warnings():  # a receiver stopped by a signal may leave the file without its footer
            warnings.simplefilter("ignore")
            return read_recording(self.path)


@pytest.fixture
def receiver(tmp_path):
    if not os.path.exists(RERUN):
        pytest.skip("the rerun command line is not installed")
    r = Receiver(tmp_path / "live.rrd")
    yield r
    r.stop()


@pytest.fixture
def tiny_run(monkeypatch):
    """The tiny scene's drift run standing in for room-drift, so that a run takes seconds; frames listed in
    ``made["drop"]`` lose their estimate."""
    from verf.monitoring import drift

    real = drift.make_drift_run
    made = {"drop": []}

    def tiny_instead(name, seed=0, n_frames=None, **kw):
        run = real("tiny-drift", seed=seed, n_frames=n_frames)
        for i in made["drop"]:
            run.world_from_est[i] = None
        made["run"] = run
        return run

    monkeypatch.setattr(drift, "make_drift_run", tiny_instead)
    return made


def _exit_code_of(out: Path) -> int:
    """What monitor's exit code must be, from the run's summary."""
    s = json.loads((out / "summary.json").read_text())
    return 2 if s["alert_raised"] else 3 if s["blind_spans"] else 0


def test_viewer_addresses():
    assert viewer_url("9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert viewer_url("robot.local:9000") == "rerun+http://robot.local:9000/proxy"
    assert viewer_url("rerun+https://10.0.0.2:443/proxy") == "rerun+https://10.0.0.2:443/proxy"
    for bad in ("http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876/", "rerun+http://:9876/proxy",
                "127.0.0.1", "70000", "host:port", ""):
        with pytest.raises(InvalidInputError, match="--rerun-connect"):
            viewer_url(bad)


def test_monitor_streams_every_frame_live(tmp_path, receiver, tiny_run):
    out = tmp_path / "run"
    code = main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--workers", "1",
                 "--rerun-connect", str(receiver.port)])
    assert code == _exit_code_of(out)
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert len(records) == 12
    rec = receiver.read()
    for m in ("verf-light", "verf-pnp"):  # what the viewer got is the run log, frame for frame
        frames, vals = column(rec[f"/confidence/{m}"], "Scalars:scalars")
        assert frames == list(range(12))
        assert [v[0] for v in vals] == pytest.approx([r["verdicts"][m]["confidence"] for r in records], rel=1e-12)
    frames, vals = column(rec["/state/alert"], "Scalars:scalars")
    assert [v[0] for v in vals] == [float(r["alert"]) for r in records]
    assert column(rec["/camera/render"], "EncodedImage:blob")[0]  # batch mode: the render at the estimate too
    assert "/world/map" in rec and "/run/summary" in rec
    assert [p.name for p in tmp_path.rglob("*.rrd")] == ["live.rrd"]  # the receiver's: no file was asked for


def test_realtime_replay_is_live_with_the_photo_and_the_file_keeps_the_render(tmp_path, receiver, tiny_run):
    """Frames 0 and 6 have no estimate. Live: every frame in frame order, each with the alert and blind state
    frames.jsonl ends with (a frame without an estimate is sent once the frames before it are decided), the photo and
    no render. The --rerun file is written after the replay, with the render at each estimate."""
    tiny_run["drop"] = [0, 6]
    out = tmp_path / "run"
    rrd = tmp_path / "file.rrd"
    code = main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--realtime", "--budget-ms", "5000",
                 "--speed", "20", "--rerun", str(rrd), "--rerun-connect", f"127.0.0.1:{receiver.port}"])
    assert code == _exit_code_of(out)
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert [r["status"] for r in records].count("no-estimate") == 2
    assert (records[6]["alert"], records[6]["blind"]) == (records[5]["alert"], records[5]["blind"])  # the frame before
    assert (records[0]["alert"], records[0]["blind"]) == (False, False)
    live, file = receiver.read(), read_recording(rrd)
    for rec in (live, file):
        frames, vals = column(rec["/state/decision"], "Scalars:scalars")
        assert frames == [r["index"] for r in records if r["decision"] is not None]
        for state in ("alert", "blind"):
            frames, vals = column(rec[f"/state/{state}"], "Scalars:scalars")
            assert frames == list(range(12)) and [v[0] for v in vals] == [float(r[state]) for r in records]
    assert column(live["/camera/photo"], "EncodedImage:blob")[0] == list(range(12))
    assert "/camera/render" not in live or not column(live["/camera/render"], "EncodedImage:blob")[0]
    with_estimate = [r["index"] for r in records if r["status"] != "no-estimate"]  # checked or skipped
    assert column(file["/camera/render"], "EncodedImage:blob")[0] == with_estimate
    frames, _ = column(live["/verdict"], "TextLog:text")
    assert frames == list(range(12))  # sent in frame order


def test_no_viewer_is_refused_before_the_run(tmp_path, tiny_run, capsys):
    port = _free_port()  # nothing listens there
    with pytest.raises(BackendUnavailableError, match="no Rerun viewer is listening"):
        check_viewer(viewer_url(str(port)), timeout_s=1.0)
    out = tmp_path / "run"
    assert main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--rerun-connect", str(port)]) == 1
    err = capsys.readouterr().err
    assert "no Rerun viewer is listening" in err and "Traceback" not in err
    assert "run" not in tiny_run and not out.exists()  # refused before the run was built
    assert main(["monitor", str(out), "--scene", "room-drift", "--rerun-connect", "http://x:1/"]) == 1
    assert "--rerun-connect http://x:1/" in capsys.readouterr().err


def test_a_viewer_that_goes_away_loses_the_live_view_not_the_run(tmp_path, receiver, tiny_run, monkeypatch, capfd):
    from verf.monitoring import rerun_log

    real_frame = rerun_log.RunLog.frame
    seen = []

    def frame_then_close_viewer(self, result, *a, **kw):
        real_frame(self, result, *a, **kw)
        if self.live is not None:
            seen.append(result.index)
            if len(seen) == 3:
                receiver.stop()

    monkeypatch.setattr(rerun_log.RunLog, "frame", frame_then_close_viewer)
    out = tmp_path / "run"
    rrd = out / "run.rrd"
    code = main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--workers", "1",
                 "--rerun", str(rrd), "--rerun-connect", str(receiver.port)])
    assert code == _exit_code_of(out)
    assert seen == list(range(12))
    assert len((out / "frames.jsonl").read_text().splitlines()) == 12
    frames, _ = column(read_recording(rrd)["/state/alert"], "Scalars:scalars")
    assert frames == list(range(12))  # the file has every frame
    err = capfd.readouterr().err  # said by the live view's own process
    assert f"the live view at rerun+http://127.0.0.1:{receiver.port}/proxy was lost" in err
    assert "Traceback" not in err


def test_a_viewer_that_stops_answering_cannot_hang_the_run(tmp_path, tiny_run, monkeypatch, capsys):
    """Something on the port accepts the connection and never answers: the Rerun SDK would wait without end to flush
    to it. The live view's process is stopped after LIVE_CLOSE_S, and the run ends with its folder and file."""
    import threading

    from verf.monitoring import rerun_log

    monkeypatch.setattr(rerun_log, "LIVE_CLOSE_S", 2.0)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held = []
    threading.Thread(target=lambda: [held.append(server.accept()) for _ in range(8)], daemon=True).start()
    out = tmp_path / "run"
    t0 = time.monotonic()
    try:
        code = main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--workers", "1",
                     "--rerun", str(out / "run.rrd"), "--rerun-connect", str(server.getsockname()[1])])
    finally:
        server.close()
    assert code == _exit_code_of(out)
    assert time.monotonic() - t0 < 60
    assert len((out / "frames.jsonl").read_text().splitlines()) == 12
    assert column(read_recording(out / "run.rrd")["/state/alert"], "Scalars:scalars")[0] == list(range(12))
    err = capsys.readouterr().err
    assert "did not finish sending within 2 s of the run's end (the viewer stopped answering) and was stopped" in err


def test_a_node_streams_its_results_as_docs_usage_shows(receiver, tiny_scene):
    """docs/usage.md's ROS 2 node: a RealtimeMonitor's results, logged live with RerunLog(None, ..., live=...)."""
    import numpy as np

    from verf import TrajectoryMonitor
    from verf.monitoring import RealtimeMonitor
    from verf.monitoring.rerun_log import RerunLog

    s = tiny_scene
    rt = RealtimeMonitor(TrajectoryMonitor(s.map, s.intrinsics, epsilon=s.epsilon), budget_s=30.0, max_queue=4)
    rng = np.random.default_rng(0)
    for i in range(3):
        rt.submit(float(i), s.sensor_image(s.views[i], rng), s.views[i])
    results = rt.close()
    log = RerunLog(None, s.intrinsics, s.epsilon, name="verf node", live=viewer_url(str(receiver.port)))
    for r in results:
        log.frame(r)
    log.close()
    rec = receiver.read()
    frames, vals = column(rec["/state/decision"], "Scalars:scalars")
    assert frames == [r.index for r in results] == [0, 1, 2]
    assert [v[0] for v in vals] == [{"accept": 1.0, "reject": 0.0, "cannot-verify": -1.0}[r.decision] for r in results]


def test_check_sends_its_recording_live(tmp_path, receiver, capsys):
    """`verf check --rerun-connect`: the one frame's verdicts reach the viewer; no file is written."""
    main(["scene-export", "tiny", str(tmp_path / "ex"), "--n-images", "1"])
    ex = tmp_path / "ex"
    capsys.readouterr()
    args = ["check", str(ex / "sensor_0.png"), str(ex / "pose_near_0.json"), str(ex / "intrinsics.json"), "0.05",
            str(ex / "map.npz"), "--json"]
    code = main([*args, "--rerun-connect", str(receiver.port)])
    verdicts = json.loads(capsys.readouterr().out)
    safe = verdicts[-1]  # verf-fused-safe decides
    assert safe["method"] == "verf-fused-safe" and code == (0 if safe["accepted"] else 2 if safe["verified"] else 3)
    rec = receiver.read()
    for v in verdicts:
        frames, vals = column(rec[f"/confidence/{v['method']}"], "Scalars:scalars")
        assert frames == [0] and vals[0][0] == pytest.approx(v["confidence"], rel=1e-12)
    assert [p.name for p in tmp_path.rglob("*.rrd")] == ["live.rrd"]
    assert main([*args, "--rerun-connect", str(_free_port())]) == 1  # nothing there: refused before the check
    assert "no Rerun viewer is listening" in capsys.readouterr().err


def test_a_frame_the_live_view_cannot_take_is_dropped_whole():
    """When the relay's queue is full, a frame's batch (its time and its data) is dropped together, never split, so
    nothing reaches the viewer at another frame's time."""
    import queue

    from verf.monitoring.rerun_log import _LiveRelay

    relay = _LiveRelay.__new__(_LiveRelay)  # the queue logic alone, without a process
    relay.calls, relay.batch, relay.dropped, relay.closed = queue.Queue(maxsize=1), [], 0, False
    relay.send("time", "frame", {"sequence": 0})
    relay.send("log", "state/alert", 0.0, False)
    relay.end_batch()
    relay.send("time", "frame", {"sequence": 1})
    relay.send("log", "state/alert", 1.0, False)
    relay.end_batch()  # the queue is full: frame 1 goes whole
    assert relay.dropped == 1 and relay.batch == []
    assert relay.calls.get_nowait() == [("time", "frame", {"sequence": 0}), ("log", "state/alert", 0.0, False)]


def test_the_live_views_process_ends_with_a_killed_run(tmp_path, receiver):
    """A run killed outright (SIGKILL: nothing of it runs again) leaves no live-view process behind."""
    script = tmp_path / "killed.py"
    script.write_text(
        "import os, signal, sys\n"
        "from verf.camera import Intrinsics\n"
        "from verf.monitoring.rerun_log import RerunLog, viewer_url\n"
        "if __name__ == '__main__':\n"
        f"    log = RerunLog(None, Intrinsics(100, 100, 31.5, 23.5, 64, 48), 0.05, live=viewer_url('{receiver.port}'))\n"
        "    log._relay.ready.wait(60)\n"
        "    print(log._relay.proc.pid, flush=True)\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == -signal.SIGKILL
    relay = int(done.stdout.split()[0])
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            os.kill(relay, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.kill(relay, signal.SIGKILL)
        pytest.fail("the live view's process outlived the killed run")
