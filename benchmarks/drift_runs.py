"""Scores of `verf monitor` on the built-in drift runs (room-drift, terrain-drift), one parameter set.

    .venv/bin/python benchmarks/drift_runs.py [--runs room-drift terrain-drift] [--workers 0]

Writes benchmarks/results/drift_runs.json (scores, bar, command, machine) and, per run,
benchmarks/results/figures/<run>_timeline.png; the full run folders go to runs/drift/<run>/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=["room-drift", "terrain-drift"])
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "drift")
    ap.add_argument("--replot", action="store_true", help="only redraw the timelines from the run folders' frames.jsonl")
    args = ap.parse_args()
    if args.replot:
        return replot(args)

    from verf.evaluation.machine import machine_info
    from verf.monitoring import MonitoringConfig
    from verf.monitoring.drift import make_drift_run
    from verf.monitoring.runner import monitor_to_folder

    config = MonitoringConfig()  # the defaults: one parameter set for every run
    command = "python benchmarks/drift_runs.py " + " ".join(sys.argv[1:])
    results = {"command": command, "machine": machine_info(), "config": None, "runs": {}}
    figures = ROOT / "benchmarks" / "results" / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    for name in args.runs:
        t0 = time.perf_counter()
        run = make_drift_run(name, seed=args.seed)
        s = monitor_to_folder(run, config, args.out / name, workers=args.workers, command=command, overwrite=True)
        s.pop("results")
        results["config"] = s["config"]
        results["runs"][name] = {k: s[k] for k in ("frames", "frames_checked", "frames_skipped", "decisions", "alert_spans",
                                                   "blind_spans", "time_to_first_alert_s", "frame_of_first_alert",
                                                   "latency_s", "epsilon", "units", "events", "score", "bar", "workers")}
        results["runs"][name]["wall_s"] = time.perf_counter() - t0
        shutil.copy(args.out / name / "timeline.png", figures / f"{name}_timeline.png")
        sc = s["score"]
        print(f"{name}: delays {sc['detection_delay_frames']}, to clear {sc['frames_to_clear']}, false alarms "
              f"{sc['false_alarms']} ({sc['false_alarms_per_100_frames']:.1f}/100), missed {sc['missed_spans']}, "
              f"dropout blind {sc['dropout']['reported_blind']}, bar {s['bar']}, {results['runs'][name]['wall_s']:.0f} s")
    from verf.evaluation.provenance import MONITORING, provenance, write_results
    out = ROOT / "benchmarks" / "results" / "drift_runs.json"
    prev = json.loads(out.read_text()) if out.exists() else {}
    same_code = (prev.get("provenance") or {}).get("source_sha256") == provenance(MONITORING, __file__)["source_sha256"]
    if prev.get("runs") and set(args.runs) != set(prev["runs"]) and same_code:  # keep the other runs' latest results
        prev["runs"].update(results["runs"])
        results["runs"] = prev["runs"]
    elif prev.get("runs") and not same_code:
        print(f"{out}: its other runs were measured on other code; dropped")
    write_results(out, results, MONITORING, script=__file__)
    print(f"wrote {out}")
    return 0


def replot(args) -> int:
    from verf.monitoring.report import plot_timeline, read_jsonl

    saved = json.loads((ROOT / "benchmarks" / "results" / "drift_runs.json").read_text())
    for name in args.runs:
        r = saved["runs"][name]
        results = read_jsonl(args.out / name / "frames.jsonl")
        path = args.out / name / "timeline.png"
        plot_timeline(results, saved["config"]["methods"], r["epsilon"], r["units"], path,
                      f"verf monitor: {name} ({len(results)} frames, epsilon {r['epsilon']:g} {r['units']})", r["events"])
        shutil.copy(path, ROOT / "benchmarks" / "results" / "figures" / f"{name}_timeline.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
