"""run_summary's estimate gaps: maximal runs of frames without an estimate, and how long the estimator was silent
(from the frame with an estimate before the gap to the one after, or the run's edge)."""

import pytest

from verf.monitoring.frames import FrameResult
from verf.monitoring.scoring import run_summary


def _run(statuses, dt=0.1):
    return [FrameResult(index=i, timestamp=10.0 + dt * i, status=s) for i, s in enumerate(statuses)]


@pytest.mark.parametrize("statuses, want", [
    ("cccc", []),
    ("cnnc", [(1, 2, 0.3)]),  # frame 0's estimate to frame 3's
    ("nncc", [(0, 1, 0.2)]),  # from the run's first frame
    ("ccnn", [(2, 3, 0.2)]),  # to the run's last frame
    ("cncsnnc", [(1, 1, 0.2), (4, 5, 0.3)]),  # a skipped frame had an estimate: not a gap
    ("nnnn", [(0, 3, 0.3)]),
])
def test_estimate_gaps(statuses, want):
    status = {"c": "checked", "n": "no-estimate", "s": "skipped"}
    s = run_summary(_run([status[c] for c in statuses]), epsilon=0.05)
    got = [(g["first_frame"], g["last_frame"], g["silent_s"]) for g in s["estimate_gaps"]]
    assert [g[:2] for g in got] == [w[:2] for w in want]
    assert [g[2] for g in got] == pytest.approx([w[2] for w in want])
    assert s["longest_estimate_gap_s"] == pytest.approx(max((w[2] for w in want), default=0.0))
    assert s["frames_without_estimate"] == statuses.count("n")


def test_a_run_without_any_estimate_is_one_whole_gap_and_an_empty_run_none():
    for statuses in ("n", "nnn"):
        s = run_summary(_run(["no-estimate"] * len(statuses)), epsilon=0.05)
        assert [g["whole_run"] for g in s["estimate_gaps"]] == [True]
    s = run_summary(_run(["checked", "no-estimate"]), epsilon=0.05)
    assert [g["whole_run"] for g in s["estimate_gaps"]] == [False]
    s = run_summary([], epsilon=0.05)
    assert s["estimate_gaps"] == [] and s["longest_estimate_gap_s"] == 0.0
