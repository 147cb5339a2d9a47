"""Which dense flow for the monitor: DIS presets and Farneback, measured.

End-point error against the exact flow of the room and terrain scenes (from the
rendered depth and the known poses), at good-features-to-track points of the map
render, between a map render at the estimate and a degraded sensor photo of the
world; offsets of 0-2 epsilon. Plus time per 504x378 flow.

    .venv/bin/python benchmarks/studies/flow_backends.py [--pairs 40]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40, help="image pairs per scene")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "flow_backends.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    from verf.evaluation.machine import machine_info
    from verf.flow import DISConfig, DISFlow, FarnebackFlow, FeatureConfig, good_features, sample_flow
    from verf.poses import project
    from verf.scenes import build_scene

    backends = {"dis-ultrafast": DISFlow(DISConfig("ultrafast")), "dis-fast": DISFlow(DISConfig("fast")),
                "dis-medium": DISFlow(DISConfig("medium")), "farneback": FarnebackFlow()}
    rng = np.random.default_rng(0)
    stats = {k: {"epe": [], "t": []} for k in backends}
    for name in ("room", "terrain"):
        sc = build_scene(name)
        K = sc.intrinsics.K
        for i in range(args.pairs):
            T_gt = sc.views[rng.integers(len(sc.views))]
            d = rng.normal(size=3)
            T_est = T_gt.copy()
            T_est[:3, 3] += rng.uniform(0, 2) * sc.epsilon * d / np.linalg.norm(d)
            I_est = sc.map.render(sc.intrinsics, T_est)
            depth = sc.map.render_depth(sc.intrinsics, T_est)
            I_gt = sc.sensor_image(T_gt, rng)
            pts = good_features(I_est, FeatureConfig())
            z = depth[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
            ok = np.isfinite(z)
            pts, z = pts[ok], z[ok]
            rays = np.column_stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pts))])
            Xw = (rays * z[:, None]) @ T_est[:3, :3].T + T_est[:3, 3]
            uv_gt, zz = project(K, T_gt, Xw)
            for k, b in backends.items():
                t0 = time.perf_counter()
                f = b.flow(I_est, I_gt)
                stats[k]["t"].append(time.perf_counter() - t0)
                est = pts + sample_flow(f, pts)
                stats[k]["epe"].extend(np.linalg.norm(est - uv_gt, axis=1).tolist())
    summary = {k: {"epe_median_px": float(np.median(v["epe"])), "epe_p90_px": float(np.percentile(v["epe"], 90)),
                   "outliers_over_3px": float(np.mean(np.asarray(v["epe"]) > 3)), "median_ms": 1e3 * float(np.median(v["t"]))}
               for k, v in stats.items()}
    out = {"command": f"python benchmarks/studies/flow_backends.py --pairs {args.pairs}", "machine": machine_info(),
           "setup": "map render at the estimate -> degraded sensor photo at the truth, offsets 0-2 eps, room + terrain",
           "results": summary}
    from verf.evaluation.provenance import FLOW, SCENES, write_results
    write_results(args.out, out, FLOW + SCENES, script=__file__)
    for k, s in summary.items():
        print(f"{k:<14} EPE median {s['epe_median_px']:.3f} px, p90 {s['epe_p90_px']:.3f} px, "
              f">3px {100 * s['outliers_over_3px']:.1f} %, {s['median_ms']:.1f} ms")


if __name__ == "__main__":
    main()
