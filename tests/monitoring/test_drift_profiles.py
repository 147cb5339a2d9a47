"""The harder drift runs (verf.monitoring.drift profiles): each builds, its true error follows its profile, seeds
differ, and the scores (detection delay, false alarms, time blind, spread over seeds) are right on hand-made
sequences of decisions."""

from __future__ import annotations

import numpy as np
import pytest

from verf.errors import InvalidInputError
from verf.monitoring.alerts import AlertConfig, AlertTracker
from verf.monitoring.drift import (DRIFT_RUNS, PROFILES, BadMapPlan, FaultPlan, HoverPlan, RegionalMap, SlowDriftPlan,
                                   fault_schedule, hover_errors, make_drift_run, profile_errors, slow_drift_errors,
                                   split_name)
from verf.monitoring.frames import FrameResult
from verf.monitoring.scoring import headline, over_seeds, redecide, score_blind, score_faults, score_run, spread

NEW = ("slow-drift", "hover", "intermittent", "bad-map")


def rel_errors(run) -> np.ndarray:
    return run.true_errors()[0] / run.epsilon


@pytest.mark.parametrize("profile", list(PROFILES))
def test_each_profile_builds_on_the_tiny_scene(profile, tiny_scene):
    run = make_drift_run(f"tiny-{profile}", seed=3, scene=tiny_scene)
    n = len(run)
    assert n >= 30 and len(run.world_from_est) == n and len(run.world_from_gt) == n
    e = rel_errors(run)
    assert np.all(np.isfinite(e)) and e.max() >= 1.0  # every profile leaves epsilon somewhere
    assert f"seed 3" in run.source and run.events["relocalisations"]
    for a, b in run.events["unverifiable"]:
        assert 0 <= a < b <= n
    img = run.images.load(0)
    assert img.shape == (*tiny_scene.intrinsics.shape, 3) and img.dtype == np.float32


def test_the_room_profiles_are_registered_as_built_in_scenes():
    for p in NEW:
        assert f"room-{p}" in DRIFT_RUNS
        assert split_name(f"room-{p}") == ("room", p)
    assert split_name("room-drift") == ("room", "drift") and split_name("terrain-drift") == ("terrain", "drift")
    with pytest.raises(InvalidInputError, match="unknown built-in run"):
        split_name("room-wobble")
    import typing

    from verf.monitoring.cli import monitor
    scene_type = typing.get_type_hints(monitor)["scene"]
    names = set(typing.get_args(typing.get_args(scene_type)[0]))
    assert {f"room-{p}" for p in NEW} | {"room-drift", "terrain-drift"} <= names


def test_slow_drift_crosses_epsilon_at_the_frame_it_should():
    plan = SlowDriftPlan()
    for seed in range(5):
        d, _, ev = slow_drift_errors(60, plan, np.random.default_rng([seed, 1234]))
        e = np.linalg.norm(d, axis=1)
        a, r = ev["drift_start"], ev["relocalisations"][0]
        assert ev["expected_crossing"] == a + 35  # (1 - 0.3) / 0.02 frames after the drift starts
        first = int(np.nonzero(e >= 1.0)[0][0])
        assert abs(first - ev["expected_crossing"]) <= 1
        slope = np.polyfit(np.arange(a, r), e[a:r], 1)[0]
        assert slope == pytest.approx(0.02, abs=0.002)
        assert e[:a].max() < 0.45 and e[r:].max() < 0.45  # small before, and after the relocalisation
        assert e[r - 1] > 1.15


def test_hover_stays_around_epsilon():
    d, _, ev = hover_errors(60, HoverPlan(), np.random.default_rng(5))
    e = np.linalg.norm(d, axis=1)
    a, b = ev["hover"]
    h = e[a:b]
    assert np.all((h >= 0.8 - 1e-9) & (h <= 1.2 + 1e-9))
    assert abs(np.mean(h) - 1.0) < 0.08 and np.sum(h >= 1.0) >= 5 and np.sum(h < 1.0) >= 5  # both sides, often
    assert np.sum(np.diff(h >= 1.0) != 0) >= 3  # crosses epsilon back and forth
    assert e[:a].max() < 0.45 and e[b:].max() < 0.45


def test_intermittent_faults_follow_the_schedule_and_look_faulty(tiny_scene):
    plan = FaultPlan()
    sched = fault_schedule(60, plan, seed=0)
    assert {5, 11, 17, 23, 29, 35, 41, 47, 53, 59} <= set(sched)
    assert {9, 10, 11} <= set(sched) and {48, 49, 50} <= set(sched)  # bursts at 0.15 and 0.8 of the run
    assert len({sched[f] for f in (9, 10, 11)}) == 1 and sched[9] in ("black", "blur")  # a burst is one kind
    assert set(sched.values()) == {"blur", "occluded", "black"}
    run = make_drift_run("tiny-intermittent", seed=0, n_frames=60, scene=tiny_scene)
    faulty = {int(k): v for k, v in run.events["faulty"].items()}
    assert faulty == sched
    unver = {f for a, b in run.events["unverifiable"] for f in range(a, b)}
    assert unver == {f for f, k in faulty.items() if k != "occluded"}
    e = rel_errors(run)
    assert e.max() > 1.2 and e[run.events["relocalisations"][0]] < 0.3

    from verf.flow.classical import to_gray_u8
    from verf.monitors.common import detail

    for f, kind in faulty.items():
        img = run.images.load(f)
        g = to_gray_u8(img)
        ref = tiny_scene.sensor_image(run.world_from_gt[f], np.random.default_rng(1))  # a clean photo of the pose
        if kind == "black":
            assert g.std() < 3 and g.mean() < 12
        elif kind == "blur":
            assert detail(g) < 0.6 * detail(to_gray_u8(ref)), f
        else:  # an unmodelled object over half the width: those columns differ from a clean photo of the pose
            cols = np.abs(img - ref).mean(axis=(0, 2)) > 0.08
            assert 0.4 <= cols.mean() <= 0.65


def test_bad_map_stretch_renders_the_degraded_map_there_only(tiny_scene):
    run = make_drift_run("tiny-bad-map", seed=2, n_frames=40, scene=tiny_scene)
    a, b = run.events["bad_map"]
    assert run.events["unverifiable"] == [[a, b]]
    m = run.map_spec
    assert isinstance(m, RegionalMap)
    K = run.intrinsics
    for i in (a - 2, a + 1, (a + b) // 2, b - 1, b + 2):
        T = run.world_from_est[i]  # the monitors render at the estimate
        same = np.array_equal(m.render(K, T), tiny_scene.map.render(K, T))
        assert same == (not a <= i < b), i
        rgb, depth = m.render_with_depth(K, T)  # the monitors ask for both at once
        assert np.array_equal(rgb, m.render(K, T)) and np.array_equal(depth, m.render_depth(K, T))
    e = rel_errors(run)
    assert e[a:b].max() < 0.45  # the estimate stays good on the bad stretch
    assert e[b:].max() >= 1.0 and e[:a].max() < 0.45  # a drift past epsilon after it
    import pickle

    m2 = pickle.loads(pickle.dumps(m))  # worker processes receive it
    T = run.world_from_est[a + 1]
    assert np.array_equal(m2.render(K, T), m.render(K, T))


def test_seeds_change_the_error_and_the_sensor_noise(tiny_scene):
    for p in PROFILES:
        r0 = make_drift_run(f"tiny-{p}", seed=0, scene=tiny_scene)
        r1 = make_drift_run(f"tiny-{p}", seed=1, scene=tiny_scene)
        again = make_drift_run(f"tiny-{p}", seed=0, scene=tiny_scene)
        assert not np.allclose(rel_errors(r0), rel_errors(r1)), p
        np.testing.assert_array_equal(rel_errors(r0), rel_errors(again))
        assert r0.events.keys() == r1.events.keys()
        assert not np.array_equal(r0.images.load(2), r1.images.load(2)), p
        np.testing.assert_array_equal(r0.images.load(2), again.images.load(2))


def test_a_profile_refuses_too_few_frames_and_a_wrong_plan():
    with pytest.raises(InvalidInputError, match="more frames"):
        profile_errors("slow-drift", 30, None, np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="takes a HoverPlan"):
        profile_errors("hover", 60, BadMapPlan(), np.random.default_rng(0))
    with pytest.raises(InvalidInputError):
        FaultPlan(every=1)


# --- scoring on hand-made decisions -----------------------------------------------------------------------------

#        0    1    2    3    4    5    6    7    8    9   10   11   12   13   14   15   16   17   18   19
ERR = [.1, .1, .1, .1, .1, 1.5, 1.5, 1.5, 1.5, .1, .1, .1, .1, .1, .1, .9, .9, .1, .1, .1]
DEC = ["accept", "reject", "reject", "accept", "accept",              # false alarm raised at 2, cleared at 4
       "accept", "reject", "reject", "reject",                          # bad span 5-8: alert raised at 7 (delay 2)
       "accept", "accept",                                              # cleared at 10: 1 frame after the span
       "cannot-verify", "cannot-verify", "cannot-verify", "accept",     # blind at 12 and 13
       "reject", "reject", "accept", "accept", "accept"]                # raised at 16 at 0.9 eps: not a false alarm


def hand_made(decisions=DEC, errors=ERR, cfg=AlertConfig(k=2, n=3, m=2, blind_after=2)) -> list[FrameResult]:
    tr = AlertTracker(cfg)
    out = []
    for i, (d, e) in enumerate(zip(decisions, errors)):
        st = tr.update(d)
        out.append(FrameResult(index=i, timestamp=100.0 + 0.1 * i, status="checked", decision=d, alert=st.alert,
                               blind=st.blind, events=st.events, true_error=e, true_error_over_epsilon=e))
    return out


def test_detection_delay_and_false_alarms_on_a_hand_made_run():
    res = hand_made()
    assert [i for i, r in enumerate(res) if "alert-raised" in r.events] == [2, 7, 16]
    s = score_run(res, 1.0)
    assert [(sp["first_frame"], sp["last_frame"]) for sp in s["bad_spans"]] == [(5, 8)]
    assert s["detection_delay_frames"] == [2] and s["missed_spans"] == 0 and s["frames_to_clear"] == [1]
    assert s["false_alarms"] == 1  # frame 2; frame 16's alert is at 0.9 epsilon, too close to call
    assert s["frames_below_0.8_epsilon"] == 14
    assert s["false_alarms_per_100_frames"] == pytest.approx(100 / 14)
    h = headline(res, 1.0, {"unverifiable": [[11, 14], [17, 19]]}, blind_after=2)
    assert h["detection_delay_first_span"] == 2 and h["detection_delays"] == [2]
    assert h["false_alarms_per_100_frames"] == pytest.approx(100 / 14)
    assert h["frames_over_epsilon"] == 4 and h["alert_percent_over_epsilon"] == pytest.approx(50.0)
    assert h["accepted_over_epsilon"] == 1  # frame 5


def test_a_missed_span_has_no_delay():
    dec = ["accept"] * 4 + ["reject", "accept", "accept"] + ["accept"] * 3
    err = [.1] * 4 + [1.2, 1.2, 1.2] + [.1] * 3
    h = headline(hand_made(dec, err), 1.0)
    assert h["n_bad_spans"] == 1 and h["missed_spans"] == 1
    assert h["detection_delay_first_span"] is None and h["detection_delays"] == [] and h["first_span_missed"]
    assert h["accepted_over_epsilon"] == 2 and h["alert_percent_over_epsilon"] == 0.0


def test_blind_time_on_a_hand_made_run():
    res = hand_made()
    b = score_blind(res, {"unverifiable": [[11, 14], [17, 19]]}, blind_after=2)
    assert b["frames_blind"] == 2 and b["blind_s"] == pytest.approx(0.2)  # frames 12 and 13, 10 Hz
    assert b["blind_per_100_frames"] == pytest.approx(10.0)
    assert b["frames_cannot_verify"] == 3 and b["frames_blind_outside_unverifiable"] == 0
    assert b["unverifiable_frames"] == 5 and b["unverifiable_accepted"] == 2 and b["unverifiable_cannot_verify"] == 3
    s1, s2 = b["unverifiable_spans"]
    assert (s1["first_frame"], s1["last_frame"], s1["reported_blind"], s1["fraction_blind"]) == (11, 13, True, 1.0)
    assert (s2["reported_blind"], s2["fraction_blind"], s2["accepted"]) == (False, 0.0, 2)
    h = headline(res, 1.0, {"unverifiable": [[11, 14], [17, 19]]}, blind_after=2)
    assert h["blind_s"] == pytest.approx(0.2) and h["unverifiable_accepted"] == 2
    assert h["unverifiable_fraction_blind"] == pytest.approx(0.5)
    # blind where the run could have been verified
    dec = ["accept", "cannot-verify", "cannot-verify", "cannot-verify", "accept"]
    b = score_blind(hand_made(dec, [.1] * 5), {}, blind_after=2)
    assert b["frames_blind"] == 2 and b["frames_blind_outside_unverifiable"] == 2


def test_faulty_frames_scored_by_kind():
    res = hand_made()
    f = score_faults(res, 1.0, {"faulty": {"6": "blur", "9": "occluded", "11": "black", "5": "occluded"}})
    assert f["blur"] == {"frames": 1, "accept": 0, "reject": 1, "cannot-verify": 0, "wrong": 0}
    assert f["occluded"] == {"frames": 2, "accept": 2, "reject": 0, "cannot-verify": 0, "wrong": 1}  # 5: 1.5 eps
    assert f["black"]["cannot-verify"] == 1


def test_spread_over_seeds():
    s = spread([2, None, 4, 3])
    assert (s["median"], s["min"], s["max"], s["n"], s["n_none"]) == (3.0, 2.0, 4.0, 3, 1)
    assert s["mean"] == pytest.approx(3.0) and s["sd"] == pytest.approx(1.0)
    assert spread([None])["median"] is None
    hs = [headline(hand_made(), 1.0), headline(hand_made(["accept"] * 4 + ["reject", "accept", "accept"] + ["accept"] * 3,
                                                          [.1] * 4 + [1.2] * 3 + [.1] * 3), 1.0)]
    o = over_seeds(hs)
    assert o["missed_of_spans"] == [1, 2] and o["first_span_missed_of_runs"] == [1, 2]
    assert over_seeds([headline(hand_made(["accept"] * 3, [.1] * 3), 1.0)])["first_span_missed_of_runs"] == [0, 0]
    assert o["detection_delay_first_span"]["values"] == [2, None]
    assert o["detection_delay_all_spans"]["median"] == 2.0
    assert o["false_alarms_per_100_frames"]["max"] == pytest.approx(100 / 14)


def test_redecide_with_another_rule():
    v = lambda acc, ver=True: {"accepted": acc, "verified": ver, "confidence": 0.9, "reason": None}  # noqa: E731
    frames = [{"verf-light": v(True), "verf-pnp": v(False)}, {"verf-light": v(True), "verf-pnp": v(False)},
              {"verf-light": v(False, False), "verf-pnp": v(False, False)}, {"verf-light": v(True), "verf-pnp": v(True)}]
    res = [FrameResult(index=i, timestamp=0.1 * i, status="checked", decision="accept", verdicts=f, true_error=0.0)
           for i, f in enumerate(frames)]
    anyr = redecide(res, "any", AlertConfig(k=2, n=3, m=2, blind_after=1))
    assert [r.decision for r in anyr] == ["reject", "reject", "cannot-verify", "accept"]
    assert [r.alert for r in anyr] == [False, True, True, True] and [r.blind for r in anyr] == [False, False, True, False]
    assert anyr[1].events == ["alert-raised"] and anyr[0].true_error == 0.0
    allr = redecide(res, "all")
    assert [r.decision for r in allr] == ["accept", "accept", "cannot-verify", "accept"]
    assert res[0].decision == "accept"  # the input is left as it was
    with pytest.raises(InvalidInputError):
        redecide(res, "safe")


def test_monitor_a_profile_from_the_command_line(tmp_path, monkeypatch):
    """`verf monitor OUT --scene room-intermittent` (the tiny scene's run standing in, 20 frames, one process)."""
    import json

    from verf.cli import main
    from verf.monitoring import drift

    real = drift.make_drift_run
    made = {}

    def tiny_instead(name, seed=0, n_frames=None, **kw):
        assert name == "room-intermittent"
        made["run"] = real("tiny-intermittent", seed=seed, n_frames=n_frames)
        return made["run"]

    monkeypatch.setattr(drift, "make_drift_run", tiny_instead)
    rc = main(["monitor", str(tmp_path / "out"), "--scene", "room-intermittent", "--frames", "20", "--workers", "1",
               "--seed", "1"])
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert rc == (2 if summary["alert_raised"] else 3 if summary["blind_spans"] else 0)  # its black frames: blind
    records = [json.loads(line) for line in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert len(records) == 20
    # the room-drift bar scores a drift run's jump and dropout; this run has neither, so it gets no such bar
    assert summary["score"] is not None and summary["bar"] is None
    assert "room-drift" not in (tmp_path / "out" / "report.md").read_text()
    faulty = {int(k): v for k, v in made["run"].events["faulty"].items()}
    for f, kind in faulty.items():
        if kind == "black":
            assert records[f]["decision"] == "cannot-verify"
