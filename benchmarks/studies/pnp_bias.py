"""Where VERF-PnP's offset bias comes from: the PnP pose, or the rotation it trades for translation.

For protocol tests on LLFF held-out views (learned map; ``--sensor-views train`` for the map's training views,
where a setting can be tried without looking at the held-out ones), each test's observation and its map-depth
pose (the rendered stereo pair, triangulation and PnP that VERF-PnP and VERF-Light share) are made
once. The estimated offset (the sensor camera's centre in the estimate's frame) is then taken

- from the PnP pose (VERF-PnP's offset), and
- from the same 3-D points and PnP inliers with the rotation fixed to the true one and only the
  translation solved (linear least squares on the reprojection equations).

It also reports the parallax slope (``parallax_slope``): how much of the depth-dependent part of the
sensor flow that the triangulated points and the true pose predict is in the measured flow. With
the paper's stereo pair (to the right) it is 0.97 on fern (PnP's inliers): the flow smooths parallax away, and
PnP explains the rest of the image motion with a rotation, which shortens the offset.

If the second has no bias while the first does, the bias is the rotation-translation trade of PnP
over a small baseline and narrow field of view, not the flow or the map's depth. Reported per
variant: the median relative error of the offset length, over all tests with an error above 0.3
epsilon and within 0.8-1.2 epsilon, and the rotation error of the PnP pose.

    .venv/bin/python benchmarks/studies/pnp_bias.py ../shared/data/llff/fern runs/maps/fern.pt --n-tests 100
    .venv/bin/python benchmarks/studies/pnp_bias.py ../shared/data/llff/fern runs/maps/fern.pt --n-tests 100 \
        --partner right --baseline-factor 2 --out benchmarks/results/pnp_bias_fern_right.json
    .venv/bin/python benchmarks/studies/pnp_bias.py ../shared/data/llff/fern runs/maps/fern.pt --n-tests 100 \
        --sensor-views train --dis-alpha 10 --out benchmarks/results/pnp_bias_fern_train_alpha10.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def translation_given_rotation(R: np.ndarray, X: np.ndarray, x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """t minimising the algebraic reprojection error of x ~ K (R X + t) for a known R (3 linear unknowns)."""
    a = (x[:, 0] - K[0, 2]) / K[0, 0]
    b = (x[:, 1] - K[1, 2]) / K[1, 1]
    Y = X @ R.T
    # a (Y_z + t_z) = Y_x + t_x  and  b (Y_z + t_z) = Y_y + t_y
    A = np.zeros((2 * len(X), 3))
    A[0::2, 0], A[0::2, 2] = 1.0, -a
    A[1::2, 1], A[1::2, 2] = 1.0, -b
    rhs = np.empty(2 * len(X))
    rhs[0::2] = a * Y[:, 2] - Y[:, 0]
    rhs[1::2] = b * Y[:, 2] - Y[:, 1]
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def parallax_slope(X: np.ndarray, x_ref: np.ndarray, x: np.ndarray, R: np.ndarray, t: np.ndarray,
                   K: np.ndarray) -> float:
    """How much of the parallax the true pose predicts from the triangulated points the measured flow shows.

    Displacements render -> sensor, measured (x - x_ref) and predicted (pi(K (R X + t)) - x_ref), are taken
    about their means (the mean is what a rotation can also explain); the slope of measured on predicted is 1
    when the flow keeps the depth-dependent part, below 1 when it smooths it away.
    """
    from verf.poses import invert, make_pose, project

    pred = project(K, invert(make_pose(R, t)), X)[0] - x_ref  # X in the estimate's frame; (R, t) = gt_from_est
    meas = x - x_ref
    pc, mc = pred - pred.mean(0), meas - meas.mean(0)
    return float((pc * mc).sum() / max((pc * pc).sum(), 1e-12))


def summary(rel: list[tuple[float, float]]) -> dict:
    r = np.array(rel)
    if r.size == 0:
        return {"n": 0}
    near = r[(r[:, 0] >= 0.8) & (r[:, 0] <= 1.2), 1]
    return {"n": len(r), "median_relative_error": float(np.median(r[:, 1])),
            "median_relative_error_near_epsilon": float(np.median(near)) if near.size else None, "n_near": int(near.size),
            "median_abs_relative_error": float(np.median(np.abs(r[:, 1])))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("map")
    ap.add_argument("--n-tests", type=int, default=100, help="tests per variant (translation, rotation)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--partner", choices=("offset", "right"), default=None,
                    help="where the stereo partner is rendered (default: VERF-PnP's own setting, offset)")
    ap.add_argument("--baseline-factor", type=float, default=None,
                    help="stereo baseline in epsilon (default: VERF-PnP's own setting)")
    ap.add_argument("--sensor", choices=("photo", "render"), default="photo",
                    help="render: the map's own render at the true pose replaces the photo (rules out the map's "
                         "geometry and the photo's appearance as the cause)")
    ap.add_argument("--dis-alpha", type=float, default=None,
                    help="DIS variational smoothness weight for every flow (default: the preset's, 20)")
    ap.add_argument("--sensor-views", choices=("held-out", "train"), default="held-out",
                    help="as in verf evaluate: held-out (index %% 8 == 0, never fitted) or the map's training views "
                         "(where a monitor setting may be chosen without looking at the held-out ones)")
    ap.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/pnp_bias_NAME.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from verf.datasets.evaluation import photo_source
    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests
    from verf.monitors import VerfPnP
    from verf.monitors.base import Stopwatch
    from verf.monitors.stereo import map_depth_pose
    from verf.poses import rotation_angle_deg

    from dataclasses import replace

    from verf.monitors.pnp import PnPMonitorConfig

    source, views = photo_source(args.dataset, args.map, args.sensor_views, 0.05)
    cfg = PnPMonitorConfig()
    changes = {k: v for k, v in (("partner", args.partner), ("baseline_factor", args.baseline_factor)) if v is not None}
    cfg = replace(cfg, stereo=replace(cfg.stereo, **changes))
    if args.dis_alpha is not None:
        flow = cfg.flow
        cfg = replace(cfg, flow=replace(flow, backend=replace(flow.backend, variational_alpha=args.dis_alpha),
                                        render_backend=replace(flow.render_backend, variational_alpha=args.dis_alpha)))
    pnp = VerfPnP(cfg)
    t0 = time.time()
    out: dict = {}
    for variant in ("translation", "rotation"):
        tests = generate_tests(source.views, source.epsilon, args.n_tests, args.seed, rotation=variant == "rotation",
                               view_indices=views)
        rel = {"pnp": [], "true-rotation": []}
        rot_err, slopes = [], []
        for t in tests:
            if t.position_error < 0.3 * t.epsilon:
                continue
            rng = np.random.default_rng([args.seed, t.index])
            intr = source.intrinsics_of(t.view)
            image = source.map.render(intr, t.world_from_gt) if args.sensor == "render" else source.sensor_image(t.view, rng)
            obs = pnp.observe(image, t.world_from_est, intr, source.epsilon, source.map)
            if obs.failure is not None:
                continue
            depth = map_depth_pose(obs, source.map, pnp.render_flow, pnp.config.stereo, Stopwatch())
            sol = depth.solution
            if sol is None or sol.inliers.sum() < 12:
                continue
            gt_from_est = np.linalg.inv(t.world_from_gt) @ t.world_from_est
            X, x = depth.points3d[depth.valid][sol.inliers], obs.points_sensor[depth.valid][sol.inliers]
            R_true = gt_from_est[:3, :3]
            t_true_r = translation_given_rotation(R_true, X, x, intr.K)
            e = t.position_error / t.epsilon
            for name, (R, tt) in (("pnp", (sol.R, sol.t)), ("true-rotation", (R_true, t_true_r))):
                d = float(np.linalg.norm(-R.T @ tt))
                rel[name].append((e, (d - t.position_error) / t.position_error))
            rot_err.append(rotation_angle_deg(sol.R @ R_true.T))
            slopes.append(parallax_slope(X, obs.points[depth.valid][sol.inliers], x, R_true, gt_from_est[:3, 3], intr.K))
        out[variant] = {name: summary(v) for name, v in rel.items()}
        out[variant]["pnp_rotation_error_deg_median"] = float(np.median(rot_err)) if rot_err else None
        out[variant]["parallax_slope_median"] = float(np.median(slopes)) if slopes else None
        print(variant, json.dumps(out[variant]), flush=True)
    path = args.out or Path(__file__).resolve().parents[1] / "results" / f"pnp_bias_{Path(args.dataset).name}.json"
    from verf.evaluation.provenance import EVALUATION, write_results
    write_results(path, {"command": "python benchmarks/studies/pnp_bias.py " + " ".join(sys.argv[1:]),
                         "machine": machine_info(), "stereo": repr(cfg.stereo), "flow": repr(cfg.flow), "sensor_views": args.sensor_views, "wall_s": time.time() - t0, "variants": out},
                  EVALUATION, script=__file__, indent=1)
    print("written", path)


if __name__ == "__main__":
    main()
