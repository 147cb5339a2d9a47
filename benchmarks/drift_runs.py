"""Scores of `verf monitor` on the built-in drift runs, each profile drawn from several seeds, one parameter set.

    .venv/bin/python benchmarks/drift_runs.py [--runs room-drift ...] [--seeds 0 1 2] [--workers 1]
                                              [--frames room-hover=60 ...] [--stop-at 07:28]

Profiles (verf/monitoring/drift.py): room-drift and terrain-drift (drift past epsilon, a 3-epsilon jump, a dropout),
room-slow-drift (0.02 epsilon per frame), room-hover (0.8-1.2 epsilon), room-intermittent (blurred, occluded and
black frames, bursts) and room-bad-map (a stretch where the map is poor). Each run is monitored with `verf monitor`'s
defaults (decide_by "safe": verf-fused's safe operating point); the same verdicts are then decided again by "any"
(reject when any verified monitor rejects), which needs no new checks. Per run: detection delay (frames from the
first frame over epsilon of each bad span to the alert), false alarms per 100 frames under 0.8 epsilon, frames
accepted over epsilon, time blind, and what the monitor did on the frames nobody can verify; per profile, each
figure's median, min-max and mean +- sd over the seeds.

Runs go seed by seed (every profile of seed 0, then seed 1, ...), and benchmarks/results/drift_runs.json is
rewritten after each ("complete": false until the last), so a run stopped early (--stop-at: start no run that
would end after this UTC time, by the rate measured so far) still leaves every profile's finished seeds.
Run folders go to runs/drift/<run>-seed<k>/; the seed-0 timelines to benchmarks/results/figures/<run>_timeline.png.
"""

from __future__ import annotations

import argparse
import datetime as dt
from dataclasses import asdict
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS = ("room-slow-drift", "room-hover", "room-intermittent", "room-bad-map", "room-drift", "terrain-drift")
"""In this order within each seed: a run stopped early (--stop-at) loses the first profiles' last seed last."""
FRAMES = {"room-drift": 60, "terrain-drift": 40, "room-slow-drift": 60, "room-hover": 50, "room-intermittent": 50,
          "room-bad-map": 50}
"""Frames per run here (short, so that 3 seeds x 6 profiles fit in about 25 min on 2 busy cores)."""
COST = {"terrain-drift": 1.5}
"""A terrain frame costs about 1.5 room frames (for --stop-at's estimate)."""
DEPENDS = ("verf/evaluation/bad_maps.py",)
"""Beyond MONITORING: room-bad-map's degraded mesh."""


def _frames_arg(items: list[str]) -> dict[str, int]:
    out = {}
    for it in items:
        name, _, n = it.partition("=")
        out[name] = int(n)
    return out


def _utc_today(hhmm: str) -> dt.datetime:
    h, m = (int(x) for x in hhmm.split(":"))
    now = dt.datetime.now(dt.timezone.utc)
    return now.replace(hour=h, minute=m, second=0, microsecond=0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=list(RUNS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--frames", nargs="*", default=[], help="NAME=N: frames of a run (defaults: FRAMES)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--no-any", action="store_true", help="do not decide the runs again with decide_by 'any'")
    ap.add_argument("--stop-at", default=None, help="HH:MM UTC: start no run that would end after it")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "drift")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "drift_runs.json")
    ap.add_argument("--figures", type=Path, default=ROOT / "benchmarks" / "results" / "figures")
    args = ap.parse_args()

    from verf.evaluation.machine import machine_info
    from verf.evaluation.provenance import MONITORING, write_results
    from verf.monitoring import MonitoringConfig
    from verf.monitoring.drift import DRIFT_RUNS, make_drift_run
    from verf.monitoring.scoring import headline, over_seeds, redecide, score_blind, score_faults, score_run

    frames = {**FRAMES, **_frames_arg(args.frames)}
    config = MonitoringConfig()  # the defaults: one parameter set for every run (decide_by "safe")
    any_config = MonitoringConfig(decide_by="any", alert=config.alert)
    command = "python benchmarks/drift_runs.py " + " ".join(sys.argv[1:])
    stop_at = _utc_today(args.stop_at) if args.stop_at else None
    figures = args.figures
    figures.mkdir(parents=True, exist_ok=True)
    out_path = args.results
    results = {"command": command, "machine": machine_info(), "config": None, "any_config": None,
               "seeds": args.seeds, "frames": {n: frames.get(n) for n in args.runs}, "complete": False,
               "stopped_early": None, "profiles": {}, "runs": {}}
    per_run: dict[str, list] = {n: [] for n in args.runs}
    s_per_unit: list[float] = []  # seconds per room frame so far
    t_all = time.perf_counter()

    def aggregate():
        for name in args.runs:
            done = per_run[name]
            if not done:
                continue
            results["profiles"][name] = {
                "description": DRIFT_RUNS.get(name, ""), "frames": done[0]["frames"],
                "seeds": [r["seed"] for r in done],
                "safe": over_seeds([r["headline"] for r in done]),
                "any": over_seeds([r["headline_any"] for r in done]) if not args.no_any else None,
                "wall_s": sum(r["wall_s"] for r in done),
            }
            results["runs"][name] = done
        results["wall_s"] = time.perf_counter() - t_all

    from verf.monitoring.runner import monitor_to_folder

    stopped = None
    for seed in args.seeds:
        for name in args.runs:
            n = frames.get(name)
            cost = (n or 100) * COST.get(name, 1.0)
            if stop_at is not None and s_per_unit:
                eta = dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=cost * max(s_per_unit[-3:]))
                if eta > stop_at:
                    stopped = f"stopped before {name} seed {seed}: it would end at {eta:%H:%M} UTC, after {args.stop_at}"
                    break
            t0 = time.perf_counter()
            run = make_drift_run(name, seed=seed, n_frames=n)
            folder = args.out / f"{name}-seed{seed}"
            s = monitor_to_folder(run, config, folder, workers=args.workers, command=command, overwrite=True,
                                  progress=False)
            res = s.pop("results")
            results["config"] = s["config"]
            ba = config.alert.blind_after
            rec = {"seed": seed, "frames": s["frames"], "decisions": s["decisions"], "events": s["events"],
                   "alert_spans": [[a["first_frame"], a["last_frame"]] for a in s["alert_spans"]],
                   "blind_spans": [[a["first_frame"], a["last_frame"]] for a in s["blind_spans"]],
                   "latency_s": s["latency_s"], "epsilon": s["epsilon"], "units": s["units"],
                   "headline": headline(res, run.epsilon, run.events, ba),
                   "score": score_run(res, run.epsilon, run.events, ba),
                   "blind": score_blind(res, run.events, ba),
                   "faults": score_faults(res, run.epsilon, run.events) or None,
                   "run_folder": folder}
            if not args.no_any:
                alt = redecide(res, "any", any_config.alert)
                rec["headline_any"] = headline(alt, run.epsilon, run.events, ba)
                rec["decisions_any"] = {d: sum(r.decision == d for r in alt) for d in ("accept", "reject", "cannot-verify")}
                rec["faults_any"] = score_faults(alt, run.epsilon, run.events) or None
                results["any_config"] = {**asdict(any_config), "fuse": None}
            rec["wall_s"] = time.perf_counter() - t0
            s_per_unit.append(rec["wall_s"] / cost)
            per_run[name].append(rec)
            if seed == args.seeds[0]:
                shutil.copy(folder / "timeline.png", figures / f"{name}_timeline.png")
            h = rec["headline"]
            print(f"{name} seed {seed}: {rec['frames']} frames, delay first span {h['detection_delay_first_span']}, "
                  f"missed {h['missed_spans']}/{h['n_bad_spans']}, false alarms {h['false_alarms_per_100_frames']:.1f}/100, "
                  f"accepted over eps {h['accepted_over_epsilon']}, blind {h['blind_s']:.1f} s "
                  f"(unverifiable accepted {h['unverifiable_accepted']}), {rec['wall_s']:.0f} s "
                  f"[{time.perf_counter() - t_all:.0f} s total]", flush=True)
            aggregate()
            write_results(out_path, results, MONITORING + DEPENDS, script=__file__)
        if stopped:
            break
    results["stopped_early"] = stopped
    results["complete"] = stopped is None
    aggregate()
    write_results(out_path, results, MONITORING + DEPENDS, script=__file__)
    print((stopped + "; " if stopped else "") + f"wrote {out_path} ({results['wall_s'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
