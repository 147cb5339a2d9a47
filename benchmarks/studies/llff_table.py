"""The paper's LLFF table on real photos: about 1000 tests over fern, fortress and horns,
epsilon 0.05 (NeRF units), all methods plus VERF-Light with the true essential matrix
(to tell essential-matrix error from flow and map error), in both sensor-view protocols.

Needs the learned maps from benchmarks/map_quality.py (runs/maps/<scene>.pt, fitted
on the train views only, so one map serves both protocols: `train` draws sensor images
from the views it was fitted on, `held-out` from every 8th view it never saw).

    .venv/bin/python benchmarks/studies/llff_table.py [--n-tests 1000] [--protocols train held-out]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path


RESULTS = Path(__file__).resolve().parents[1] / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["fern", "fortress", "horns"])
    ap.add_argument("--maps", type=Path, default=Path("runs/maps"))
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("VERF_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")))
    ap.add_argument("--n-tests", type=int, default=1000, help="in all, split evenly over the scenes")
    ap.add_argument("--protocols", nargs="+", default=["train", "held-out"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--runs", type=Path, default=Path("runs/bench/llff"))
    args = ap.parse_args()

    from verf.datasets.evaluation import photo_source
    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests
    from verf.evaluation.report import plot_confidence, summarise_rows, table_markdown, table_text, write_csv
    from verf.evaluation.runner import MonitorSet, run_tests

    methods = ("disparity", "verf-pnp", "verf-light", "verf-light-true-e")
    for protocol in args.protocols:
        t0 = time.time()
        rows: list = []  # TestResult, numbered over all scenes
        scene_of: list[str] = []
        per_scene = {}
        for k, scene in enumerate(args.scenes):
            n = args.n_tests // len(args.scenes) + (1 if k < args.n_tests % len(args.scenes) else 0)
            src, views = photo_source(args.data / "llff" / scene, args.maps / f"{scene}.pt", protocol, 0.05)
            tests = generate_tests(src.views, src.epsilon, n, seed=args.seed + k, view_indices=views)
            scene_rows = run_tests(src, tests, MonitorSet(methods=methods), args.seed + k, args.workers,
                                   desc=f"{scene} {protocol}")
            for r in scene_rows:
                r.test = len(rows) + r.test
            scene_of += [scene] * len(scene_rows)
            per_scene[scene] = summarise_rows(scene_rows)
            rows.extend(scene_rows)
        summary = summarise_rows(rows)
        out = args.runs / protocol
        if out.exists():
            shutil.rmtree(out)
        (out / "figures").mkdir(parents=True)
        write_csv([{**r.to_row(), "scene": s} for r, s in zip(rows, scene_of)], out / "results.csv")
        fig = out / "figures" / "confidence.png"
        plot_confidence(rows, 0.05, "NeRF units", fig, f"LLFF ({', '.join(args.scenes)}), {protocol} views, {len(rows)} tests")
        (RESULTS / "figures").mkdir(parents=True, exist_ok=True)
        shutil.copy(fig, RESULTS / "figures" / f"llff_{protocol}_confidence.png")
        res = {"command": "python " + " ".join(sys.argv), "machine": machine_info(), "protocol": protocol,
               "scenes": args.scenes, "maps": str(args.maps), "wall_seconds": time.time() - t0,
               "variants": {"translation": {"summary": summary, "table_markdown": table_markdown(summary)}},
               "per_scene": {s: {m: {"accuracy": v["accuracy"], "n": v["n"]} for m, v in ps.items()} for s, ps in per_scene.items()}}
        from verf.evaluation.provenance import EVALUATION, write_results
        write_results(RESULTS / f"llff_{protocol}.json", res, EVALUATION, script=__file__)
        print(f"\nLLFF, {protocol} views:\n{table_text(summary)}")
        for s, ps in res["per_scene"].items():
            print(f"  {s}: " + ", ".join(f"{m} {100 * v['accuracy']:.1f} %" for m, v in ps.items()))


if __name__ == "__main__":
    main()
