"""Where VERF-Light's errors on LLFF come from: its essential matrix, estimated several ways.

For protocol tests on LLFF held-out views (learned map), each test's observation (render at the
estimate, forward-backward-consistent points) is computed once, then VERF-Light decides with each
relative-pose estimator in turn: poselib with other settings, a rotation-model test, the true E
(the paper's study), and with --depth-rotation the rotation from the map's depth (VERF-Light's
default since round 4), that pose's own direction, and the true rotation. "default" is the
essential matrix with poselib's default settings (rotation_from="essential"). It reports accuracy, the direction error of the test render, and the
rotation error of E, per estimator.

    .venv/bin/python benchmarks/studies/essential_study.py ../shared/data/llff/fern runs/maps/fern.pt --n-tests 60
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from verf.geometry import EssentialConfig, relative_pose_given_rotation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="an LLFF scene folder, or scene:NAME for a built-in scene (room, terrain)")
    ap.add_argument("map", nargs="?", help="the learned map, for an LLFF scene")
    ap.add_argument("--n-tests", type=int, default=60, help="tests per variant (translation, rotation)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", default=None, help="run only these settings (and the true E)")
    ap.add_argument("--depth-rotation", action="store_true",
                    help="also decide with the rotation from the map's depth (VERF-Light's default), that pose's own "
                         "direction, and the true rotation")
    ap.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/essential_study_NAME.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from verf.datasets.evaluation import photo_source
    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests
    from verf.monitors import LightConfig, VerfLight
    from verf.geometry import estimate_relative_pose
    from verf.monitors.base import Stopwatch
    from verf.monitors.stereo import StereoPnPConfig, map_depth_pose
    from verf.poses import make_pose
    from verf.monitors.light import known_relative_pose

    if args.dataset.startswith("scene:"):
        from verf.evaluation import SceneSource
        from verf.scenes import build_scene

        source, views = SceneSource(build_scene(args.dataset[6:])), None
    else:
        source, views = photo_source(args.dataset, args.map, "held-out", 0.05)
    base = EssentialConfig()
    # name: the essential-matrix settings VERF-Light runs with (everything else at its defaults)
    settings = {
        "default": base,
        "threshold-0.5": replace(base, threshold_px=0.5),
        "threshold-2": replace(base, threshold_px=2.0),
        "min-iter-1000": replace(base, ransac={**base.ransac, "min_iterations": 1000, "max_iterations": 10000}),
        "bundle-cauchy": replace(base, bundle={"loss_type": "CAUCHY"}),
        "bundle-huber": replace(base, bundle={"loss_type": "HUBER", "loss_scale": 1.0}),
        "bundle-trivial": replace(base, bundle={"loss_type": "TRIVIAL"}),
        "seed-1": replace(base, ransac={**base.ransac, "seed": 1}),
    }
    # Beyond the essential matrix's own settings: VERF-Light's rotation-model test (LightConfig.rotation_significance)
    selection = {"no-rotation-unless-significant-0.01": 0.01, "no-rotation-unless-significant-0.001": 0.001}
    cfg = LightConfig(rotation_from="essential")  # each estimator below is injected; the essential matrix is the baseline
    light = VerfLight(cfg)
    estimators = {name: (lambda p1, p2, intr, c=c: estimate_relative_pose(p1, p2, intr, intr, c))
                  for name, c in settings.items()}
    for name, level in selection.items():
        estimators[name] = VerfLight(replace(cfg, rotation_significance=level), flow=light.flow).essential_relative_pose
    if args.only:
        estimators = {k: v for k, v in estimators.items() if k in args.only}
    rows = []
    t0 = time.time()
    for variant in ("translation", "rotation"):
        tests = generate_tests(source.views, source.epsilon, args.n_tests, args.seed, rotation=variant == "rotation",
                               view_indices=views)
        for t in tests:
            rng = np.random.default_rng([args.seed, t.index])
            intr = source.intrinsics_of(t.view)
            img = source.sensor_image(t.view, rng)
            obs = light.observe(img, t.world_from_est, intr, source.epsilon, source.map)
            gt_from_est = np.linalg.inv(t.world_from_gt) @ t.world_from_est
            true_dir = t.world_from_gt[:3, 3] - t.world_from_est[:3, 3]
            true_dir = true_dir / np.linalg.norm(true_dir)
            row = {"variant": variant, "test": t.index, "err_over_eps": t.position_error / t.epsilon, "label": bool(t.label)}
            ests = dict(estimators, **{"true-E": known_relative_pose(gt_from_est, cfg.essential.threshold_px)})
            if args.depth_rotation:
                # Beyond E: the rotation from the pose VERF-Light's default takes from the map's depth (the PnP pose
                # of a rendered stereo pair) with the direction fitted for it (map-depth, the monitor's default), or
                # that pose's own direction (map-depth-pose), or the true rotation (true-R, the ceiling).
                sol = None if obs.failure is not None else map_depth_pose(obs, source.map, light.render_flow,
                                                                         StereoPnPConfig(), Stopwatch()).solution
                ests["true-R"] = (lambda p1, p2, intr, R=gt_from_est[:3, :3]: relative_pose_given_rotation(
                    R, p1, p2, intr, cfg.essential.threshold_px))
                ests["map-depth"] = ests["map-depth-pose"] = None  # no PnP pose: VERF-Light's own E
                if sol is not None:
                    ests["map-depth"] = (lambda p1, p2, intr, R=sol.R: relative_pose_given_rotation(
                        R, p1, p2, intr, cfg.essential.threshold_px))
                    ests["map-depth-pose"] = known_relative_pose(make_pose(sol.R, sol.t), cfg.essential.threshold_px)
            seen: dict = {}  # estimators that agree give one verdict: render the test image once
            for name, est in ests.items():
                rel = (est or light.essential_relative_pose)(obs.points, obs.points_sensor, intr) if obs.failure is None else None
                key = None if rel is None else (rel.R.round(12).tobytes(), rel.t.round(12).tobytes(), rel.inliers.tobytes())
                if key is None or key not in seen:
                    m = VerfLight(cfg, flow=light.flow, relative_pose=lambda *a, rel=rel: rel)
                    v = m.assess(obs, source.map)
                    if key is not None:
                        seen[key] = v
                else:
                    v = seen[key]
                d = v.direction_world
                row[name] = {"verified": v.verified, "accepted": v.accepted, "q": v.confidence,
                             "dir_err_deg": None if d is None else float(np.degrees(np.arccos(np.clip(np.dot(d, true_dir), -1, 1)))),
                             "rot_deg": v.rotation_error_deg, "n_inliers": v.n_inliers}
            rows.append(row)
            print(variant, t.index, f"{row['err_over_eps']:.2f}", row["label"],
                  " ".join(f"{n}:{int(row[n]['accepted'])}{'' if row[n]['verified'] else '?'}" for n in ests), flush=True)
    summary = {}
    for name in list(estimators) + ["true-E"] + (["true-R", "map-depth", "map-depth-pose"] if args.depth_rotation else []):  # noqa: B007
        acc = np.mean([r[name]["accepted"] == r["label"] for r in rows])
        cov = np.mean([r[name]["verified"] for r in rows])
        de = [r[name]["dir_err_deg"] for r in rows if r[name]["dir_err_deg"] is not None and r["err_over_eps"] > 0.5]
        summary[name] = {"accuracy": float(acc), "coverage": float(cov),
                         "dir_err_median_deg": float(np.median(de)) if de else None,
                         "fp": int(sum(r[name]["accepted"] and not r["label"] for r in rows)),
                         "fn": int(sum((not r[name]["accepted"]) and r["label"] for r in rows))}
        print(name, summary[name])
    out = args.out if args.out else Path(__file__).resolve().parents[1] / "results" / f"essential_study_{Path(args.dataset).name.replace('scene:', '')}.json"
    from verf.evaluation.provenance import EVALUATION, write_results
    write_results(out, {"command": "python benchmarks/studies/essential_study.py " + " ".join(sys.argv[1:]), "machine": machine_info(), "load": os.getloadavg(),
        "wall_s": time.time() - t0, "summary": summary, "rows": rows}, EVALUATION, script=__file__, indent=1)


if __name__ == "__main__":
    main()
