"""Which dense-flow settings the monitors can afford: time and error against exact flow.

For protocol tests of a built-in scene, the exact flow from the render at the estimate to the
sensor image (and to a render epsilon away) follows from the mesh map's depth. Each DIS setting is
timed on one thread and scored by its endpoint error at the good features the monitors track.

    .venv/bin/python benchmarks/studies/flow_levers.py [--scene room] [--n-tests 30]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

SETTINGS = {
    # name: (preset, overrides)
    "medium": ("medium", {}),
    "fast": ("fast", {}),
    "ultrafast": ("ultrafast", {}),
    "s1-st4-gd16": ("fast", {"FinestScale": 1}),
    "s1-st6-gd12": ("fast", {"FinestScale": 1, "PatchStride": 6, "GradientDescentIterations": 12}),
    "s1-st6-gd8": ("fast", {"FinestScale": 1, "PatchStride": 6, "GradientDescentIterations": 8}),
    "s1-st8-gd12": ("fast", {"FinestScale": 1, "PatchStride": 8, "GradientDescentIterations": 12}),
    "s1-st6-gd12-var2": ("fast", {"FinestScale": 1, "PatchStride": 6, "GradientDescentIterations": 12,
                                  "VariationalRefinementIterations": 2}),
}
SPARSE = {"lk-21-l3": dict(winSize=(21, 21), maxLevel=3), "lk-15-l3": dict(winSize=(15, 15), maxLevel=3)}
"""Sparse pyramidal Lucas-Kanade at the points themselves, not a dense field: between two renders of one map the
appearance is identical, which LK assumes (render to photo it is much worse: exposure and gamma differ)."""
PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
           "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def make(name: str):
    preset, over = SETTINGS[name]
    dis = cv2.DISOpticalFlow_create(PRESETS[preset])
    for k, v in over.items():
        getattr(dis, "set" + k)(v)
    return dis


def exact_points(scene_map, intr, T_from, T_to, pts):
    depth = scene_map.render_depth(intr, T_from)
    z = depth[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
    K = intr.K
    ray = np.linalg.solve(K, np.c_[pts, np.ones(len(pts))].T).T
    Xw = (T_from[:3, :3] @ (ray * z[:, None]).T).T + T_from[:3, 3]
    Xc = (np.linalg.inv(T_to) @ np.c_[Xw, np.ones(len(Xw))].T).T[:, :3]
    uv = (K @ Xc.T).T
    return uv[:, :2] / uv[:, 2:3], np.isfinite(z) & (z > 0) & (Xc[:, 2] > 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="room")
    ap.add_argument("--n-tests", type=int, default=30)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests
    from verf.flow import good_features
    from verf.flow.classical import to_gray_u8
    from verf.scenes import build_scene

    scene = build_scene(args.scene)
    tests = generate_tests(scene.views, scene.epsilon, args.n_tests, seed=5)
    rng = np.random.default_rng(0)
    res = {n: {"sensor_ms": [], "sensor_err": [], "render_ms": [], "render_err": []} for n in list(SETTINGS) + list(SPARSE)}
    for t in tests:
        intr, T_est = scene.intrinsics, t.world_from_est
        render = scene.map.render(intr, T_est)
        photo = scene.sensor_image(t.world_from_gt, rng)
        T_test = T_est.copy()
        d = t.world_from_gt[:3, 3] - T_est[:3, 3]
        T_test[:3, 3] += scene.epsilon * d / max(np.linalg.norm(d), 1e-12)
        test = scene.map.render(intr, T_test)
        pts = good_features(render)
        gt_sensor, ok_s = exact_points(scene.map, intr, T_est, t.world_from_gt, pts)
        gt_test, ok_t = exact_points(scene.map, intr, T_est, T_test, pts)
        g0, g1, g2 = to_gray_u8(render), to_gray_u8(photo), to_gray_u8(test)
        for name in SETTINGS:
            dis = make(name)
            for key, gt, ok, other in (("sensor", gt_sensor, ok_s, g1), ("render", gt_test, ok_t, g2)):
                ts = []
                for _ in range(3):  # best of three, CPU time of this thread: the machine may be shared
                    t0 = time.thread_time()
                    f = dis.calc(g0, other, None)
                    ts.append(time.thread_time() - t0)
                res[name][key + "_ms"].append(1e3 * min(ts))
                p = pts[ok]
                fl = f[np.clip(np.round(p[:, 1]).astype(int), 0, f.shape[0] - 1),
                       np.clip(np.round(p[:, 0]).astype(int), 0, f.shape[1] - 1)]
                res[name][key + "_err"].extend(np.linalg.norm(p + fl - gt[ok], axis=1).tolist())
        for name, lk in SPARSE.items():
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
            for key, gt, ok, other in (("sensor", gt_sensor, ok_s, g1), ("render", gt_test, ok_t, g2)):
                p = pts[ok].astype(np.float32).reshape(-1, 1, 2)
                ts = []
                for _ in range(3):
                    t0 = time.thread_time()
                    q, st, _err = cv2.calcOpticalFlowPyrLK(g0, other, p, None, criteria=crit, **lk)
                    ts.append(time.thread_time() - t0)
                res[name][key + "_ms"].append(1e3 * min(ts))
                good = st.reshape(-1) == 1
                e = np.linalg.norm(q.reshape(-1, 2) - gt[ok], axis=1)
                res[name][key + "_err"].extend(np.where(good, e, np.inf).tolist())  # a lost point counts as wrong
    table = {}
    for name, r in res.items():
        table[name] = {
            "sensor_ms": float(np.median(r["sensor_ms"])), "render_ms": float(np.median(r["render_ms"])),
            "sensor_err_median_px": float(np.median(r["sensor_err"])),
            "sensor_err_p90_px": float(np.percentile(r["sensor_err"], 90)),
            "render_err_median_px": float(np.median(r["render_err"])),
            "render_err_p90_px": float(np.percentile(r["render_err"], 90)),
        }
        print(f"{name:18s} sensor {table[name]['sensor_ms']:5.1f} ms err {table[name]['sensor_err_median_px']:.3f}/"
              f"{table[name]['sensor_err_p90_px']:.3f}  render {table[name]['render_ms']:5.1f} ms err "
              f"{table[name]['render_err_median_px']:.3f}/{table[name]['render_err_p90_px']:.3f}")
    out = args.out or Path(__file__).resolve().parents[1] / "results" / f"flow_levers_{args.scene}.json"
    from verf.evaluation.provenance import FLOW, SCENES, write_results
    write_results(out, {"command": f"python benchmarks/studies/flow_levers.py --scene {args.scene} --n-tests {args.n_tests}",
                        "machine": machine_info(), "load": os.getloadavg(), "settings": {k: [v[0], v[1]] for k, v in SETTINGS.items()},
                        "sparse": {k: {kk: list(vv) if isinstance(vv, tuple) else vv for kk, vv in v.items()} for k, v in SPARSE.items()},
                        "table": table}, FLOW + SCENES + ("verf/evaluation/protocol.py",), script=__file__, indent=1)


if __name__ == "__main__":
    main()
