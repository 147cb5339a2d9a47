"""The detail gate on clean frames: does it refuse any test of the evaluation tables?

The detail gate (``SensorGateConfig.min_detail_ratio``) refuses a sensor image with much less fine
detail than the map's render at the estimate (motion blur, defocus). It runs before anything else a
monitor does with the render, so a table changes only where it refuses a frame. This draws the very
tests `verf evaluate` draws (same seed, same sensor images, both variants) on the built-in scenes and
on LLFF photos with their learned maps, and reports the distribution of the detail ratio and how
many tests fall below the gate's bound.

    .venv/bin/python benchmarks/studies/detail_gate.py --llff fern fortress horns --n-tests 200
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=["room", "terrain"])
    ap.add_argument("--llff", nargs="*", default=["fern", "fortress", "horns"], help="maps at runs/maps/NAME.pt")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get(
        "VERF_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")))
    ap.add_argument("--n-tests", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "detail_gate.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from verf.datasets.evaluation import photo_source
    from verf.evaluation import SceneSource
    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests
    from verf.flow.classical import to_gray_u8
    from verf.monitors import SensorGateConfig
    from verf.monitors.common import detail
    from verf.scenes import build_scene

    bound = SensorGateConfig().min_detail_ratio
    sources = [(s, lambda s=s: (SceneSource(build_scene(s)), None)) for s in args.scenes]
    for name in args.llff:
        for views in ("held-out", "train"):
            sources.append((f"{name} {views}", lambda n=name, v=views: photo_source(
                str(args.data / "llff" / n), f"runs/maps/{n}.pt", v, 0.05)))
    t0 = time.time()
    out = {}
    for label, make in sources:
        source, view_indices = make()
        ratios = []
        for variant in ("translation", "rotation"):
            tests = generate_tests(source.views, source.epsilon, args.n_tests, args.seed,
                                   rotation=variant == "rotation", view_indices=view_indices)
            for t in tests:
                rng = np.random.default_rng([args.seed, t.index])  # as the evaluation runner draws it
                image = source.sensor_image(t.view, rng)
                render = source.map.render(source.intrinsics_of(t.view), t.world_from_est)
                ref = detail(to_gray_u8(render))
                ratios.append(detail(to_gray_u8(image)) / ref if ref > 0 else float("inf"))
        r = np.array(ratios)
        out[label] = {"tests": len(r), "min": float(r.min()), "p1": float(np.percentile(r, 1)),
                      "median": float(np.median(r)), "below_bound": int((r < bound).sum())}
        print(label, json.dumps(out[label]), flush=True)
    from verf.evaluation.provenance import EVALUATION, write_results
    write_results(args.out, {"command": "python benchmarks/studies/detail_gate.py " + " ".join(sys.argv[1:]),
                             "machine": machine_info(), "bound": bound, "wall_s": time.time() - t0,
                             "sources": out}, EVALUATION, script=__file__, indent=1)
    print("written", args.out)


if __name__ == "__main__":
    main()
