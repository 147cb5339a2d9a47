"""The k-of-n alert rule with hysteresis, the blind state, and the scores built on them."""

import pytest

from verf.errors import InvalidInputError
from verf.monitoring.alerts import AlertConfig, AlertTracker
from verf.monitoring.frames import FrameResult, MonitoringConfig, decide
from verf.monitoring.scoring import bar_room_drift, score_run, spans

A, R, C = "accept", "reject", "cannot-verify"


def run(decisions, **kw):
    t = AlertTracker(AlertConfig(**kw))
    return [t.update(d) for d in decisions]


def test_k_of_n_raises_and_m_clean_frames_clear():
    states = run([A, R, A, R, R, A, A, A], k=2, n=3, m=2)
    assert [s.alert for s in states] == [False, False, False, True, True, True, False, False]
    assert states[3].events == ["alert-raised"] and states[6].events == ["alert-cleared"]


def test_isolated_rejections_never_raise():
    # one reject in every window of 3: k=2 is never reached
    assert not any(s.alert for s in run([R, A, A, R, A, A, R, A, A], k=2, n=3, m=2))


def test_window_counts_verified_frames_only():
    # the cannot-verify frames between two rejections do not push the first one out of the window
    states = run([R, C, C, C, R], k=2, n=2, m=1, blind_after=5)
    assert states[-1].alert


def test_blind_state_and_it_never_clears_an_alert():
    states = run([R, R, C, C, C, A, A], k=2, n=3, m=2, blind_after=2)
    assert [s.blind for s in states] == [False, False, False, True, True, False, False]
    assert [s.alert for s in states] == [False, True, True, True, True, True, False]
    assert "blind-raised" in states[3].events and "blind-cleared" in states[5].events
    assert states[4].label == "alert+blind"


def test_unchecked_frames_change_nothing():
    t = AlertTracker(AlertConfig(k=2, n=3, m=2))
    t.update(R)
    s = t.update(None)
    assert not s.alert and s.window_rejects == 1 and s.events == []
    assert t.update(R).alert


def test_no_instant_reraise_after_clear():
    # after clearing, the old rejections are forgotten: a single new one does not re-raise
    states = run([R, R, A, A, R], k=2, n=3, m=2)
    assert [s.alert for s in states] == [False, True, True, False, False]


@pytest.mark.parametrize("kw", [dict(k=0), dict(k=4, n=3), dict(m=0), dict(blind_after=0), dict(n=2.5)])
def test_bad_alert_config(kw):
    with pytest.raises(InvalidInputError):
        AlertConfig(**kw)


def test_bad_monitoring_config():
    with pytest.raises(InvalidInputError, match="unknown monitor"):
        MonitoringConfig(methods=("verf-heavy",))
    with pytest.raises(InvalidInputError, match="decide_by"):
        MonitoringConfig(methods=("verf-light",), decide_by="verf-pnp")
    with pytest.raises(InvalidInputError):
        AlertTracker().update("maybe")


def rec(accepted, verified=True):
    return {"accepted": accepted, "verified": verified, "confidence": 0.9 if accepted else 0.1}


def test_decide_rules_treat_unverified_as_no_vote():
    v = {"verf-light": rec(True), "verf-pnp": rec(False)}
    assert decide(v, "any") == R and decide(v, "all") == A
    assert decide(v, "verf-light") == A and decide(v, "verf-pnp") == R
    blind = {"verf-light": rec(False, verified=False), "verf-pnp": rec(True)}
    assert decide(blind, "any") == A and decide(blind, "verf-light") == C
    none = {"verf-light": rec(False, False), "verf-pnp": rec(False, False)}
    assert decide(none, "any") == C and decide(none, "all") == C
    # a fused verdict, when given, decides
    assert decide(v, "any", fused=rec(True)) == A and decide(v, "any", fused=rec(True, verified=False)) == C


def test_spans():
    assert spans([False, True, True, False, True]) == [(1, 3), (4, 5)]
    assert spans([]) == [] and spans([True]) == [(0, 1)]


def frames(errors, alerts, decisions=None, eps=1.0):
    out = []
    prev = False
    for i, (e, a) in enumerate(zip(errors, alerts)):
        ev = ["alert-raised"] if a and not prev else (["alert-cleared"] if prev and not a else [])
        out.append(FrameResult(index=i, timestamp=0.1 * i, status="checked",
                               decision=(decisions[i] if decisions else (R if a else A)), alert=a, events=ev,
                               true_error=e * eps))
        prev = a
    return out


def test_scores_on_a_known_run():
    # error crosses epsilon at frame 3, alert from 5 (delay 2); back under at 8, alert down at 9 (1 to clear);
    # a false alarm at frame 11 (error 0.2); a second bad span 13-14 never alerted (missed)
    e = [0.1, 0.5, 0.9, 1.1, 1.5, 2.0, 2.5, 3.0, 0.1, 0.1, 0.1, 0.2, 0.1, 2.0, 2.0, 0.1]
    a = [0, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 1, 0, 0, 0, 0]
    s = score_run(frames(e, [bool(x) for x in a]), 1.0)
    assert s["n_bad_spans"] == 2 and s["missed_spans"] == 1
    assert s["detection_delay_frames"] == [2, None]
    assert s["frames_to_clear"] == [1, None]
    assert s["false_alarms"] == 1
    n_good = sum(x < 0.8 for x in e)
    assert s["false_alarms_per_100_frames"] == pytest.approx(100.0 / n_good)
    assert s["false_alarm_before_first_crossing"] is False
    bar = bar_room_drift(s)
    assert bar["alert_within_3_frames_of_crossing"] and bar["cleared_within_3_frames_of_relocalisation"]
    assert not bar["dropout_reported_blind"] and not bar["passed"]


def test_dropout_scoring():
    fr = frames([0.1] * 6, [False] * 6, decisions=[A, C, C, C, A, A])
    for i, b in enumerate([0, 0, 1, 1, 0, 0]):
        fr[i].blind = bool(b)
    s = score_run(fr, 1.0, {"dropout": [1, 4]}, blind_after=2)
    assert s["dropout"]["reported_blind"] and s["dropout"]["frames_blind"] == 2
    fr[2].decision = A  # a dropout frame judged good is not "reported blind"
    assert not score_run(fr, 1.0, {"dropout": [1, 4]}, blind_after=2)["dropout"]["reported_blind"]
    fr[2].decision = C  # a one-frame dropout (a run cut short): reported blind only if blind at that frame
    assert not score_run(fr, 1.0, {"dropout": [1, 2]}, blind_after=2)["dropout"]["reported_blind"]
    assert score_run(fr, 1.0, {"dropout": [2, 3]}, blind_after=2)["dropout"]["reported_blind"]  # already blind there
    assert score_run(frames([0.1], [False]), 1.0) is not None
    no_truth = [FrameResult(index=0, timestamp=0.0, status="checked", decision=A)]
    assert score_run(no_truth, 1.0) is None
