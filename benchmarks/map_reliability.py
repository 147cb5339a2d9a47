"""Map reliability: measure its signals on good and bad maps with known truth, and choose the gate's bounds.

    # 1. evaluate development sources with the gate off (signals recorded, nothing refused)
    .venv/bin/python benchmarks/map_reliability.py run SOURCE... [--n-tests 200] [--variants translation rotation]
    # 2. choose the bounds on those runs and write results/map_reliability.json
    .venv/bin/python benchmarks/map_reliability.py choose [--runs runs/reliability]
    # 3. the same runs with the bounds applied, to refit verf-fused over map quality
    .venv/bin/python benchmarks/map_reliability.py gated && python -m verf.evaluation.fit_fusion runs/reliability-gated/NAME...
    #    (NAME: the built-in scenes and their bad maps only, as benchmarks/REGENERATE.md lists them)
    # 4. verf-fused-safe's bound on VERF-PnP's confidence, on the same gated runs with the refitted calibration
    .venv/bin/python benchmarks/map_reliability.py safe

A SOURCE is ``room`` (a built-in scene and its mesh map), ``room:BAD`` (a bad map of
``verf.evaluation.bad_maps``), or ``llff:NAME:MAP.pt[:LABEL]`` (an LLFF scene's held-out views with a map
fitted by ``verf map-fit``). Only development sources belong here (docs/protocol.md): the built-in scenes,
their bad maps, LLFF fern and fortress. ``choose`` simulates the gate on the recorded signals, which is exact:
the gate only turns both monitors' verdicts into "cannot verify" together, and verf-fused follows them.

The rule it applies, over bounds on a grid: keep those under which the good maps lose at most 1 % of their
verified tests (2 % in any one source); of those, take the one that leaves the fewest accepted estimates at 1.25
epsilon or more on the bad maps (VERF-PnP, VERF-Light, verf-fused; the bar is none, and where some bad map's
accepts are out of every affordable bound's reach the file says how many are left), then the fewest false
accepts on the bad maps, then the one that refuses the most bad-map tests, then the one that loses the fewest
good-map tests. A bound that only just separates the development maps would not hold on maps nobody
tuned on, so the strictest one the good maps can afford wins.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"
KEYS = ("ncc", "support", "spread", "pnp_support", "pnp_inliers")
GRID = {"ncc": [None, 0.3, 0.4, 0.5, 0.6, 0.7], "support": [None, 0.1, 0.15, 0.2, 0.3, 0.4],
        "spread": [None, 0.3, 0.5], "pnp_support": [None, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4],
        "pnp_inliers": [None, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75]}
GATED = ("verf-pnp", "verf-light", "verf-fused")
SELECTION = ("benchmarks/map_reliability.py", "verf/evaluation/metrics.py", "verf/evaluation/fit_fusion.py",
             "verf/evaluation/runner.py", "verf/monitors/fused.py", "verf/monitors/fused_calibration.json")
"""What a choice recorded in map_reliability.json depends on: this script, the metrics and fusion it applies."""


def _source(spec: str):
    from verf.evaluation import SceneSource
    from verf.scenes import build_scene

    parts = spec.split(":")
    if parts[0] == "llff":
        from verf.datasets.evaluation import photo_source

        shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "llff"
        src, views = photo_source(shared / parts[1], parts[2], "held-out", 0.05)
        src.name = parts[3] if len(parts) > 3 else parts[1]
        return src, views, "good" if len(parts) <= 3 else "bad"
    scene = build_scene(parts[0])
    if len(parts) == 1:
        return SceneSource(scene), None, "good"
    from verf.evaluation.bad_maps import bad_map

    scene, m = bad_map(scene, parts[1])
    scene.name = f"{parts[0]}-{parts[1]}"
    return SceneSource(scene, scene_map=m), None, "bad"


def run(args) -> None:
    from dataclasses import replace

    from verf.evaluation import EvaluateConfig, MonitorSet, evaluate
    from verf.monitors import LightConfig, PnPMonitorConfig
    from verf.monitors.reliability import ReliabilityConfig

    off = ReliabilityConfig(gate=False)
    monitors = MonitorSet(light=replace(LightConfig(), reliability=off), pnp=replace(PnPMonitorConfig(), reliability=off),
                          methods=("disparity", "verf-pnp", "verf-light", "verf-fused"))
    for spec in args.sources:
        src, views, kind = _source(spec)
        # seed 1: the tables that report the bars run with seed 0, so the bounds are not chosen on the tests they score
        cfg = EvaluateConfig(n_tests=args.n_tests, seed=1, variants=tuple(args.variants), monitors=monitors)
        out = args.runs / src.name
        evaluate(src, cfg, out, command="python " + " ".join(sys.argv), overwrite=True, view_indices=views)
        (out / "kind.txt").write_text(kind)
        print(f"{spec}: {out}")


def _load(runs: Path) -> dict:
    from verf.evaluation.runner import TestResult

    out = {}
    for folder in sorted(p for p in runs.iterdir() if (p / "results.json").is_file()):
        r = json.loads((folder / "results.json").read_text())
        kind = (folder / "kind.txt").read_text().strip()
        for variant, v in r["variants"].items():
            rows = [TestResult.from_row(row, v["methods"]) for row in v["rows"]]
            out[(folder.name, variant)] = (kind, rows)
    return out


def _signals(rows, method="verf-pnp") -> dict:
    """The gate's signals per test, from VERF-PnP's row (NaN where it was not measured). ``pnp_inliers``: the
    map-depth pose's inliers over the points it was solved from (n2 / n1, where a pose was solved: the pnp_support
    is measured then), which verf.monitors.reliability measures as ``pnp_inliers``."""
    out = {k: np.array([getattr(r.methods[method], f"map_{k}") for r in rows], float) for k in KEYS if k != "pnp_inliers"}
    n1 = np.array([r.methods[method].n1 for r in rows], float)
    n2 = np.array([r.methods[method].n2 for r in rows], float)
    with np.errstate(invalid="ignore", divide="ignore"):
        out["pnp_inliers"] = np.where(np.isfinite(out["pnp_support"]) & (n1 > 0), n2 / n1, np.nan)
    return out


def _refused(sig: dict, bounds: dict) -> np.ndarray:
    """Which tests the gate with these bounds refuses (a missing signal never refuses)."""
    n = len(next(iter(sig.values())))
    out = np.zeros(n, bool)
    for k, b in bounds.items():
        if b is not None:
            out |= np.nan_to_num(sig[k], nan=np.inf) < b
    return out


def choose(args) -> None:
    from verf.evaluation.metrics import wilson

    data = _load(args.runs)
    best = None
    for combo in itertools.product(*GRID.values()):
        bounds = dict(zip(GRID, combo))
        ok, lost, total, bad_fa, bad_refused, far_off = True, 0, 0, 0, 0, 0
        for (name, variant), (kind, rows) in data.items():
            refused = _refused(_signals(rows), bounds)
            err = np.array([r.error_over_epsilon for r in rows])
            if kind == "bad":
                bad_refused += int(refused.sum())
                for m in GATED:
                    acc = np.array([r.methods[m].accepted for r in rows]) & ~refused
                    far_off += int(np.sum(acc & (err >= 1.25)))
                    bad_fa += int(np.sum(acc & (err >= 1.0)))
            else:
                ver = np.array([r.methods["verf-fused"].verified for r in rows])
                n_lost = int(np.sum(ver & refused))
                ok &= n_lost <= 0.02 * max(int(ver.sum()), 1)
                lost += n_lost
                total += int(ver.sum())
        ok &= lost <= 0.01 * max(total, 1)
        if ok and (best is None or (far_off, bad_fa, -bad_refused, lost) < (best[5], best[3], -best[4], best[1])):
            best = (bounds, lost, total, bad_fa, bad_refused, far_off)
    table = []
    bounds = best[0] if best else {k: None for k in GRID}
    for (name, variant), (kind, rows) in sorted(data.items()):
        refused = _refused(_signals(rows), bounds)
        err = np.array([r.error_over_epsilon for r in rows])
        lab = np.array([r.label for r in rows])
        row = {"source": name, "variant": variant, "kind": kind, "tests": len(rows),
               "refused_by_gate": int(refused.sum()),
               "signals_median": {k: float(np.nanmedian(v)) for k, v in _signals(rows).items()}}
        for m in GATED:
            acc = np.array([r.methods[m].accepted for r in rows])
            ver = np.array([r.methods[m].verified for r in rows])
            for tag, a, v in (("before", acc, ver), ("after", acc & ~refused, ver & ~refused)):
                neg = ~lab
                fp = int(np.sum(a & neg))
                row[f"{m}.{tag}"] = {"accuracy": float(np.mean(a == lab)), "coverage": float(np.mean(v)),
                                     "false_accept_rate": fp / max(int(neg.sum()), 1),
                                     "false_accept_rate_ci": wilson(fp, int(neg.sum())),
                                     "accepted_at_1.25": int(np.sum(a & (err >= 1.25))),
                                     "worst_accepted": float(err[a & neg].max()) if np.any(a & neg) else None}
        table.append(row)
    out = {"command": "python " + " ".join(sys.argv), "grid": GRID, "chosen_bounds": bounds,
           "good_map_verified_tests_lost": None if best is None else best[1],
           "good_map_verified_tests": None if best is None else best[2],
           "bad_map_false_accepts_left": None if best is None else best[3],
           "bad_map_tests_refused": None if best is None else best[4],
           "bad_map_accepts_at_1.25_left": None if best is None else best[5], "sources": table}
    from verf.evaluation.provenance import input_provenance, write_results

    # current while this code and the code of the run folders it was chosen on are
    # A record of a choice: it depends on this script and the metrics it used; the runs it chose on were measured
    # before the bounds were set (the gate off), so their code is recorded, not required to be today's.
    out["selection_runs"] = [{"run": p.name, **{k: (input_provenance(p) or {}).get(k) for k in ("commit_short",
                                                                                                  "source_sha256")}}
                             for p in sorted(args.runs.iterdir()) if (p / "results.json").is_file()]
    out = write_results(RESULTS / "map_reliability.json", out, SELECTION, script=__file__)
    print(json.dumps({"chosen": bounds, "lost": out["good_map_verified_tests_lost"],
                      "of": out["good_map_verified_tests"]}))
    for row in table:
        print(row["source"], row["variant"], row["kind"], "refused", row["refused_by_gate"], row["signals_median"],
              {m: (row[f"{m}.before"]["accepted_at_1.25"], row[f"{m}.after"]["accepted_at_1.25"],
                   round(row[f"{m}.before"]["accuracy"], 3), round(row[f"{m}.after"]["accuracy"], 3)) for m in GATED})


def gated(args) -> None:
    """Copies of the run folders with the chosen bounds applied to their rows (both monitors 'cannot verify' where
    the gate refuses), for ``python -m verf.evaluation.fit_fusion``: the fusion and its conformal threshold are fitted
    over map quality, on the development sources' seed-1 tests."""
    from verf.evaluation.report import write_csv

    bounds = json.loads((RESULTS / "map_reliability.json").read_text())["chosen_bounds"]
    for (name, variant), (kind, rows) in _load(args.runs).items():
        refused = _refused(_signals(rows), bounds)
        for r, no in zip(rows, refused):
            if no:
                for m in ("verf-pnp", "verf-light"):
                    x = r.methods[m]
                    x.verified, x.accepted, x.confidence, x.reason = False, False, 0.0, "cannot verify: map unreliable"
        out = args.out / name
        out.mkdir(parents=True, exist_ok=True)
        write_csv([r.to_row() for r in rows], out / f"results_{variant}.csv")
        src = json.loads((args.runs / name / "results.json").read_text())["source"]
        (out / "results.json").write_text(json.dumps({"source": src}))
        print(f"{name} {variant}: {int(refused.sum())} of {len(rows)} refused -> {out}")


def safe(args) -> None:
    """Choose verf-fused-safe's ``safe_pnp_confidence`` on the gated seed-1 runs with the refitted calibration: the
    smallest value (least conservative) under which the pooled false-accept rate of the development sources is at
    most 1 % and none of them accepts 1.25 epsilon or more. Recorded in results/map_reliability.json."""
    import csv

    from verf.evaluation.fit_fusion import design
    from verf.monitors.fused import FusionCalibration

    cal = FusionCalibration.load(args.calibration)
    rows_by_source = {}
    for folder in sorted(p for p in args.gated.iterdir() if p.is_dir()):
        rows = []
        for f in sorted(folder.glob("results_*.csv")):
            with open(f, newline="") as fh:
                rows.extend(csv.DictReader(fh))
        rows_by_source[folder.name] = rows
    grid = [0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
    table, chosen = [], None
    for c in grid:
        fp = neg = acc_right = n = hi = 0
        per = {}
        for name, rows in rows_by_source.items():
            X, y = design(rows)
            p = np.array([cal.probability(x) for x in X])
            lv = np.array([r["verf-light.verified"] == "True" for r in rows])
            la = np.array([r["verf-light.accepted"] == "True" for r in rows])
            pv = np.array([r["verf-pnp.verified"] == "True" for r in rows])
            pa = np.array([r["verf-pnp.accepted"] == "True" for r in rows])
            pc = np.array([float(r["verf-pnp.confidence"]) for r in rows])
            err = np.array([float(r["error_over_epsilon"]) for r in rows])
            accept = pv & (~lv | (la == pa)) & (pc >= c) & (p > cal.conformal_threshold)
            per[name] = {"accuracy": float(np.mean(accept == y)), "false_accepts": int(np.sum(accept & ~y)),
                         "negatives": int(np.sum(~y)), "accepted_at_1.25": int(np.sum(accept & (err >= 1.25)))}
            fp += int(np.sum(accept & ~y))
            neg += int(np.sum(~y))
            acc_right += int(np.sum(accept == y))
            n += len(y)
            hi += int(np.sum(accept & (err >= 1.25)))
        row = {"safe_pnp_confidence": c, "pooled_false_accept_rate": fp / max(neg, 1), "pooled_accuracy": acc_right / n,
               "accepted_at_1.25": hi, "per_source": per,
               # issue 19's bar is per bad map (at most 2 %); the rule pools, so the sources over it are named here
               "sources_over_2_percent": [k for k, v in per.items() if v["false_accepts"] > 0.02 * v["negatives"]]}
        table.append(row)
        if chosen is None and row["pooled_false_accept_rate"] <= 0.01 and hi == 0:
            chosen = c
    path = RESULTS / "map_reliability.json"
    d = json.loads(path.read_text())
    from verf.monitors.fused import FusedConfig

    d["safe_operating_point"] = {"chosen_safe_pnp_confidence": chosen,
                                 "kept_safe_pnp_confidence": FusedConfig().safe_pnp_confidence,
                                 "why_kept": "where the rule leaves a choice (the same false-accept rate over a range), "
                                             "the default keeps a margin against offsets measured short on scenes "
                                             "the settings were not chosen on (issue 19: 1.5-3 % short with one pass, "
                                             "accepts at 1.0-1.1 epsilon): the smallest value on the grid whose "
                                             "bound (offset <= epsilon - z(c) 0.1 epsilon) covers the largest median "
                                             "shortfall VERF-PnP's second pass left near epsilon on a development "
                                             "source (3.8 %, room-mesh-jitter; archive/pnp_refine_r15.json); its "
                                             "cost on these runs is in the grid",
                                 "calibration": cal.to_json(),
                                 "rule": "smallest value with pooled false-accept rate <= 1 % and no accept at >= 1.25 "
                                         "epsilon, on the gated seed-1 development runs", "grid": table}
    from verf.evaluation.provenance import write_results

    d.pop("provenance", None)
    write_results(path, d, SELECTION, script=__file__)
    print(json.dumps({"chosen": chosen, "grid": [(r["safe_pnp_confidence"], round(r["pooled_accuracy"], 4),
                                                  round(r["pooled_false_accept_rate"], 4), r["accepted_at_1.25"])
                                                 for r in table]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("sources", nargs="+")
    r.add_argument("--n-tests", type=int, default=100)
    r.add_argument("--variants", nargs="+", default=["translation", "rotation"])
    r.add_argument("--runs", type=Path, default=Path("runs/reliability"))
    c = sub.add_parser("choose")
    c.add_argument("--runs", type=Path, default=Path("runs/reliability"))
    g = sub.add_parser("gated")
    g.add_argument("--runs", type=Path, default=Path("runs/reliability"))
    g.add_argument("--out", type=Path, default=Path("runs/reliability-gated"))
    f = sub.add_parser("safe")
    f.add_argument("--gated", type=Path, default=Path("runs/reliability-gated"))
    f.add_argument("--calibration", type=Path, default=None, help="default: the one shipped with verf")
    args = ap.parse_args()
    {"run": run, "choose": choose, "gated": gated, "safe": safe}[args.cmd](args)


if __name__ == "__main__":
    main()
