"""Paired A/B of a change: the same seeded protocol tests with it off (A) and on (B). Issue 22's speed levers, and
issue 19's gate bound on the map-depth pose's inlier fraction.

    .venv/bin/python benchmarks/lever_ab.py run ARM SOURCE... [--n-tests 200]    (ARM: flow or map-depth)
    .venv/bin/python benchmarks/lever_ab.py collect [--a-runs runs/bad-maps]      (writes results/lever_map_depth_ab.json)
    .venv/bin/python benchmarks/lever_ab.py collect --lever threads --a-runs runs/bad-maps-r9 --b-runs runs/bad-maps
                                                                            (writes results/lever_threads_ab.json)
    .venv/bin/python benchmarks/lever_ab.py collect --lever pnp-inliers-gate --a-runs runs/bad-maps-r10 \
        --b-runs runs/bad-maps                                               (writes results/gate_pnp_inliers_ab.json)

The gate bound is meant to change verdicts on the bad maps, so only the good maps' cells (room, terrain, fern) are
held to the rule there; its A arm, like the threads lever's, is the previous round's bad_maps.py run.

The threads lever (``verf.parallel``: the sensor gate beside the render, the forward and backward flows at
once) cannot change a verdict by design, so its A arm is a bad_maps.py run made before it (the previous round's
code, kept as runs/bad-maps-r9) and its B arm the same command's run after it; collect then also counts the tests
whose verdicts differ in any field.

The lever: ``FlowSettings.between_renders``. ``flow`` renders VERF-Light's test image and VERF-PnP's stereo partner
and tracks the render's points into them by dense flow (the paper, and verf before this lever); ``map-depth`` places
the points in 3-D by the depth the map renders at the estimate and projects them, exactly, so neither render nor
either flow is made.

SOURCEs: ``room``, ``terrain``, ``room-far`` (built-in scenes, exact truth), the bad maps of the map-reliability issue
(``room:mesh-degraded``, ``room:mesh-jitter``, ``room:mpi``, ``room:mpi-arc``), ``llff:fern:runs/maps/fern.pt``
(held-out views), ``llff:fern:runs/maps/fern-short.pt:fern-short`` (a 300-step fit: bad) and
``llff-train:fern:runs/maps/fern.pt`` (the views the MPI was fitted on). Seed 0, 200 tests per variant, both
variants, the methods of benchmarks/bad_maps.py, so a ``flow`` run (the default) of a source that bad_maps.py also
runs is the same run: ``collect`` takes A from ``--a-runs`` where ``runs/lever_ab/flow`` lacks the source.

Kept (the issue's rule) only if, in every cell (source x variant x method), McNemar's exact test finds no
difference at the 5 % level and B loses at most 1 point of accuracy.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bad_maps import METHODS  # noqa: E402  (the same methods, so a bad_maps.py run is a B arm)
from map_reliability import _source  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
RUNS = ROOT / "runs" / "lever_ab"
ARMS = ("flow", "map-depth")
SCORED = ("verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")


def source(spec: str):
    """(evaluation source, view indices, its run-folder name)."""
    if spec.startswith("llff-train:"):
        from verf.datasets.evaluation import photo_source

        name, path = spec.split(":")[1:3]
        src, views = photo_source(ROOT.parent / "shared" / "data" / "llff" / name, path, "train", 0.05)
        src.name = f"{name}-train"
        return src, views, src.name
    src, views, _ = _source(spec)
    return src, views, src.name


def run(arm: str, specs: list[str], n_tests: int) -> None:
    from verf.evaluation import EvaluateConfig, MonitorSet, evaluate
    from verf.monitors import FlowSettings, LightConfig, PnPMonitorConfig

    fs = FlowSettings(between_renders=arm)
    monitors = MonitorSet(light=LightConfig(flow=fs), pnp=PnPMonitorConfig(flow=fs), methods=METHODS)
    for spec in specs:
        src, views, name = source(spec)
        cfg = EvaluateConfig(n_tests=n_tests, seed=0, variants=("translation", "rotation"), monitors=monitors)
        out = RUNS / arm / name
        evaluate(src, cfg, out, command=f"python benchmarks/lever_ab.py run {arm} {spec} --n-tests {n_tests}",
                 overwrite=True, view_indices=views, progress=False)
        (out / "source.json").write_text(json.dumps({"spec": spec}))
        print(f"{arm} {spec}: {out}", flush=True)


def _rows(folder: Path) -> dict:
    from verf.evaluation.runner import TestResult

    r = json.loads((folder / "results.json").read_text())
    return {v: [TestResult.from_row(row, d["methods"]) for row in d["rows"]] for v, d in r["variants"].items()}


def _offset_bias(rows) -> dict:
    """Median relative error of VERF-PnP's offset length, over all tests with one and near epsilon."""
    pairs = [(r.methods["verf-pnp"].offset_norm / r.position_error - 1.0, r.error_over_epsilon) for r in rows
             if np.isfinite(r.methods["verf-pnp"].offset_norm) and r.position_error > 0]
    near = [x for x, e in pairs if 0.8 < e < 1.2]
    return {"median": float(np.median([x for x, _ in pairs])) if pairs else None, "n": len(pairs),
            "median_near_epsilon": float(np.median(near)) if near else None, "n_near": len(near)}


class Lever(NamedTuple):
    """A change under paired A/B: what it is, the results file and the commands that make it."""

    what: str
    out_name: str
    command: str
    a_is_prior_code: bool = False
    """The A arm is a run of the code before the change (recorded in the file, not held to today's code)."""
    held_sources: tuple[str, ...] | None = None
    """Only these sources' cells are held to the rule (a change meant to alter verdicts on bad maps: issue 19, every
    good-map cell within 1 point); the others are reported beside them. None: every cell."""


LEVERS = {
    "map-depth": Lever("FlowSettings.between_renders: map-depth (B) against flow (A)", "lever_map_depth_ab.json",
                       "python benchmarks/lever_ab.py run map-depth SOURCE... && python benchmarks/lever_ab.py run "
                       "flow SOURCE (those bad_maps.py does not run) && python benchmarks/lever_ab.py collect"),
    "threads": Lever("verf.parallel (the two-cores lever) on (B: this code) against the previous round's code (A)",
                     "lever_threads_ab.json",
                     "cp -r runs/bad-maps runs/bad-maps-r9 (before the lever) && python benchmarks/bad_maps.py run ... "
                     "&& python benchmarks/lever_ab.py collect --lever threads --a-runs runs/bad-maps-r9 --b-runs "
                     "runs/bad-maps", a_is_prior_code=True),
    "pnp-inliers-gate": Lever("the map-reliability gate with its bound on the map-depth pose's inlier fraction "
                              "(ReliabilityConfig.min_pnp_inliers, issue 19; B: this code) against round 10's code (A)",
                              "gate_pnp_inliers_ab.json",
                              "cp -r runs/bad-maps runs/bad-maps-r10 (before the bound) && python benchmarks/bad_maps.py "
                              "run ... && python benchmarks/lever_ab.py collect --lever pnp-inliers-gate --a-runs "
                              "runs/bad-maps-r10 --b-runs runs/bad-maps", a_is_prior_code=True,
                              held_sources=("room", "terrain", "fern")),
}


def _differing_verdicts(ta, tb) -> int:
    """Tests on which any scored method's verdict differs between the arms (acceptance, confidence or reason)."""
    return sum(any((x.methods[m].accepted, x.methods[m].confidence, x.methods[m].reason)
                   != (y.methods[m].accepted, y.methods[m].confidence, y.methods[m].reason) for m in SCORED)
               for x, y in zip(ta, tb))


def collect(a_runs: Path, lever: str = "map-depth", b_runs: Path | None = None) -> dict:
    from verf.evaluation.metrics import mcnemar, wilson
    from verf.evaluation.provenance import input_provenance, loaded_sources, write_results

    spec = LEVERS[lever]
    what, out_name, command = spec.what, spec.out_name, spec.command
    b_runs = b_runs or RUNS / "map-depth"
    cells, inputs, times, bias, differing, a_arms = [], [], {}, {}, {}, []
    for b_dir in sorted(p for p in b_runs.iterdir() if (p / "results.json").is_file()):
        a_dir = RUNS / "flow" / b_dir.name
        if lever != "map-depth" or not (a_dir / "results.json").is_file():
            a_dir = a_runs / b_dir.name
        if not (a_dir / "results.json").is_file():
            print(f"{b_dir.name}: no flow run; skipped")
            continue
        if spec.a_is_prior_code:  # A ran on the code before the lever by design: recorded, not held to today's code
            a_arms.append(input_provenance(a_dir))
            inputs.append(input_provenance(b_dir))
        else:
            inputs += [input_provenance(a_dir), input_provenance(b_dir)]
        A, B = _rows(a_dir), _rows(b_dir)
        for variant in A:
            ta, tb = A[variant], B[variant]
            assert [t.test for t in ta] == [t.test for t in tb] and all(
                abs(x.position_error - y.position_error) < 1e-12 for x, y in zip(ta, tb)), "arms drew different tests"
            labels = np.array([t.label for t in ta])
            differing.setdefault(a_dir.name, {})[variant] = _differing_verdicts(ta, tb)
            for m in SCORED:
                ok_a = np.array([t.methods[m].accepted for t in ta]) == labels
                ok_b = np.array([t.methods[m].accepted for t in tb]) == labels
                fa_a = int(np.sum([t.methods[m].accepted and not t.label for t in ta]))
                fa_b = int(np.sum([t.methods[m].accepted and not t.label for t in tb]))
                test = mcnemar(ok_a, ok_b)
                diff = 100 * (ok_b.mean() - ok_a.mean())
                cells.append({"source": a_dir.name, "variant": variant, "method": m, "tests": len(ta),
                              "accuracy_a": float(ok_a.mean()), "accuracy_b": float(ok_b.mean()),
                              "accuracy_ci_b": wilson(int(ok_b.sum()), len(ok_b)),
                              "difference_points": diff, "false_accepts_a": fa_a, "false_accepts_b": fa_b,
                              **test, "passes": test["p_value"] >= 0.05 and diff >= -1.0 - 1e-9,  # -1.0: 2 of 200
                              "held_to_rule": spec.held_sources is None or a_dir.name in spec.held_sources})
            for arm, rows in (("A", ta), ("B", tb)):
                t = [r.methods["verf-light"].t_total + r.methods["verf-pnp"].t_total for r in rows]
                times.setdefault(a_dir.name, {})[f"{variant} {arm}"] = float(np.median(t))
                bias.setdefault(a_dir.name, {})[f"{variant} {arm}"] = _offset_bias(rows)
    failing = [c for c in cells if c["held_to_rule"] and not c["passes"]]
    held = "every cell" if spec.held_sources is None else \
        f"every cell of the good maps ({', '.join(spec.held_sources)})"
    out = {"lever": what, "command": command,
           "rule": f"kept only if {held} has McNemar p >= 0.05 and B loses at most 1 point",
           "kept": not failing and bool(cells), "cells": cells, "failing_cells": failing,
           "tests_with_a_different_verdict": differing,
           **({"a_arm_provenance": a_arms, "a_arm_note": "the A arms ran on the code before the lever (their commit "
               "above), so summarise.py --check holds only the B arms to the current code"} if a_arms else {}),
           "median_seconds_light_plus_pnp_as_timed_in_the_workers": times,
           "pnp_offset_bias": bias,
           "pnp_offset_bias_definition": "VERF-PnP's (|offset| - true error) / true error: the median over the tests it "
                                         "measured an offset on, and over those between 0.8 and 1.2 epsilon (does the "
                                         "photo flow's shortening still cancel without flow between the renders?)",
           "note": "times are each monitor's own stage times summed (the shared observation counted in both), under "
                   "the evaluation's worker processes: for the ratio between arms, not a latency (check_time.json)"}
    write_results(RESULTS / out_name, out, (*loaded_sources(), "benchmarks/bad_maps.py",
                  "benchmarks/map_reliability.py"), script=__file__, inputs=inputs)
    for c in cells:
        flag = "" if c["passes"] else "   <-- fails" if c["held_to_rule"] else "   (changed; not held)"
        print(f"{c['source']:>18} {c['variant']:>11} {c['method']:>16}: {100 * c['accuracy_a']:5.1f} -> "
              f"{100 * c['accuracy_b']:5.1f}  p={c['p_value']:.3f}{flag}")
    print("kept" if out["kept"] else f"not kept: {len(failing)} failing cell(s)")
    print(f"tests with a different verdict: {sum(n for d in differing.values() for n in d.values())}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("arm", choices=ARMS)
    r.add_argument("sources", nargs="+")
    r.add_argument("--n-tests", type=int, default=200)
    c = sub.add_parser("collect")
    c.add_argument("--a-runs", type=Path, default=ROOT / "runs" / "bad-maps", help="where the A arms are")
    c.add_argument("--b-runs", type=Path, default=None, help="where the B arms are (default: runs/lever_ab/map-depth)")
    c.add_argument("--lever", choices=tuple(LEVERS), default="map-depth")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        run(args.arm, args.sources, args.n_tests)
    else:
        collect(args.a_runs, args.lever, args.b_runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
