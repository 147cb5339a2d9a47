"""The run folder of `verf monitor`: frames.jsonl, frames.csv, summary.json, timeline.png, report.md."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from verf.monitoring.frames import FrameResult
from verf.monitoring.scoring import spans

COLOURS = {"verf-light": "tab:blue", "verf-pnp": "tab:orange", "disparity": "tab:green", "fused": "black"}
MAX_SPANS_LISTED = 20
"""A run's report lists at most this many spans of a kind (report.md: the longest estimate gaps; the Rerun summary:
the first of each kind); summary.json holds them all."""
DECISION_COLOURS = {"accept": "#2ca02c", "reject": "#d62728", "cannot-verify": "#7f7f7f", "skipped": "#ff9f1c",
                    "no-estimate": "#9467bd"}


def read_jsonl(path: Path) -> list[FrameResult]:
    """Frame results back from a run folder's frames.jsonl."""
    out = []
    for line in Path(path).read_text().splitlines():
        d = json.loads(line)
        d.pop("state", None)
        out.append(FrameResult(**d))
    return out


def write_jsonl(results: Sequence[FrameResult], path: Path) -> None:
    with open(path, "w") as f:
        for r in results:
            f.write(json.dumps(r.to_dict(), allow_nan=False) + "\n")


def write_frames_csv(results: Sequence[FrameResult], methods: Sequence[str], path: Path) -> None:
    cols = ["index", "timestamp", "status", "decision", "state", "alert", "blind", "events", "reason", "latency_s",
            "true_error", "true_error_over_epsilon", "true_rotation_error_deg", "x_est", "y_est", "z_est"]
    for m in methods:
        cols += [f"{m}.confidence", f"{m}.accepted", f"{m}.verified", f"{m}.reason"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in results:
            d = r.to_dict()
            row = {c: d.get(c) for c in cols if c in d}
            row["events"] = " ".join(r.events)
            pos = r.position_est or [None] * 3
            row.update(x_est=pos[0], y_est=pos[1], z_est=pos[2])
            for m in methods:
                v = r.verdicts.get(m)
                if v:
                    row.update({f"{m}.confidence": v["confidence"], f"{m}.accepted": v["accepted"],
                                f"{m}.verified": v["verified"], f"{m}.reason": v["reason"] or ""})
            w.writerow({k: ("" if v is None else v) for k, v in row.items()})


def write_json_strict(obj, path: Path) -> None:
    from verf.monitors.base import strict_jsonable

    path.write_text(json.dumps(strict_jsonable(obj), indent=2, allow_nan=False) + "\n")


def _shade(ax, t, flags, colour, alpha, hatch=None, label=None):
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    for k, (a, b) in enumerate(spans(flags)):
        ax.axvspan(t[a] - dt / 2, t[b - 1] + dt / 2, color=colour, alpha=alpha, hatch=hatch, lw=0,
                   label=label if k == 0 else None)


def _event_marks(events: dict | None) -> list[tuple[int, str]]:
    """(frame, label) of a built-in run's known events."""
    if not events:
        return []
    marks = []
    if "drift_start" in events:
        marks.append((events["drift_start"], "drift starts"))
    for r in events.get("relocalisations", []):
        marks.append((r, "relocalised"))
    if "jump" in events:
        marks.append((events["jump"], "jump"))
    if events.get("dropout"):
        marks.append((events["dropout"][0], "camera dropout"))
    return marks


def plot_timeline(results: Sequence[FrameResult], methods: Sequence[str], epsilon: float, units: str, path: Path,
                  title: str, events: dict | None = None) -> None:
    """Confidence per monitor over time, alert and blind spans shaded, true error against epsilon if known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = results[0].timestamp
    t = np.array([r.timestamp - t0 for r in results])
    alert = [r.alert for r in results]
    blind = [r.blind for r in results]
    has_truth = any(r.true_error is not None for r in results)
    rows = [3, 2, 0.45] if has_truth else [3, 0.45]
    fig, axes = plt.subplots(len(rows), 1, figsize=(12, 7.5 if has_truth else 5), sharex=True,
                             gridspec_kw={"height_ratios": rows, "hspace": 0.08})
    ax = axes[0]
    for i, a in enumerate(axes[:-1]):
        _shade(a, t, alert, "#d62728", 0.16, label="alert" if i == 0 else None)
        _shade(a, t, blind, "#555555", 0.22, hatch="//", label="blind" if i == 0 else None)
    style = {0: dict(marker="o", ms=5.5, lw=2.4, alpha=0.75, zorder=3), 1: dict(marker=".", ms=5, lw=1.1, zorder=4),
             2: dict(marker="^", ms=3.5, lw=1.0, ls="--", zorder=5)}
    for k, m in enumerate(methods):  # the first monitor drawn wide underneath, the next ones thin on top
        q = np.array([r.verdicts[m]["confidence"] if m in r.verdicts and r.verdicts[m]["verified"] else np.nan
                      for r in results])
        ax.plot(t, q, color=COLOURS.get(m), label=f"{m} confidence", **style[k % 3])
        cv = np.array([m in r.verdicts and not r.verdicts[m]["verified"] for r in results])
        if cv.any():
            ax.plot(t[cv], np.full(cv.sum(), -0.04 - 0.045 * k), "x", ms=5, color=COLOURS.get(m),
                    label=f"{m}: cannot verify")
    if any(r.fused for r in results):
        q = np.array([r.fused["confidence"] if r.fused else np.nan for r in results])
        ax.plot(t, q, "-", lw=2, color=COLOURS["fused"], label="fused")
    ax.axhline(0.5, color="k", ls="--", lw=0.8, label="cut-off 0.5")
    ax.set_ylim(-0.04 - 0.045 * len(methods) - 0.03, 1.05)
    ax.set_ylabel("confidence")
    ax.set_title(title, fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=9, frameon=False)
    ax.grid(alpha=0.3)
    if has_truth:
        ax2 = axes[1]
        e = np.array([np.nan if r.true_error_over_epsilon is None else r.true_error_over_epsilon for r in results])
        ax2.plot(t, e, "-o", ms=3, color="k", lw=1.3, label="true error / epsilon")
        ax2.axhline(1.0, color="#d62728", lw=1.2, label=f"epsilon = {epsilon:g} {units}".strip())
        ax2.axhline(0.8, color="#d62728", lw=0.8, ls=":", label="0.8 epsilon")
        ax2.set_ylabel("true position error\n/ epsilon")
        ax2.set_ylim(0, max(1.3, float(np.nanmax(e)) * 1.22) if np.isfinite(e).any() else 1.3)
        ax2.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=9, frameon=False)
        ax2.grid(alpha=0.3)
        top = ax2.get_ylim()[1]
        for frame, label in _event_marks(events):
            if 0 <= frame < len(t):
                ax2.axvline(t[frame], color="#1f4e9c", lw=0.9, ls="--")
                ax2.text(t[frame], top * 0.985, " " + label, color="#1f4e9c", fontsize=8.5, va="top", ha="left",
                         bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=0.5))
    axd = axes[-1]
    keys = [r.decision or r.status for r in results]
    for k, c in DECISION_COLOURS.items():
        sel = np.array([x == k for x in keys])
        if sel.any():
            axd.bar(t[sel], 1.0, width=float(np.median(np.diff(t))) if len(t) > 1 else 1.0, color=c, label=k,
                    align="center", lw=0)
    axd.set_yticks([])
    axd.set_ylabel("frame", rotation=0, ha="right", va="center")
    axd.set_xlabel("time since the first frame (s)")
    axd.legend(loc="upper left", bbox_to_anchor=(1.005, 1.4), fontsize=8.5, frameon=False, ncol=1)
    axd.set_xlim(t[0] - 0.5 * (t[1] - t[0] if len(t) > 1 else 1), t[-1] + 0.5 * (t[1] - t[0] if len(t) > 1 else 1))
    fig.subplots_adjust(left=0.08, right=0.8, top=0.94, bottom=0.08)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legends sit outside the axes
    plt.close(fig)


def report_markdown(summary: dict, score: dict | None, bar: dict | None, command: str, machine: dict) -> str:
    s = summary
    lines = [f"# verf monitor: {s['run']}", "", f"Source: {s['source']}", "", f"Command: `{command}`", "",
             f"Machine: {machine.get('cpu')} ({machine.get('cores')} cores), GPU: {machine.get('gpu') or 'none'}", "",
             "## Frames", "",
             f"- {s['frames']} frames: {s['frames_checked']} checked, {s['frames_skipped']} skipped, "
             f"{s['frames_without_estimate']} without an estimate",
             f"- decisions: {s['decisions']['accept']} accept, {s['decisions']['reject']} reject, "
             f"{s['decisions']['cannot-verify']} cannot verify",
             f"- monitors: {', '.join(s['config']['methods'])}; decision rule `{s['config']['decide_by']}`; alert rule: "
             f"raise at {s['config']['alert']['k']} of {s['config']['alert']['n']} verified frames rejected, clear after "
             f"{s['config']['alert']['m']} accepted; blind after {s['config']['alert']['blind_after']} cannot-verify frames",
             f"- epsilon {s['epsilon']:g} {s.get('units', '')}".rstrip(), ""]
    if s.get("notes"):
        lines += ["Notes:", ""] + [f"- {n}" for n in s["notes"]] + [""]
    lines += ["## Alerts", ""]
    if s["alert_spans"]:
        lines.append(f"First alert at frame {s['frame_of_first_alert']} ({s['time_to_first_alert_s']:.2f} s).")
        lines += ["", "| alert span | frames | from (s) | to (s) |", "|---|---|---|---|"]
        lines += [f"| {a['first_frame']}-{a['last_frame']} | {a['frames']} | {a['start_s']:.2f} | {a['end_s']:.2f} |"
                  for a in s["alert_spans"]]
    else:
        lines.append("No alert was raised.")
    lines.append("")
    if s["blind_spans"]:
        lines += ["| blind span | frames | from (s) | to (s) |", "|---|---|---|---|"]
        lines += [f"| {a['first_frame']}-{a['last_frame']} | {a['frames']} | {a['start_s']:.2f} | {a['end_s']:.2f} |"
                  for a in s["blind_spans"]]
        lines.append("")
    gaps = s.get("estimate_gaps") or []
    if gaps:
        longest = sorted(gaps, key=lambda g: -g["silent_s"])[:MAX_SPANS_LISTED]
        lines += [f"The estimator gave no pose in {len(gaps)} stretch{'es' if len(gaps) > 1 else ''} of frames; the "
                  f"longest lasted {longest[0]['silent_s']:.2f} s" + (f" (the {MAX_SPANS_LISTED} longest below)"
                                                                      if len(gaps) > MAX_SPANS_LISTED else "") + ".", "",
                  "| estimate gap | frames | from (s) | to (s) | without an estimate (s) |", "|---|---|---|---|---|"]
        lines += [f"| {g['first_frame']}-{g['last_frame']} | {g['frames']} | {g['start_s']:.2f} | {g['end_s']:.2f} | "
                  f"{g['silent_s']:.2f} |" for g in sorted(longest, key=lambda g: g["first_frame"])]
        lines.append("")
    if score is not None:
        lines += ["## Scores against ground truth", "", score_markdown(score), ""]
    if bar is not None:
        lines += ["## The issue's bar (room-drift)", ""] + [f"- {k}: {'yes' if v else 'NO'}" for k, v in bar.items()] + [""]
    lines += ["![timeline](timeline.png)", "", "Files: `frames.jsonl` (one strict-JSON line per frame), `frames.csv`, "
              "`summary.json`, `timeline.png`.", ""]
    return "\n".join(lines)


def score_markdown(score: dict) -> str:
    rows = ["| bad span (frames) | peak error / eps | detection delay (frames) | frames to clear |", "|---|---|---|---|"]
    for sp in score["bad_spans"]:
        d = "missed" if sp["missed"] else str(sp["detection_delay_frames"])
        c = "-" if sp["frames_to_clear"] is None else str(sp["frames_to_clear"])
        rows.append(f"| {sp['first_frame']}-{sp['last_frame']} | {sp['peak_error_over_epsilon']:.2f} | {d} | {c} |")
    fa = score["false_alarms_per_100_frames"]
    rows += ["", f"False alarms (raised while the true error < 0.8 eps): {score['false_alarms']} "
             f"({'-' if fa is None else f'{fa:.1f}'} per 100 such frames); missed spans: {score['missed_spans']}."]
    if "dropout" in score:
        d = score["dropout"]
        rows.append(f"Dropout frames {d['first_frame']}-{d['last_frame']}: {d['frames_blind']} blind, {d['frames_accepted']} "
                    f"accepted; reported as blind: {'yes' if d['reported_blind'] else 'NO'}.")
    return "\n".join(rows)
