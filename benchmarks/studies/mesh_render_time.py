"""Where a textured-mesh render spends its time: Embree ray casting against texture shading.

504x378, one thread, the built-in room and terrain maps; the first call (building the Embree
scene, loading the compiled shading loop) is reported apart.

    .venv/bin/python benchmarks/studies/mesh_render_time.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    from verf.evaluation.machine import machine_info
    from verf.scenes import build_scene

    out = {"command": "python " + " ".join(sys.argv), "machine": machine_info(), "scenes": {}}
    for name in ("room", "terrain"):
        scene = build_scene(name)
        m, K = scene.map, scene.intrinsics
        t = time.perf_counter()
        m.render(K, scene.views[0])
        first = time.perf_counter() - t
        cast, total = [], []
        for i in range(args.repeats):
            T = scene.views[(7 * i + 1) % len(scene.views)]
            t = time.perf_counter()
            m._cast(K, T)
            cast.append(time.perf_counter() - t)
            t = time.perf_counter()
            m.render(K, T)
            total.append(time.perf_counter() - t)
        tex = m._tex
        out["scenes"][name] = {
            "first_call_s": first, "render_median_ms": 1e3 * float(np.median(total)),
            "cast_median_ms": 1e3 * float(np.median(cast)),
            "shading_median_ms": 1e3 * float(np.median(total) - np.median(cast)),
            "texture_layers": len(m.mesh.layers), "texture_mb": tex.nbytes / 2**20, "faces": int(len(m.mesh.faces)),
        }
        s = out["scenes"][name]
        print(f"{name}: render {s['render_median_ms']:.0f} ms = cast {s['cast_median_ms']:.0f} + shading "
              f"{s['shading_median_ms']:.0f} ({s['texture_layers']} layers, {s['texture_mb']:.0f} MB texture); "
              f"first call {first:.1f} s")
    from verf.evaluation.provenance import SCENES, write_results
    write_results(RESULTS / "mesh_render_time.json", out, SCENES, script=__file__)


if __name__ == "__main__":
    main()
