"""Time to render one ~504x378 image with each fitted MPI map (runs/maps/<scene>.pt), one torch thread.

    .venv/bin/python benchmarks/studies/map_render_time.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["fern", "fortress", "horns"])
    ap.add_argument("--maps", type=Path, default=Path("runs/maps"))
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("VERF_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")))
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from verf.datasets import load_dataset
    from verf.evaluation.machine import machine_info
    from verf.maps.mpi import load_mpi

    out = {}
    for s in args.scenes:
        m, ds = load_mpi(args.maps / f"{s}.pt"), load_dataset(args.data / "llff" / s)
        m.render(ds.intrinsics[0], ds.world_from_cam[0])  # warm-up
        ts = []
        for i in range(args.repeats):
            t = time.perf_counter()
            m.render(ds.intrinsics[i % len(ds)], ds.world_from_cam[i % len(ds)])
            ts.append(time.perf_counter() - t)
        out[s] = {"median_s": float(np.median(ts)), "p95_s": float(np.percentile(ts, 95)), "size": list(ds.image_size[::-1])}
        print(f"{s}: median {out[s]['median_s']:.3f} s, p95 {out[s]['p95_s']:.3f} s")
    res = {"command": f"python benchmarks/studies/map_render_time.py --repeats {args.repeats}", "machine": machine_info(),
           "torch_threads": 1, "render": out}
    p = Path(__file__).resolve().parents[1] / "results" / "map_render_time.json"
    from verf.evaluation.provenance import MAPS, write_results
    write_results(p, res, MAPS + ("verf/datasets",), script=__file__)


if __name__ == "__main__":
    main()
