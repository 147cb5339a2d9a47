"""The time a robot waits for one check, renders included, against one DIS-medium flow of the same run.

    .venv/bin/python benchmarks/check_time.py [--repeats 30] [--mpi runs/maps/fern.pt]

On 504x378 frames, with both cores available (OpenCV, torch and numba use their default threads), it times:

- one bare DIS-medium flow between a render and its photo (the machine-independent unit);
- ``check_frame`` with VERF-Light and VERF-PnP together (what ``verf check`` and ``verf monitor`` run) and
  verf-fused-safe (the same two monitors fused: ``verf check``'s default), wall time around the call;
- verf-fused-safe again with ``verf.parallel`` off (the sensor gate and the render, and the forward and
  backward flows, one after the other): the two-cores lever's gain, on the same frames; its verdict must be the same;
- each on three maps: the built-in room's mesh map, the fern MPI (``verf map-fit``; held-out views as photos) and a
  300k-Gaussian map (surface-like synthetic splats of a room, rendered by verf's numba rasteriser; its own renders
  with the sensor model as photos).

Estimates are protocol tests (translation errors up to 4 epsilon). Writes results/check_time.json with, per map and
method, ``median_ms``, ``p95_ms`` and ``in_flows`` (the median over the median DIS-medium flow of the same run).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "check_time.json"


def _room():
    from verf.scenes import build_scene

    s = build_scene("room")
    views = list(range(0, len(s.views), 10))
    return "room mesh", s.map, s.epsilon, [(s.intrinsics, s.views[v], s.sensor_image(s.views[v], np.random.default_rng(v)))
                                           for v in views]


def _mpi(path: Path, data: Path):
    from verf.datasets.evaluation import photo_source

    src, views = photo_source(data, path, "held-out", 0.05)
    return "fern MPI", src.map, 0.05, [(src.intrinsics_of(v), src.views[v], src.sensor_image(v, None)) for v in views]


def _gaussians(n: int):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from gaussians_render import K, VIEW, synthetic  # noqa: E402

    from verf.maps.gaussians import GaussianMap
    from verf.scenes.sensor import SensorModel

    m = GaussianMap(synthetic(n))
    sensor = SensorModel()
    out = []
    for k in range(3):
        T = VIEW.copy()
        T[:3, 3] += np.array([0.1, -0.05, 0.02]) * k
        out.append((K, T, sensor.apply(m.render(K, T), np.random.default_rng(k))))
    return f"{n // 1000}k Gaussians", m, 0.05, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--mpi", type=Path, default=Path("runs/maps/fern.pt"))
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("VERF_SHARED_DATA", ROOT.parent / "shared" / "data"))
                    / "llff" / "fern")
    ap.add_argument("--gaussians", type=int, default=300_000)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    from verf.evaluation.machine import machine_info
    from verf.evaluation.metrics import latency_stats
    from verf.evaluation.provenance import loaded_sources, write_results
    from verf.flow.classical import to_gray_u8
    from verf import parallel
    from verf.monitors import FlowSettings, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP, check_frame
    from verf.monitors.fused import FusedConfig, VerfFused

    load_before = os.getloadavg()
    rng = np.random.default_rng(0)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    light, pnp = VerfLight(), VerfPnP()
    safe = VerfFused(FusedConfig(operating_point="safe"), flow=light.flow)
    fused = VerfFused(FusedConfig(), flow=light.flow)
    # the option that skips the test image and the stereo partner (their points placed by the map's depth), beside
    fs = FlowSettings(between_renders="map-depth")
    light_f, pnp_f = VerfLight(LightConfig(flow=fs), flow=light.flow), VerfPnP(PnPMonitorConfig(flow=fs), flow=light.flow)
    maps = [_room(), _mpi(args.mpi, args.data), _gaussians(args.gaussians)]
    flows, results = [], {}
    for name, scene_map, eps, frames in maps:
        t_pair, t_safe, t_fused, t_flow, t_serial, outcomes, stages = [], [], [], [], [], [], []
        for i in range(args.repeats + 1):  # the first round warms up (numba, caches) and is not counted
            K, T, photo = frames[i % len(frames)]
            u = rng.normal(size=3)
            est = T.copy()
            est[:3, 3] += rng.uniform(0.0, 4.0) * eps * u / np.linalg.norm(u)
            g0, g1 = to_gray_u8(scene_map.render(K, est)), to_gray_u8(photo)
            s = time.perf_counter()
            dis.calc(g0, g1, None)
            f = time.perf_counter() - s
            s = time.perf_counter()
            lv, pv = check_frame([light, pnp], photo, est, K, eps, scene_map)
            a = time.perf_counter() - s
            s = time.perf_counter()
            v = safe.check(photo, est, K, eps, scene_map)
            b = time.perf_counter() - s
            s = time.perf_counter()
            fused.check(photo, est, K, eps, scene_map)
            c = time.perf_counter() - s
            s = time.perf_counter()
            check_frame([light_f, pnp_f], photo, est, K, eps, scene_map)
            d = time.perf_counter() - s
            parallel.ENABLED = False  # the same check with the two-cores lever off: its pieces one after the other
            s = time.perf_counter()
            v_serial = safe.check(photo, est, K, eps, scene_map)
            e = time.perf_counter() - s
            parallel.ENABLED = True
            assert (v_serial.confidence, v_serial.accepted, v_serial.reason) == (v.confidence, v.accepted, v.reason)
            if i:
                flows.append(f)
                t_pair.append(a)
                t_safe.append(b)
                t_fused.append(c)
                t_flow.append(d)
                t_serial.append(e)
                stages.append(v.times)
                outcomes.append("unverified" if not v.verified else "accepted" if v.accepted else "rejected")
        results[name] = {"verf-light + verf-pnp (check_frame)": latency_stats(t_pair),
                         "verf-fused": latency_stats(t_fused),
                         "verf-fused-safe": latency_stats(t_safe),
                         "verf-fused-safe, one piece at a time (verf.parallel off)": latency_stats(t_serial),
                         "verf-light + verf-pnp, between renders by the map's depth (an option, not kept: archive/lever_map_depth_ab_r9.json)":
                             latency_stats(t_flow),
                         "verf-fused-safe stages, median ms": {k: 1e3 * float(np.median([getattr(t, k) for t in stages]))
                                                              for k in ("render", "flow", "geometry", "total")},
                         "outcomes": {o: outcomes.count(o) for o in set(outcomes)}}
    flow_ms = float(np.median(flows) * 1e3)
    for r in results.values():
        for k, st in r.items():
            if "median_ms" in st:
                st["in_flows"] = st["median_ms"] / flow_ms
    out = {"command": "python " + " ".join(sys.argv), "machine": machine_info(), "load_before": load_before,
           "load_after": os.getloadavg(), "repeats": args.repeats, "dis_medium_flow_ms": latency_stats(flows),
           "maps": results,
           "note": "wall time around each call, both cores available; in_flows = median / median DIS-medium flow"}
    write_results(args.out, out, loaded_sources(), script=__file__)  # the verf code this run imported
    print(f"one DIS-medium flow: {flow_ms:.1f} ms")
    for name, r in results.items():
        for k, st in r.items():
            if "median_ms" in st:
                print(f"{name:>16} {k:>36}: {st['median_ms']:.0f} ms median, {st['p95_ms']:.0f} ms p95, "
                      f"{st['in_flows']:.1f} flows")


if __name__ == "__main__":
    main()
