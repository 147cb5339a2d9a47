"""The paper's tables on the built-in scenes: 1000 tests per scene and variant, all three
methods, one parameter set. Writes each run folder under runs/bench/ and the summaries
(tables, AUROC, ECE, Brier, latency, machine, command) to benchmarks/results/scene_<name>.json.

    .venv/bin/python benchmarks/studies/scene_tables.py [--scenes room room-far terrain] [--n-tests 1000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["room", "room-far", "terrain"])
    ap.add_argument("--n-tests", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--methods", nargs="+", default=["disparity", "verf-pnp", "verf-light"])
    ap.add_argument("--variants", nargs="+", default=["translation", "rotation"])
    ap.add_argument("--runs", type=Path, default=Path("runs/bench"))
    args = ap.parse_args()

    from verf.evaluation import EvaluateConfig, MonitorSet, SceneSource, evaluate
    from verf.scenes import build_scene

    for name in args.scenes:
        t0 = time.time()
        source = SceneSource(build_scene(name))
        cfg = EvaluateConfig(n_tests=args.n_tests, seed=args.seed, workers=args.workers, variants=tuple(args.variants),
                             monitors=MonitorSet(methods=tuple(args.methods)))
        cmd = "python " + " ".join(sys.argv)
        res = evaluate(source, cfg, args.runs / name, command=cmd, overwrite=True)
        slim = {k: v for k, v in res.items() if k != "variants"}
        slim["variants"] = {var: {"summary": v["summary"], "table_markdown": v["table_markdown"]}
                            for var, v in res["variants"].items()}
        from verf.evaluation.provenance import EVALUATION, write_results
        write_results(RESULTS / f"scene_{name}.json", slim, EVALUATION, script=__file__)
        import shutil

        (RESULTS / "figures").mkdir(exist_ok=True)
        for png in (args.runs / name / "figures").glob("*.png"):
            shutil.copy(png, RESULTS / "figures" / f"{name}_{png.name}")
        for var, v in res["variants"].items():
            print(f"\n{name} / {var}:\n{v['table_text']}")
        print(f"{name}: {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
