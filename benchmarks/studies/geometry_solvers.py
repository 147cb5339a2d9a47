"""poselib against OpenCV USAC for the 5-point essential matrix, and poselib against
OpenCV solvePnPRansac for PnP, on synthetic correspondences with noise and outliers.

Scenes like the monitor's: points 3-8 units deep, a camera offset of 0.05-0.2 units
(so the baseline is small against depth), up to 1 deg of rotation, 0.5 px noise,
25 % outliers. Reports the median/p90 direction error (deg) and time per solve.

    .venv/bin/python benchmarks/studies/geometry_solvers.py [--trials 300]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "geometry_solvers.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    from verf.camera import Intrinsics
    from verf.evaluation.machine import machine_info
    from verf.geometry import EssentialConfig, PnPConfig, estimate_relative_pose, solve_pnp
    from verf.poses import axis_angle

    cam = Intrinsics(400.0, 400.0, 250.3, 190.1, 504, 378)
    K = cam.K

    def proj(X, R=np.eye(3), t=np.zeros(3)):
        Xc = X @ R.T + t
        return Xc[:, :2] / Xc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]

    rng = np.random.default_rng(0)
    res = {f"essential/{b}": {"err": [], "t": [], "fail": 0} for b in ("poselib", "opencv")}
    res |= {f"pnp/{b}": {"err": [], "t": [], "fail": 0} for b in ("poselib", "opencv")}
    for _ in range(args.trials):
        n = 300
        X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)])
        R = axis_angle(rng.normal(size=3), np.radians(rng.uniform(0, 1)))
        c = rng.normal(size=3)
        c *= rng.uniform(0.05, 0.2) / np.linalg.norm(c)
        t = -R @ c
        p1 = proj(X)
        p2 = proj(X, R, t) + rng.normal(0, 0.5, (n, 2))
        out = rng.random(n) < 0.25
        p2[out] += rng.uniform(-40, 40, (out.sum(), 2))
        for b in ("poselib", "opencv"):
            t0 = time.perf_counter()
            rel = estimate_relative_pose(p1, p2, cam, cam, EssentialConfig(backend=b))
            res[f"essential/{b}"]["t"].append(time.perf_counter() - t0)
            if rel is None:
                res[f"essential/{b}"]["fail"] += 1
                continue
            res[f"essential/{b}"]["err"].append(np.degrees(np.arccos(np.clip(rel.centre2_in_cam1 @ c / np.linalg.norm(c), -1, 1))))
            t0 = time.perf_counter()
            sol = solve_pnp(X, p2, cam, PnPConfig(backend=b))
            res[f"pnp/{b}"]["t"].append(time.perf_counter() - t0)
            if sol is None:
                res[f"pnp/{b}"]["fail"] += 1
                continue
            c_hat = -sol.R.T @ sol.t
            res[f"pnp/{b}"]["err"].append(float(np.linalg.norm(c_hat - c) / np.linalg.norm(c)))
    summary = {}
    for k, v in res.items():
        e = np.asarray(v["err"])
        unit = "deg" if k.startswith("essential") else "relative offset error"
        summary[k] = {"unit": unit, "median_err": float(np.median(e)), "p90_err": float(np.percentile(e, 90)),
                      "failures": v["fail"], "median_ms": 1e3 * float(np.median(v["t"]))}
    out = {"command": f"python benchmarks/studies/geometry_solvers.py --trials {args.trials}", "machine": machine_info(),
           "setup": "300 points, depth 3-8, offset 0.05-0.2, rotation <= 1 deg, 0.5 px noise, 25 % outliers",
           "results": summary}
    from verf.evaluation.provenance import GEOMETRY, write_results
    write_results(args.out, out, GEOMETRY, script=__file__)
    for k, s in summary.items():
        print(f"{k:<18} median {s['median_err']:.4f}  p90 {s['p90_err']:.4f} ({s['unit']})  fail {s['failures']}  {s['median_ms']:.1f} ms")


if __name__ == "__main__":
    main()
