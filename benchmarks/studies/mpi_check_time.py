"""Time of a full VERF-Light and VERF-PnP check with the learned MPI map, renders included, on one thread.

Loads an MPI map (default runs/maps/fern.pt), draws protocol tests (translation errors of 0.1-2 epsilon) at the
dataset's held-out views (index % 8 == 0, never used to fit the map) and times, with torch.set_num_threads(1) and
cv2.setNumThreads(1):

- the bare render at the estimate (``MPIMap.render``, the CPU path) and the torch reference path
  (``MPIMap.render_reference``) at the same pose, with their largest pixel difference;
- the full ``VerfLight().check`` and ``VerfPnP().check`` (wall time around the call), the photo as the sensor
  image, and the renders each check asked for;
- one bare DIS-medium flow between the render at the estimate and the photo, as the machine-independent unit.

After the timing, every check is run again on the torch reference render (untimed), and the confidences and
accept decisions are compared with the timed ones.

    .venv/bin/python benchmarks/studies/mpi_check_time.py [--map runs/maps/fern.pt] [--repeats 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]


class CountingMap:
    """The map, with a count of its renders (a check renders once or twice, depending on where it stops)."""

    def __init__(self, scene_map) -> None:
        self.inner, self.renders = scene_map, 0

    def render(self, intrinsics, world_from_cam):
        self.renders += 1
        return self.inner.render(intrinsics, world_from_cam)


class ReferenceMap:
    """The map rendered by its torch reference path, to check that the fast render leaves the verdicts alone."""

    def __init__(self, scene_map) -> None:
        self.inner = scene_map

    def render(self, intrinsics, world_from_cam):
        return self.inner.render_reference(intrinsics, world_from_cam)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", type=Path, default=Path("runs/maps/fern.pt"))
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("VERF_SHARED_DATA", ROOT.parent / "shared" / "data"))
                    / "llff" / "fern")
    ap.add_argument("--repeats", type=int, default=30, help="protocol tests timed (each times every item once)")
    ap.add_argument("--epsilon", type=float, default=0.05, help="in the dataset's units (LLFF: 0.05, the paper's 5 cm)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "mpi_check_time.json")
    args = ap.parse_args()
    if args.repeats < 20:
        ap.error("--repeats must be at least 20 (median and p95 need them)")
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from verf import VerfLight, VerfPnP
    from verf.datasets.evaluation import photo_source
    from verf.evaluation.machine import machine_info
    from verf.evaluation.metrics import latency_stats
    from verf.evaluation.protocol import generate_tests
    from verf.flow.classical import to_gray_u8

    load_before = os.getloadavg()
    src, views = photo_source(args.data, args.map, "held-out", epsilon=args.epsilon)
    mpi = src.map
    tests = generate_tests(src.views, src.epsilon, args.repeats, seed=args.seed, view_indices=views)
    rng = np.random.default_rng(0)
    from verf.monitors import LightConfig

    monitors = {"verf-light": VerfLight(), "verf-light, rotation from E": VerfLight(LightConfig(rotation_from="essential")),
                "verf-pnp": VerfPnP()}
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    t0 = tests[0]
    first = time.perf_counter()
    mpi.render(src.intrinsics_of(t0.view), t0.world_from_est)  # first call: numba loads (or compiles) its kernels
    first = time.perf_counter() - first
    for m in monitors.values():  # warm-up
        m.check(src.sensor_image(t0.view, rng), t0.world_from_est, src.intrinsics_of(t0.view), src.epsilon, mpi)
    times: dict[str, list[float]] = {k: [] for k in ("render", "render_reference", "bare_dis_medium_flow")}
    per = {name: {"check": [], "render": [], "monitor": [], "renders": [], "outcome": [], "verdict": []}
           for name in monitors}
    max_diff = []
    for t in tests:
        K, img = src.intrinsics_of(t.view), src.sensor_image(t.view, rng)
        s = time.perf_counter()
        render = mpi.render(K, t.world_from_est)
        times["render"].append(time.perf_counter() - s)
        s = time.perf_counter()
        reference = mpi.render_reference(K, t.world_from_est)
        times["render_reference"].append(time.perf_counter() - s)
        max_diff.append(float(np.abs(render - reference).max()))
        g0, g1 = to_gray_u8(render), to_gray_u8(img)
        s = time.perf_counter()
        dis.calc(g0, g1, None)
        times["bare_dis_medium_flow"].append(time.perf_counter() - s)
        for name, m in monitors.items():
            counted = CountingMap(mpi)
            s = time.perf_counter()
            v = m.check(img, t.world_from_est, K, src.epsilon, counted)
            per[name]["check"].append(time.perf_counter() - s)
            per[name]["render"].append(v.times.render)
            per[name]["monitor"].append(v.times.monitor)
            per[name]["renders"].append(counted.renders)
            per[name]["outcome"].append("unverified" if not v.verified else "accepted" if v.accepted else "rejected")
            per[name]["verdict"].append((v.confidence, v.accepted))
    same = {}  # after the timing: the same checks with the torch reference render (not timed)
    reference_map = ReferenceMap(mpi)
    for name, m in monitors.items():
        dq, agree = [], 0
        for t, (q, acc) in zip(tests, per[name]["verdict"]):
            v = m.check(src.sensor_image(t.view, rng), t.world_from_est, src.intrinsics_of(t.view), src.epsilon,
                        reference_map)
            dq.append(abs(v.confidence - q))
            agree += int(v.accepted == acc)
        same[name] = {"max_abs_confidence_diff": float(max(dq)), "same_accept": agree, "tests": len(tests)}
    flow_ms = latency_stats(times["bare_dis_medium_flow"])["median_ms"]
    per_method = {}
    for name, p in per.items():
        two = [c for c, n in zip(p["check"], p["renders"]) if n == 2]
        per_method[name] = {
            "check": latency_stats(p["check"]), "render_in_check": latency_stats(p["render"]),
            "own_work": latency_stats(p["monitor"]),
            "check_with_two_renders": latency_stats(two) if two else None, "checks_with_two_renders": len(two),
            "renders_per_check": {str(n): p["renders"].count(n) for n in sorted(set(p["renders"]))},
            "outcomes": {o: p["outcome"].count(o) for o in sorted(set(p["outcome"]))},
            "same_checks_with_reference_render": same[name],
        }
        per_method[name]["check_in_dis_flows"] = per_method[name]["check"]["median_ms"] / flow_ms
    size = src.intrinsics_of(views[0]).shape
    result = {
        "what": "full VERF-Light / VERF-PnP checks with an MPI map at LLFF held-out views, one torch and one OpenCV "
                "thread; 'check' is wall time around Monitor.check, renders included",
        "command": "python benchmarks/studies/mpi_check_time.py " + " ".join(sys.argv[1:]),
        "machine": machine_info(), "torch_threads": torch.get_num_threads(), "opencv_threads": cv2.getNumThreads(),
        "loadavg_before": list(load_before), "loadavg_after": list(os.getloadavg()),
        "map": str(args.map), "map_planes": mpi.planes, "map_color_groups": mpi.color_groups,
        "map_texture": list(mpi.alpha.shape[-2:]), "map_fit_steps": mpi.meta.get("steps"),
        "dataset": str(args.data), "held_out_views": views, "image_size_hw": list(size),
        "repeats": args.repeats, "epsilon": src.epsilon, "first_render_s": first,
        "render": latency_stats(times["render"]), "render_reference": latency_stats(times["render_reference"]),
        "render_max_abs_diff_to_reference": max(max_diff),
        "bare_dis_medium_flow": latency_stats(times["bare_dis_medium_flow"]),
        "per_method": per_method,
    }
    result["render_speedup"] = result["render_reference"]["median_ms"] / result["render"]["median_ms"]
    from verf.evaluation.provenance import MONITORS, write_results
    write_results(args.out, result, MONITORS + ("verf/datasets", "verf/evaluation/protocol.py", "verf/evaluation/metrics.py"),
                  script=__file__)
    print(f"load {load_before[0]:.2f} -> {result['loadavg_after'][0]:.2f}; {args.repeats} tests at {size[1]}x{size[0]}")
    for k in ("render", "render_reference", "bare_dis_medium_flow"):
        print(f"{k:<22} median {result[k]['median_ms']:7.1f} ms  p95 {result[k]['p95_ms']:7.1f} ms")
    print(f"render vs reference: max |diff| {result['render_max_abs_diff_to_reference']:.2e}, "
          f"speed-up {result['render_speedup']:.1f}x")
    for name, r in per_method.items():
        print(f"{name:<11} check median {r['check']['median_ms']:6.1f} ms p95 {r['check']['p95_ms']:6.1f} ms "
              f"(render {r['render_in_check']['median_ms']:.1f}, own work {r['own_work']['median_ms']:.1f}; "
              f"{r['check_in_dis_flows']:.1f} DIS flows; renders {r['renders_per_check']}; {r['outcomes']}); "
              f"with the reference render: {r['same_checks_with_reference_render']}")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
