"""Latency of one VERF-Light and one VERF-PnP check at 504x378 with the default flow (DIS medium).

Map rendering is timed separately from the monitor's own work (flow, features,
geometry). Single-threaded OpenCV by default, as in the evaluation workers. Machines
differ, so the monitor's own work is also given as a ratio to one bare DIS-medium flow
between the render at the estimate and the photo, measured in the same run.

    .venv/bin/python benchmarks/latency.py [--repeats 60] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (cv2.setNumThreads)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "latency.json")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)

    from verf import DisparityCheck, VerfLight, VerfPnP
    from verf.evaluation.machine import machine_info
    from verf.evaluation.metrics import latency_stats
    from verf.evaluation.protocol import generate_tests
    from verf.scenes import build_scene

    scene = build_scene("room")
    tests = generate_tests(scene.views, scene.epsilon, args.repeats, seed=11)
    rng = np.random.default_rng(0)
    monitors = [VerfLight(), VerfPnP(), DisparityCheck()]
    times = {m.name: {k: [] for k in ("render", "flow", "geometry", "monitor", "total")} for m in monitors}
    for m in monitors:  # warm-up: ray-casting structure, first-call costs
        m.check(scene.sensor_image(tests[0].world_from_gt, rng), tests[0].world_from_est, scene.intrinsics, scene.epsilon, scene.map)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    from verf.flow.classical import to_gray_u8

    bare_flow = []
    for t in tests:
        img = scene.sensor_image(t.world_from_gt, rng)
        render = scene.map.render(scene.intrinsics, t.world_from_est)
        g0, g1 = to_gray_u8(render), to_gray_u8(img)
        t0 = time.perf_counter()
        dis.calc(g0, g1, None)
        bare_flow.append(time.perf_counter() - t0)
        for m in monitors:
            v = m.check(img, t.world_from_est, scene.intrinsics, scene.epsilon, scene.map)
            for k in ("render", "flow", "geometry", "total"):
                times[m.name][k].append(getattr(v.times, k))
            times[m.name]["monitor"].append(v.times.monitor)
    result = {
        "what": "one check at 504x378, room scene, default flow (DIS medium), poselib geometry",
        "command": f"python benchmarks/latency.py --repeats {args.repeats} --threads {args.threads}",
        "machine": machine_info(), "opencv_threads": args.threads, "repeats": args.repeats,
        "per_method": {m: {k: latency_stats(v) for k, v in st.items()} for m, st in times.items()},
        "bare_dis_medium_flow": latency_stats(bare_flow),
    }
    one_flow = result["bare_dis_medium_flow"]["median_ms"]
    result["own_work_in_dis_flows"] = {m: st["monitor"]["median_ms"] / one_flow for m, st in result["per_method"].items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"{'method':<12}{'stage':<10}{'median ms':>11}{'p95 ms':>9}")
    for m, st in result["per_method"].items():
        for k, s in st.items():
            print(f"{m:<12}{k:<10}{s['median_ms']:>11.1f}{s['p95_ms']:>9.1f}")
    print(f"one bare DIS-medium flow (same run): {one_flow:.1f} ms median")
    for m, r in result["own_work_in_dis_flows"].items():
        print(f"{m:<12} own work = {r:.2f} DIS flows")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
