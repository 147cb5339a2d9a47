"""Latency of one VERF-Light and one VERF-PnP check at 504x378 with the default flow (DIS medium).

Map rendering is timed separately from the monitor's own work (flow, features,
geometry). Single-threaded OpenCV by default, as in the evaluation workers. Machines
differ, so the monitor's own work is also given as a ratio to one bare DIS-medium flow
between the render at the estimate and the photo, measured in the same run.

    .venv/bin/python benchmarks/latency.py [--repeats 60] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (cv2.setNumThreads)")
    ap.add_argument("--fast-flow", action="store_true", help="FlowSettings.cheaper() (s6g8-fast in "
                    "benchmarks/studies/flow_settings_ab.py) instead of the default")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "latency.json")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)

    from verf import DisparityCheck, VerfLight, VerfPnP
    from verf.monitors import check_frame
    from verf.evaluation.machine import machine_info
    from verf.evaluation.metrics import latency_stats
    from verf.evaluation.protocol import generate_tests
    from verf.flow.classical import to_gray_u8
    from verf.scenes import build_scene

    scene = build_scene("room")
    tests = generate_tests(scene.views, scene.epsilon, args.repeats, seed=11)
    rng = np.random.default_rng(0)
    from verf.monitors import DisparityConfig, FlowSettings, LightConfig, PnPMonitorConfig

    fs = FlowSettings.cheaper() if args.fast_flow else FlowSettings()
    monitors = [VerfLight(LightConfig(flow=fs)), VerfPnP(PnPMonitorConfig(flow=fs)), DisparityCheck(DisparityConfig(flow=fs))]
    # each row: a label and a monitor; VERF-Light also with its cheaper rotation from the essential matrix alone
    rows = [(m.name, m) for m in monitors]
    rows.insert(1, ("verf-light, rotation from E", VerfLight(LightConfig(flow=fs, rotation_from="essential"))))
    timed_map = _RenderCPU(scene.map)
    times = {name: {k: [] for k in ("render", "flow", "geometry", "monitor", "total", "monitor_cpu")} for name, _ in rows}
    times["all three (check_frame)"] = {"monitor_cpu": []}
    for _, m in rows:  # warm-up: ray-casting structure, first-call costs
        m.check(scene.sensor_image(tests[0].world_from_gt, rng), tests[0].world_from_est, scene.intrinsics, scene.epsilon, scene.map)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    bare_flow, bare_flow_cpu = [], []
    load_before = os.getloadavg()
    for t in tests:
        img = scene.sensor_image(t.world_from_gt, rng)
        render = scene.map.render(scene.intrinsics, t.world_from_est)
        g0, g1 = to_gray_u8(render), to_gray_u8(img)
        t0, c0 = time.perf_counter(), time.thread_time()
        dis.calc(g0, g1, None)
        bare_flow.append(time.perf_counter() - t0)
        bare_flow_cpu.append(time.thread_time() - c0)
        for name, m in rows:
            timed_map.cpu = 0.0
            c0 = time.thread_time()
            v = m.check(img, t.world_from_est, scene.intrinsics, scene.epsilon, timed_map)
            times[name]["monitor_cpu"].append(time.thread_time() - c0 - timed_map.cpu)
            for k in ("render", "flow", "geometry", "total"):
                times[name][k].append(getattr(v.times, k))
            times[name]["monitor"].append(v.times.monitor)
        timed_map.cpu = 0.0
        c0 = time.thread_time()
        check_frame(monitors, img, t.world_from_est, scene.intrinsics, scene.epsilon, timed_map)
        times["all three (check_frame)"]["monitor_cpu"].append(time.thread_time() - c0 - timed_map.cpu)
    result = {
        "what": "one check at 504x378, room scene, default flow settings, poselib geometry. 'monitor' is the wall time of "
                "everything but rendering; 'monitor_cpu' the same work in CPU time of the checking thread, which a busy "
                "machine inflates far less than wall time",
        "command": f"python benchmarks/latency.py --repeats {args.repeats} --threads {args.threads}"
                   + (" --fast-flow --out " + os.path.relpath(args.out) if args.fast_flow else ""),
        "machine": machine_info(), "opencv_threads": args.threads, "repeats": args.repeats,
        "load_average_before_after": [load_before, os.getloadavg()],
        "flow_settings": repr(monitors[0].config.flow),
        "per_method": {m: {k: latency_stats(v) for k, v in st.items()} for m, st in times.items()},
        "bare_dis_medium_flow": latency_stats(bare_flow),
        "bare_dis_medium_flow_cpu": latency_stats(bare_flow_cpu),
    }
    one_flow = result["bare_dis_medium_flow"]["median_ms"]
    one_flow_cpu = result["bare_dis_medium_flow_cpu"]["median_ms"]
    result["own_work_in_dis_flows"] = {m: st["monitor"]["median_ms"] / one_flow for m, st in result["per_method"].items()
                                       if "monitor" in st}
    result["own_work_cpu_in_dis_flows"] = {m: st["monitor_cpu"]["median_ms"] / one_flow_cpu
                                           for m, st in result["per_method"].items()}
    from verf.evaluation.provenance import MONITORS, SCENES, write_results
    write_results(args.out, result, MONITORS + SCENES + ("verf/evaluation/protocol.py", "verf/evaluation/metrics.py"),
                  script=__file__)
    print(f"{'method':<30}{'stage':<13}{'median ms':>11}{'p95 ms':>9}")
    for m, st in result["per_method"].items():
        for k, s in st.items():
            print(f"{m:<30}{k:<13}{s['median_ms']:>11.1f}{s['p95_ms']:>9.1f}")
    print(f"one bare DIS-medium flow (same run): {one_flow:.1f} ms wall, {one_flow_cpu:.1f} ms CPU (median)")
    for m in result["own_work_cpu_in_dis_flows"]:
        wall = result["own_work_in_dis_flows"].get(m)
        print(f"{m:<30} own work = {result['own_work_cpu_in_dis_flows'][m]:.2f} DIS flows in CPU time"
              + (f", {wall:.2f} in wall time" if wall is not None else ""))
    print(f"load average before, after: {load_before}, {os.getloadavg()}")
    print(f"written {args.out}")


class _RenderCPU:
    """The scene map, adding up the CPU time its renders take in the checking thread."""

    def __init__(self, scene_map):
        self.map, self.cpu = scene_map, 0.0

    def render(self, intrinsics, world_from_cam):
        c0 = time.thread_time()
        try:
            return self.map.render(intrinsics, world_from_cam)
        finally:
            self.cpu += time.thread_time() - c0


if __name__ == "__main__":
    main()
