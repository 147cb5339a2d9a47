"""A monitor stopped part way, as a supervisor or `timeout` stops it: SIGTERM or SIGINT to verf's own process ends
the run within seconds, with one line and the conventional exit code, no worker processes left running and no
half-written run folder."""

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
@pytest.mark.parametrize("sig, rc, said", [(signal.SIGTERM, 143, "verf: terminated"),
                                           (signal.SIGINT, 130, "verf: interrupted")])
def test_a_run_stopped_part_way_ends_at_once_and_leaves_nothing(tmp_path, sig, rc, said):
    err = tmp_path / "stderr.txt"
    with err.open("w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "verf.cli", "monitor", str(tmp_path / "run"), "--scene",
                                 "room-drift", "--frames", "60", "--workers", "2"], cwd=tmp_path, stdout=f, stderr=f,
                                start_new_session=True)  # its own group: only verf's process gets the signal
    deadline = time.monotonic() + 240
    while "frame/s]" not in err.read_text() or "/60 [" not in err.read_text().rsplit("\r", 1)[-1] \
            or err.read_text().rsplit("\r", 1)[-1].split("|")[-1].strip().startswith("0/"):
        assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
        time.sleep(0.2)
    workers = _children(proc.pid)
    assert workers  # the pool is running
    sent = time.monotonic()
    os.kill(proc.pid, sig)
    assert proc.wait(timeout=60) == rc
    assert time.monotonic() - sent < 15  # the frames in flight, not the 50 still to come
    assert said in err.read_text()
    time.sleep(1.0)
    assert not [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in
                (Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0])]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stderr.txt"]  # no run folder, no .run.partial-*
