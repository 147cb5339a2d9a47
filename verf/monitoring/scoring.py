"""Summaries and scores of a monitored run.

Without ground truth: frames checked / skipped / without estimate, alert and blind spans, time to
first alert. With ground truth (the true position error e at every frame, epsilon):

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
            "reported_blind": bool(accepted == 0 and blind[lag:].all()),
        }
    return out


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
