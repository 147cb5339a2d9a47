"""The alert rule, the decision and the drift scores at their edges (benchmarks/mutation_check.py found these
unpinned): the blind run restarts after a verified frame, unchecked frames never clear an alert, decide_by 'safe'
fuses, an error of exactly epsilon is bad, frames without truth are neither good nor bad, and the off-by-ones of the
crossing, the dropout and the bar."""

import numpy as np

from verf.monitoring.alerts import AlertConfig, AlertTracker
from verf.monitoring.frames import FrameChecker, FrameResult
from verf.monitoring.scoring import bar_room_drift, score_run

A, R, C = "accept", "reject", "cannot-verify"


def run(decisions, **kw):
    t = AlertTracker(AlertConfig(**kw))
    return [t.update(d) for d in decisions]


def test_a_verified_frame_restarts_the_blind_run():
    states = run([C, A, C, A, C], blind_after=2)
    assert not any(s.blind for s in states) and states[-1].blind_run == 1


def test_unchecked_frames_never_clear_an_alert():
    states = run([R, R, None, None, None], k=2, n=3, m=2)
    assert [s.alert for s in states] == [False, True, True, True, True]
    assert states[-1].clean_run == 0


def test_decide_by_safe_fuses_the_two_monitors(tiny_scene):
    scene = tiny_scene
    T = scene.views[2]
    E = T.copy()
    E[:3, 3] += 0.3 * scene.epsilon * np.array([1.0, 0.0, 0.0])
    verdicts, fused, _ = FrameChecker(scene.map, scene.intrinsics, scene.epsilon).check(
        scene.sensor_image(T, np.random.default_rng(0)), E)
    assert set(verdicts) == {"verf-light", "verf-pnp"}
    assert fused is not None and fused["verified"]


def frame(i, e, alert=False, raised=False, decision=None, blind=False):
    return FrameResult(index=i, timestamp=0.1 * i, status="checked", decision=decision or (R if alert else A),
                       alert=alert, blind=blind, events=["alert-raised"] if raised else [],
                       true_error=None if e is None else float(e))


def test_an_error_of_exactly_epsilon_is_bad():
    s = score_run([frame(0, 0.1), frame(1, 1.0), frame(2, 0.1)], 1.0)
    assert s["n_bad_spans"] == 1 and s["bad_spans"][0]["first_frame"] == 1 and s["missed_spans"] == 1


def test_frames_without_truth_are_not_good_frames():
    fr = [frame(0, 0.1), frame(1, None, alert=True, raised=True), frame(2, None, alert=True), frame(3, 0.2)]
    s = score_run(fr, 1.0)
    assert s["frames_below_0.8_epsilon"] == 2 and s["false_alarms"] == 0 and s["n_bad_spans"] == 0


def test_an_alert_at_the_crossing_is_not_a_false_alarm_before_it():
    fr = [frame(0, 0.1), frame(1, 0.2), frame(2, 1.5, alert=True, raised=True), frame(3, 1.5, alert=True)]
    s = score_run(fr, 1.0)
    assert s["detection_delay_frames"] == [0] and s["false_alarm_before_first_crossing"] is False


def test_a_dropout_blind_one_frame_late_is_not_reported_blind():
    decisions = [A, C, C, C, A]
    blind = [False, False, False, True, False]  # blind_after=2 would raise it at frame 2: it came at frame 3
    fr = [frame(i, 0.1, decision=d, blind=b) for i, (d, b) in enumerate(zip(decisions, blind))]
    s = score_run(fr, 1.0, {"dropout": [1, 4]}, blind_after=2)
    assert not s["dropout"]["reported_blind"] and s["dropout"]["blind_from_frame"] == 3
    fr[2].blind = True  # on time
    assert score_run(fr, 1.0, {"dropout": [1, 4]}, blind_after=2)["dropout"]["reported_blind"]


def test_the_bar_allows_exactly_three_frames():
    score = {"bad_spans": [{"detection_delay_frames": 3, "frames_to_clear": 3}],
             "false_alarm_before_first_crossing": False, "dropout": {"reported_blind": True}}
    assert bar_room_drift(score)["passed"]
    score["bad_spans"][0]["detection_delay_frames"] = 4
    assert not bar_room_drift(score)["alert_within_3_frames_of_crossing"]
