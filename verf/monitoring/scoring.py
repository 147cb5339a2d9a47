"""Summaries and scores of a monitored run.

Without ground truth: frames checked / skipped / without estimate, alert and blind spans, time to
first alert, and the **estimate gaps**: maximal runs of frames without an estimate, each with the seconds the
estimator was silent (from the frame with an estimate before the gap to the one after it; the run's first or last
frame where the gap starts or ends the run; ``whole_run`` when no frame had an estimate). With ground truth (the true position error e at every frame, epsilon):

- a **bad span** is a maximal run of frames with e >= epsilon. Its **detection delay** is the number
  of frames from its first frame to the first frame with the alert up (0 when the alert is up at the
  first bad frame); a span in which the alert never stands is **missed**.
- a **false alarm** is an alert raised at a frame with e < 0.8 epsilon; the rate is per 100 frames
  with e < 0.8 epsilon (between 0.8 and 1 epsilon the truth is too close to call either way).
- **time to clear**: after each bad span, the frames from the first frame back under epsilon to
  the first frame with the alert down (None when the alert had not been raised in the span).
- **blind frames reported as good**: frames the built-in run blanked (the dropout) whose decision
  was 'accept'. The dropout is "reported as blind" when the blind state stands from at most
  ``blind_after - 1`` frames after the dropout starts to its end, and no dropout frame was accepted.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from verf.monitoring.frames import FrameResult

GOOD_BELOW = 0.8
"""False alarms are counted where the true error is below this many epsilon."""


def spans(flags: Sequence[bool]) -> list[tuple[int, int]]:
    """Maximal runs of True: [(first, last_exclusive), ...]."""
    out, start = [], None
    for i, f in enumerate(flags):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(flags)))
    return out


def run_summary(results: Sequence[FrameResult], epsilon: float, events: dict | None = None) -> dict:
    """The summary.json content (without the scores); see score_run for those."""
    n = len(results)
    status = [r.status for r in results]
    alert = [r.alert for r in results]
    blind = [r.blind for r in results]
    t = np.array([r.timestamp for r in results])
    t0 = float(t[0]) if n else 0.0

    def span_list(flags):
        return [{"first_frame": a, "last_frame": b - 1, "start_s": float(t[a] - t0), "end_s": float(t[b - 1] - t0),
                 "frames": b - a} for a, b in spans(flags)]

    alert_spans = span_list(alert)
    gaps = span_list([st == "no-estimate" for st in status])
    for g in gaps:  # how long the estimator was silent: from the estimate before the gap to the one after it
        a, b = g["first_frame"], g["last_frame"] + 1
        g["silent_s"] = float(t[min(b, n - 1)] - t[max(a - 1, 0)])
        g["whole_run"] = a == 0 and b == n  # the estimator never gave a pose
    first_alert = alert_spans[0] if alert_spans else None
    decisions = {d: sum(r.decision == d for r in results) for d in ("accept", "reject", "cannot-verify")}
    lat = [r.latency_s for r in results if r.status == "checked" and r.latency_s is not None]
    return {
        "frames": n,
        "frames_checked": status.count("checked"),
        "frames_skipped": status.count("skipped"),
        "frames_without_estimate": status.count("no-estimate"),
        "decisions": decisions,
        "alert_raised": bool(alert_spans),
        "alert_spans": alert_spans,
        "blind_spans": span_list(blind),
        "estimate_gaps": gaps,
        "longest_estimate_gap_s": max((g["silent_s"] for g in gaps), default=0.0),
        "time_to_first_alert_s": None if first_alert is None else first_alert["start_s"],
        "frame_of_first_alert": None if first_alert is None else first_alert["first_frame"],
        "latency_s": {"median": float(np.median(lat)) if lat else None, "p95": float(np.percentile(lat, 95)) if lat else None},
        "epsilon": epsilon,
        "events": events or {},
    }


def score_run(results: Sequence[FrameResult], epsilon: float, events: dict | None = None,
              blind_after: int = 1) -> dict | None:
    """Scores against the true error (None when no frame has ground truth)."""
    e = np.array([np.nan if r.true_error is None else r.true_error / epsilon for r in results])
    if not np.any(np.isfinite(e)):
        return None
    alert = np.array([r.alert for r in results])
    raised = np.array(["alert-raised" in r.events for r in results])
    bad = np.nan_to_num(e, nan=0.0) >= 1.0
    good = np.nan_to_num(e, nan=np.inf) < GOOD_BELOW
    n = len(results)
    span_scores = []
    for a, b in spans(bad):
        up = np.nonzero(alert[a:b])[0]
        delay = int(up[0]) if len(up) else None
        clear = None
        if alert[a:b].any():
            after = np.nonzero(~alert[b:])[0]
            clear = int(after[0]) if len(after) else None  # None: still up at the end of the run
        span_scores.append({"first_frame": a, "last_frame": b - 1, "frames": b - a, "peak_error_over_epsilon": float(np.nanmax(e[a:b])),
                            "detection_delay_frames": delay, "missed": delay is None,
                            "frames_to_clear": clear})
    false_alarms = int(np.sum(raised & good))
    n_good = int(np.sum(good))
    out = {
        "bad_spans": span_scores,
        "n_bad_spans": len(span_scores),
        "missed_spans": int(sum(s["missed"] for s in span_scores)),
        "detection_delay_frames": [s["detection_delay_frames"] for s in span_scores],
        "frames_to_clear": [s["frames_to_clear"] for s in span_scores],
        "false_alarms": false_alarms,
        "frames_below_0.8_epsilon": n_good,
        "false_alarms_per_100_frames": 100.0 * false_alarms / n_good if n_good else None,
        "alert_frames_below_0.8_epsilon": int(np.sum(alert & good)),
        "frames_over_epsilon_without_alert": int(np.sum(bad & ~alert)),
    }
    first = span_scores[0] if span_scores else None
    if first is not None:
        out["first_crossing_frame"] = first["first_frame"]
        out["false_alarm_before_first_crossing"] = bool(alert[: first["first_frame"]].any())
    if events and events.get("dropout"):
        a, b = events["dropout"]
        blind = np.array([r.blind for r in results[a:b]])
        accepted = sum(r.decision == "accept" for r in results[a:b])
        lag = blind_after - 1
        out["dropout"] = {
            "first_frame": a, "last_frame": b - 1,
            "frames_blind": int(blind.sum()), "frames_accepted": int(accepted),
            "blind_from_frame": int(a + np.nonzero(blind)[0][0]) if blind.any() else None,
            # blind from the lag on, or, in a dropout no longer than the lag, at its last frame (not "all of none")
            "reported_blind": bool(accepted == 0 and len(blind) and blind[min(lag, len(blind) - 1):].all()),
        }
    return out


def has_room_drift_phases(events: dict | None) -> bool:
    """Whether a run holds the phases :func:`bar_room_drift` scores: the ``drift`` profile's jump and dropout
    (the other profiles, and recorded runs, have their own events or none, and no such bar)."""
    return bool(events) and "jump" in events and "dropout" in events


def bar_room_drift(score: dict, max_delay: int = 3, max_clear: int = 3) -> dict:
    """The issue's bar: alert within 3 frames of the crossing, no false alarm before it, cleared within
    3 frames of the relocalisation, and the dropout reported as blind."""
    spans_ = score["bad_spans"]
    first = spans_[0] if spans_ else None
    checks = {
        "alert_within_3_frames_of_crossing": bool(first and first["detection_delay_frames"] is not None
                                                  and first["detection_delay_frames"] <= max_delay),
        "no_false_alarm_before_crossing": not score.get("false_alarm_before_first_crossing", True),
        "cleared_within_3_frames_of_relocalisation": bool(first and first["frames_to_clear"] is not None
                                                          and first["frames_to_clear"] <= max_clear),
        "dropout_reported_blind": bool(score.get("dropout", {}).get("reported_blind", False)),
    }
    checks["passed"] = all(checks.values())
    return checks


# --- Harder drift runs (several seeds, profiles of verf.monitoring.drift): blind time, per-run headline figures,
# their spread over seeds, and the same frames decided by another rule. ---------------------------------------------


def _frame_seconds(results: Sequence[FrameResult]) -> float:
    t = np.array([r.timestamp for r in results], float)
    d = np.diff(t)
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if len(d) else 0.0


def score_blind(results: Sequence[FrameResult], events: dict | None = None, blind_after: int = 1) -> dict:
    """Time blind, and what the monitor did on the frames it should not verify.

    ``events["unverifiable"]``: spans [first, last + 1) of frames no monitor should verify (a dropout, black or
    blurred frames, a stretch where the map is poor). Reported: frames (and seconds) in the blind state, over the
    whole run and outside those spans (blind where the run could be verified); cannot-verify frames; on the
    unverifiable frames, how many were accepted, rejected or not verified; and per span of at least
    ``blind_after`` frames whether it was **reported blind** (no frame accepted, the blind state standing from
    ``blind_after - 1`` frames after its start to its end) and the fraction of it that was blind (of the frames
    after the first ``blind_after - 1``, which the blind rule needs)."""
    n = len(results)
    dt = _frame_seconds(results)
    blind = np.array([r.blind for r in results], bool)
    dec = np.array([r.decision or "" for r in results])
    raised = np.array(["alert-raised" in r.events for r in results], bool)
    expected = np.zeros(n, bool)
    spans_ = [(int(a), int(b)) for a, b in (events or {}).get("unverifiable", []) if 0 <= int(a) < int(b) <= n]
    for a, b in spans_:
        expected[a:b] = True
    lag = max(blind_after - 1, 0)
    per_span = []
    for a, b in spans_:
        if b - a < blind_after:
            continue
        after_lag = blind[a + lag:b]
        per_span.append({"first_frame": a, "last_frame": b - 1, "frames": b - a, "frames_blind": int(blind[a:b].sum()),
                         "fraction_blind": float(after_lag.mean()) if len(after_lag) else None,
                         "accepted": int(np.sum(dec[a:b] == "accept")), "rejected": int(np.sum(dec[a:b] == "reject")),
                         "alerts_raised": int(raised[a:b].sum()),
                         "reported_blind": bool(np.sum(dec[a:b] == "accept") == 0 and after_lag.all())})
    return {
        "frames_blind": int(blind.sum()),
        "blind_s": float(blind.sum() * dt),
        "blind_per_100_frames": 100.0 * float(blind.sum()) / n if n else None,
        "frames_cannot_verify": int(np.sum(dec == "cannot-verify")),
        "frames_blind_outside_unverifiable": int(np.sum(blind & ~expected)),
        "unverifiable_frames": int(expected.sum()),
        "unverifiable_accepted": int(np.sum(expected & (dec == "accept"))),
        "unverifiable_rejected": int(np.sum(expected & (dec == "reject"))),
        "unverifiable_cannot_verify": int(np.sum(expected & (dec == "cannot-verify"))),
        "unverifiable_spans": per_span,
    }


def score_faults(results: Sequence[FrameResult], epsilon: float, events: dict | None = None) -> dict:
    """Decisions on the faulty frames of an ``intermittent`` run (``events["faulty"]``: {frame: kind}), by kind, and
    the wrong ones: accepted with the true error >= epsilon, or rejected with it below 0.8 epsilon."""
    faulty = {int(k): v for k, v in ((events or {}).get("faulty") or {}).items()}
    out: dict = {}
    for i, kind in sorted(faulty.items()):
        if not 0 <= i < len(results):
            continue
        r = results[i]
        e = None if r.true_error is None else r.true_error / epsilon
        k = out.setdefault(kind, {"frames": 0, "accept": 0, "reject": 0, "cannot-verify": 0, "wrong": 0})
        k["frames"] += 1
        if r.decision in ("accept", "reject", "cannot-verify"):
            k[r.decision] += 1
        if e is not None and ((r.decision == "accept" and e >= 1.0) or (r.decision == "reject" and e < GOOD_BELOW)):
            k["wrong"] += 1
    return out


def headline(results: Sequence[FrameResult], epsilon: float, events: dict | None = None, blind_after: int = 1) -> dict:
    """The figures a drift run is reported by: detection delay (first bad span, and every detected span), missed
    spans, false alarms per 100 frames, frames accepted over epsilon, the share of frames over epsilon with the
    alert up, and time blind (see score_run and score_blind)."""
    score = score_run(results, epsilon, events, blind_after)
    blind = score_blind(results, events, blind_after)
    e = np.array([np.nan if r.true_error is None else r.true_error / epsilon for r in results])
    bad = np.nan_to_num(e, nan=0.0) >= 1.0
    alert = np.array([r.alert for r in results], bool)
    accepted = np.array([r.decision == "accept" for r in results], bool)
    spans_ = score["bad_spans"] if score else []
    spans_blind = blind["unverifiable_spans"]
    out = {
        "n_bad_spans": len(spans_),
        "missed_spans": sum(s["missed"] for s in spans_),
        "detection_delay_first_span": spans_[0]["detection_delay_frames"] if spans_ else None,
        "first_span_missed": spans_[0]["missed"] if spans_ else None,
        "detection_delays": [s["detection_delay_frames"] for s in spans_ if s["detection_delay_frames"] is not None],
        "frames_to_clear": [s["frames_to_clear"] for s in spans_],
        "false_alarms": score["false_alarms"] if score else None,
        "false_alarms_per_100_frames": score["false_alarms_per_100_frames"] if score else None,
        "frames_over_epsilon": int(bad.sum()),
        "alert_percent_over_epsilon": 100.0 * float(np.sum(alert & bad)) / int(bad.sum()) if bad.any() else None,
        "accepted_over_epsilon": int(np.sum(accepted & bad)),
        "blind_s": blind["blind_s"],
        "blind_per_100_frames": blind["blind_per_100_frames"],
        "frames_blind_outside_unverifiable": blind["frames_blind_outside_unverifiable"],
        "unverifiable_accepted": blind["unverifiable_accepted"],
        "unverifiable_fraction_blind": (float(np.mean([s["fraction_blind"] for s in spans_blind]))
                                        if spans_blind and all(s["fraction_blind"] is not None for s in spans_blind)
                                        else None),
    }
    return out


def spread(values: Sequence[float | None]) -> dict:
    """Median, min, max, mean and standard deviation over seeds of a figure (None values left out and counted)."""
    v = np.array([x for x in values if x is not None], float)
    out = {"n": int(len(v)), "n_none": int(sum(x is None for x in values)), "values": list(values)}
    if len(v):
        out.update(median=float(np.median(v)), min=float(v.min()), max=float(v.max()), mean=float(v.mean()),
                   sd=float(v.std(ddof=1)) if len(v) > 1 else 0.0)
    else:
        out.update(median=None, min=None, max=None, mean=None, sd=None)
    return out


def over_seeds(headlines: Sequence[dict]) -> dict:
    """Each headline figure's spread over the seeds' runs; detection delays of every detected span pooled."""
    keys = ("detection_delay_first_span", "missed_spans", "n_bad_spans", "false_alarms_per_100_frames",
            "alert_percent_over_epsilon", "accepted_over_epsilon", "blind_s", "blind_per_100_frames",
            "frames_blind_outside_unverifiable", "unverifiable_accepted", "unverifiable_fraction_blind")
    out = {k: spread([h.get(k) for h in headlines]) for k in keys}
    out["detection_delay_all_spans"] = spread([d for h in headlines for d in h.get("detection_delays", [])])
    out["missed_of_spans"] = [int(sum(h["missed_spans"] for h in headlines)), int(sum(h["n_bad_spans"] for h in headlines))]
    firsts = [h.get("first_span_missed") for h in headlines if h.get("first_span_missed") is not None]
    out["first_span_missed_of_runs"] = [int(sum(firsts)), len(firsts)]
    return out


def redecide(results: Sequence[FrameResult], decide_by: str, alert=None) -> list[FrameResult]:
    """The same frames decided by another rule (``decide_by`` of MonitoringConfig, from the verdict records they
    hold; 'safe' needs the fused records and is refused) through the alert rule ``alert`` (an AlertConfig; None:
    its defaults). Truth and latencies are kept; nothing is checked again."""
    from dataclasses import replace

    from verf.errors import InvalidInputError
    from verf.monitoring.alerts import AlertConfig, AlertTracker
    from verf.monitoring.frames import decide

    if decide_by == "safe":
        raise InvalidInputError("redecide: 'safe' needs the fused verdicts of the checks; run the monitor with it")
    tracker = AlertTracker(alert or AlertConfig())
    out = []
    for r in results:
        if r.status != "checked":
            st = tracker.update(None)
            out.append(replace(r, alert=st.alert, blind=st.blind, events=list(st.events)))
            continue
        d = decide(r.verdicts, decide_by, None)
        st = tracker.update(d)
        out.append(replace(r, decision=d, fused=None, alert=st.alert, blind=st.blind, events=list(st.events)))
    return out
