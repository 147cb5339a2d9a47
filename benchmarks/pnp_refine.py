"""A probe for issue 19's short offsets: VERF-PnP measured a second time, from its own corrected pose, near epsilon.

VERF-PnP's offsets come out a few percent short near epsilon (round 6's study; 3.5 % on fern), and on unseen captures
that made verf accept estimates 1.0-1.1 epsilon off. Dense flow smooths away part of the parallax between the photo
and the render, and the shortfall grows with the offset. Measured again from the corrected pose, the photo and the
new render are nearly aligned, so the second offset (the residual) is short by the same fraction of a much smaller
length. The total, from the estimate to the second corrected pose, should then be unbiased.

The paired A/B of VERF-PnP's second pass (``PnPMonitorConfig.refine_band``). For every protocol test it runs
``VerfPnP`` as verf runs it: at the estimate (pass 1, the one-pass verdict), and where pass 1 verified with an offset
in the band, again at pass 1's corrected pose (pass 2). The refined offset is the distance from the estimate to pass
2's corrected pose, and its confidence uses pass 1's sigma. Where pass 2 does not verify, pass 1's verdict stands. The
verdict records pass 1's confidence, offset and time (``extras["pass_2"]``), so both arms come from one check. Both
are scored at VERF-PnP's cut-off (0.5) and at the safe operating point's bound on VERF-PnP
(``FusedConfig.safe_pnp_confidence``: 0.8 when pnp_refine_r15.json was measured, 0.7 since), on the same seeded tests,
with McNemar's test.

    .venv/bin/python benchmarks/pnp_refine.py room terrain llff:fern:runs/maps/fern.pt \
        llff:fortress:runs/maps/fortress.pt room:mesh-jitter llff:horns:runs/maps/horns.pt --n-tests 200 --seed 1

Seed 1 (development tests) for every source; horns is a test scene, scored once here after the probe was written.
Writes runs/pnp_refine/SOURCE_VARIANT.jsonl (one row per test) and benchmarks/results/pnp_refine.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from map_reliability import _source  # noqa: E402  (the sources of the bad-map and reliability benchmarks)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
RUNS = ROOT / "runs" / "pnp_refine"


def _cutoffs() -> dict[str, float]:
    from verf.monitors.fused import FusedConfig

    safe = FusedConfig().safe_pnp_confidence
    return {"verf-pnp (0.5)": 0.5, f"safe bound ({safe:g})": safe}


def _row(test, pnp, src, seed: int) -> dict:
    """One test through VERF-PnP as verf runs it (two passes near epsilon); pass 1's verdict is the one its
    ``extras["pass_2"]`` records, so both arms come from the same check of the same photo."""
    eps = test.epsilon
    rng = np.random.default_rng([seed, test.index])  # as verf.evaluation.runner draws the sensor noise
    image = src.sensor_image(test.view, rng)
    K = src.intrinsics_of(test.view)
    t0 = time.perf_counter()
    v = pnp.check(image, test.world_from_est, K, eps, src.map)
    t = time.perf_counter() - t0
    p2 = v.extras.get("pass_2")
    row = {"test": test.index, "error_over_epsilon": test.position_error / eps, "label": bool(test.label),
           "verified": bool(v.verified), "confidence_2": float(v.confidence), "t_1": t, "t_2": 0.0,
           "confidence_1": float(v.confidence), "offset_1": None, "offset_2": None, "pass_2": "not needed"}
    if v.verified and v.offset_norm is not None:
        row["offset_1"] = row["offset_2"] = v.offset_norm / eps
    if p2 is None:
        return row
    row.update(confidence_1=float(p2["first_confidence"]), offset_1=p2["first_offset_over_epsilon"],
               t_1=float(p2["first_seconds"]), t_2=t - float(p2["first_seconds"]))
    if p2["ran"]:
        row.update(offset_2=p2["second_offset_over_epsilon"], pass_2="ran")
    else:
        row.update(offset_2=None, pass_2="did not verify: pass 1 stands")
    return row


def run_source(spec: str, n_tests: int, seed: int) -> dict:
    from verf.evaluation.protocol import generate_tests
    from verf.monitors.pnp import PnPMonitorConfig, VerfPnP

    src, views, kind = _source(spec)
    pnp = VerfPnP(PnPMonitorConfig())  # the default: two passes in the band
    out = {"spec": spec, "kind": kind, "variants": {}}
    RUNS.mkdir(parents=True, exist_ok=True)
    for variant in ("translation", "rotation"):
        tests = generate_tests(src.views, src.epsilon, n_tests, seed, rotation=variant == "rotation", view_indices=views)
        rows = []
        path = RUNS / f"{src.name}_{variant}.jsonl"
        with open(path, "w") as f:
            for i, t in enumerate(tests):
                rows.append(_row(t, pnp, src, seed))
                f.write(json.dumps(rows[-1]) + "\n")
                if (i + 1) % 50 == 0:
                    print(f"{src.name} {variant}: {i + 1}/{len(tests)}", file=sys.stderr, flush=True)
        out["variants"][variant] = score(rows)
    return src.name, out


def score(rows: list[dict]) -> dict:
    from verf.evaluation.metrics import false_accepts_by_band, mcnemar, wilson

    lab = np.array([r["label"] for r in rows])
    err = np.array([r["error_over_epsilon"] for r in rows])
    ver = np.array([r["verified"] for r in rows])
    out = {"tests": len(rows), "coverage": float(ver.mean()),
           "pass_2_ran": int(sum(r["pass_2"] == "ran" for r in rows)),
           "pass_2_did_not_verify": int(sum(r["pass_2"].startswith("did not") for r in rows)),
           "mean_check_s": {"pass 1": float(np.mean([r["t_1"] for r in rows])),
                            "pass 1 + pass 2": float(np.mean([r["t_1"] + r["t_2"] for r in rows]))}}
    near = [r for r in rows if r["pass_2"] == "ran" and 0.8 <= r["error_over_epsilon"] <= 1.2]
    out["offset_over_truth_median_0.8_1.2_eps"] = {
        "tests": len(near),
        "pass 1": float(np.median([r["offset_1"] / r["error_over_epsilon"] for r in near])) if near else None,
        "pass 2": float(np.median([r["offset_2"] / r["error_over_epsilon"] for r in near])) if near else None}
    for name, cut in _cutoffs().items():
        cell = {}
        right = {}
        for arm, key in (("pass 1", "confidence_1"), ("pass 2", "confidence_2")):
            acc = ver & (np.array([r[key] for r in rows]) >= cut)
            right[arm] = acc == lab
            k_fa, n_over = int(np.sum(acc & ~lab)), int(np.sum(~lab))
            cell[arm] = {"accuracy": float(right[arm].mean()), "accuracy_ci": wilson(int(right[arm].sum()), len(rows)),
                         "false_accepts": k_fa, "over_epsilon": n_over,
                         "false_accept_rate_ci": wilson(k_fa, n_over), **false_accepts_by_band(err, acc)}
        cell["mcnemar"] = mcnemar(right["pass 1"], right["pass 2"])
        out[name] = cell
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sources", nargs="+")
    ap.add_argument("--n-tests", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    from verf.evaluation.machine import machine_info
    from verf.monitors.pnp import PnPMonitorConfig
    from verf.evaluation.provenance import loaded_sources, write_results

    t0 = time.time()
    sources = {}
    for spec in args.sources:
        name, entry = run_source(spec, args.n_tests, args.seed)
        sources[name] = entry
        print(f"{name}: done ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    out = {"command": "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
           "what": "VERF-PnP at the estimate (pass 1, the one-pass verdict) and, where pass 1 measured an offset in "
                   "PnPMonitorConfig.refine_band, again from pass 1's corrected pose (pass 2, verf's default: the "
                   "offset from the estimate to pass 2's corrected pose), both from the same check",
           "seed": args.seed, "n_tests_per_variant": args.n_tests, "gate_epsilon": list(PnPMonitorConfig().refine_band),
           "machine": machine_info(), "wall_s": time.time() - t0, "sources": sources}
    write_results(RESULTS / "pnp_refine.json", out, loaded_sources(), script=__file__)
    print(f"wrote {RESULTS / 'pnp_refine.json'}")


if __name__ == "__main__":
    main()
