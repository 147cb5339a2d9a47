"""Fuzz verf's public boundary with 10^4 generated inputs and record the counts (issue 7).

The same hypothesis strategies and oracle as the CI suite (``tests/fuzz/fuzz_strategies.py``), at scale:
the three monitors' ``check()`` on generated images, poses, intrinsics, epsilon and maps; ``Intrinsics``
construction; map files (mutated mesh .npz and MPI .pt, garbage, truncations); ``verf check`` in-process via
``verf.cli.main(argv)`` and as real processes. The bar: 0 untyped exceptions, 0 non-finite numbers in any
verdict, 0 tracebacks from the CLI. Results go to ``benchmarks/results/fuzz.json``, rewritten after every
block of examples, so an interrupted run still records the largest count that finished (``complete: false``).

    .venv/bin/python benchmarks/fuzz.py [--examples 10000] [--out benchmarks/results/fuzz.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import shlex
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2

SHARES = {"monitors": 0.80, "intrinsics": 0.08, "map_files": 0.04, "cli_in_process": 0.05, "cli_process": 0.03}
"""Fraction of the examples spent on each target."""
BLOCK = 100
"""Examples per hypothesis run; the JSON is rewritten after each."""


def _load_strategies():
    path = Path(__file__).resolve().parents[1] / "tests" / "fuzz" / "fuzz_strategies.py"
    spec = importlib.util.spec_from_file_location("fuzz_strategies", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_strategies"] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--examples", type=int, default=10_000, help="total generated inputs over all targets")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "fuzz.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    warnings.simplefilter("ignore")

    from hypothesis import HealthCheck, Phase, given, seed, settings
    from hypothesis import strategies as st

    from verf.evaluation.machine import machine_info

    fz = _load_strategies()
    tally = fz.Tally()
    check_calls = {"n": 0}
    folder = Path(tempfile.mkdtemp(prefix="verf-fuzz-"))
    t0 = time.time()
    plan = {k: max(1, round(v * args.examples)) for k, v in SHARES.items()}
    done = {k: 0 for k in plan}

    def write(complete: bool) -> None:
        result = {
            "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
            "machine": machine_info(),
            "complete": complete,
            "examples_planned": plan,
            "examples_done": done,
            "examples_total": tally.examples,
            "monitor_check_calls": check_calls["n"],
            "seconds": round(time.time() - t0, 1),
            "counts": {k: v for k, v in dataclasses.asdict(tally).items() if k not in ("by_target", "problems")},
            "by_target": tally.by_target,
            "outcomes_by_target": outcomes,
            "problems": tally.problems,
            "bar": "0 untyped exceptions, 0 non-finite numbers in any verdict, 0 CLI tracebacks",
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        from verf.evaluation.provenance import ALL_CODE, write_results
        write_results(tmp, result, ALL_CODE + ("tests/fuzz",), script=__file__)
        tmp.replace(args.out)

    outcomes: dict[str, dict[str, int]] = {}

    def run(target: str, strategy, examine) -> None:
        block = 0
        fz.OUTCOMES.clear()
        while done[target] < plan[target]:
            n = min(BLOCK, plan[target] - done[target])

            @seed(args.seed * 1000 + block)
            @settings(max_examples=n, deadline=None, database=None, phases=[Phase.generate],
                      suppress_health_check=list(HealthCheck))
            @given(x=strategy)
            def one(x):
                out = fz.Outcome(problems=examine(x))
                tally.add(target, out)

            try:
                one()
            except Exception as e:  # noqa: BLE001 - a harness failure is recorded, never silently dropped
                tally.problems.setdefault("harness error", []).append(f"[{target}] {type(e).__name__}: {e}"[:2000])
                if len(tally.problems["harness error"]) > 20:
                    raise
            block += 1
            outcomes[target] = dict(sorted(fz.OUTCOMES.items()))
            done[target] = tally.by_target.get(target, {}).get("examples", 0)
            write(False)
            print(f"{time.time() - t0:7.0f} s  {target}: {done[target]}/{plan[target]}  untyped "
                  f"{tally.untyped_exceptions}  non-finite {tally.non_finite_verdicts}  cli tracebacks "
                  f"{tally.cli_tracebacks}", flush=True)

    def monitors(case):
        check_calls["n"] += 3
        return fz.examine_monitors(case)

    run("intrinsics", st.tuples(*[fz.intrinsics_fields() for _ in range(6)]), fz.examine_intrinsics)
    run("map_files", fz.map_file_cases(folder), lambda c: fz.examine_map_file(*c))
    run("cli_in_process", fz.cli_argvs(folder), fz.examine_cli)
    run("cli_process", fz.cli_argvs(folder), fz.examine_cli_process)
    run("monitors", fz.monitor_cases(), monitors)
    write(True)
    print(json.dumps({k: v for k, v in dataclasses.asdict(tally).items() if k != "problems"}, indent=1))


if __name__ == "__main__":
    main()
