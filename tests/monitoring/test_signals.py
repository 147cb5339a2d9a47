"""A monitor stopped part way, as a supervisor or a terminal stops it: SIGTERM to verf's process, or Ctrl-C to its
process group, each sent twice, ends the run within seconds, with one line and the conventional exit code, no worker
processes left running and no half-written run folder."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads worker processes from Linux's /proc")
@pytest.mark.parametrize("sig, to_group, rc, said", [
    (signal.SIGTERM, False, 143, "verf: terminated"),  # a supervisor's stop, sent twice, to verf's process
    (signal.SIGINT, True, 130, "verf: interrupted")])  # Ctrl-C pressed twice: the terminal signals the whole group
def test_a_run_stopped_part_way_ends_at_once_and_leaves_nothing(tmp_path, sig, to_group, rc, said):
    err = tmp_path / "stderr.txt"
    with err.open("w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "verf.cli", "monitor", str(tmp_path / "run"), "--scene",
                                 "room-drift", "--frames", "60", "--workers", "2"], cwd=tmp_path, stdout=f, stderr=f,
                                start_new_session=True,  # its own group: only verf's process gets the signal
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as in a terminal,
    # even when the suite itself runs in the background (where the shell starts it with SIGINT ignored)
    deadline = time.monotonic() + 240
    while "frame/s]" not in err.read_text() or "/60 [" not in err.read_text().rsplit("\r", 1)[-1] \
            or err.read_text().rsplit("\r", 1)[-1].split("|")[-1].strip().startswith("0/"):
        assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
        time.sleep(0.2)
    workers = _children(proc.pid)
    assert workers  # the pool is running
    sent = time.monotonic()
    for _ in range(2):
        os.killpg(proc.pid, sig) if to_group else os.kill(proc.pid, sig)
        time.sleep(0.2)
    assert proc.wait(timeout=60) == rc
    assert time.monotonic() - sent < 15  # the frames in flight, not the 50 still to come
    assert said in err.read_text() and "Traceback" not in err.read_text()
    time.sleep(1.0)
    assert not [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in
                (Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0])]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stderr.txt"]  # no run folder, no .run.partial-*
