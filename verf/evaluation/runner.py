"""Run the protocol's tests with every monitor, in parallel over the local cores."""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from tqdm import tqdm

from verf.evaluation.protocol import TestCase
from verf.evaluation.sources import EvalSource
from verf.monitors import DisparityCheck, DisparityConfig, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP

METHODS = ("disparity", "verf-pnp", "verf-light")


@dataclass(frozen=True)
class MonitorSet:
    """The monitors' configurations: one set for every scene (PROTOCOL.md)."""

    light: LightConfig = field(default_factory=LightConfig)
    pnp: PnPMonitorConfig = field(default_factory=PnPMonitorConfig)
    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    methods: tuple[str, ...] = METHODS
    """Which monitors to run, of disparity, verf-pnp, verf-light and verf-light-true-e (the paper's true-E study)."""

    def build(self, flow=None) -> dict:
        out = {}
        for m in self.methods:
            if m == "disparity":
                out[m] = DisparityCheck(self.disparity, flow=flow)
            elif m == "verf-pnp":
                out[m] = VerfPnP(self.pnp, flow=flow)
            elif m in ("verf-light", "verf-light-true-e"):
                out[m] = VerfLight(self.light, flow=flow)
            else:
                from verf.errors import InvalidInputError

                raise InvalidInputError(f"unknown method {m!r}; choose from {METHODS + ('verf-light-true-e',)}")
        return out


_STATE: dict = {}


class _SharedRenders:
    """Within one test the monitors render the same estimate: render it once.

    Keyed by the exact pose bytes and intrinsics; cleared for every test. A monitor's
    render time then counts a shared render only for the first monitor that asks.
    """

    def __init__(self, scene_map):
        self.map = scene_map
        self.cache: dict = {}

    def render(self, intrinsics, world_from_cam):
        key = (intrinsics, np.asarray(world_from_cam, dtype=np.float64).tobytes())
        if key not in self.cache:
            self.cache[key] = self.map.render(intrinsics, world_from_cam)
        return self.cache[key]


class _SharedFlow:
    """Within one test, the flow from the shared estimate render to the sensor image is computed once."""

    def __init__(self, backend):
        self.backend = backend
        self.name = backend.name
        self.cache: dict = {}

    def flow(self, image0, image1):
        key = (id(image0), id(image1))
        if key not in self.cache:
            self.cache[key] = (image0, image1, self.backend.flow(image0, image1))  # keep the arrays alive
        return self.cache[key][2]


def _build_state(source, monitors: "MonitorSet", seed: int) -> None:
    flows = {m.flow.backend for m in (monitors.light, monitors.pnp, monitors.disparity)}
    shared = None
    if len(flows) == 1:  # one backend for all: share its results within a test
        shared = _SharedFlow(monitors.light.flow.build())
    _STATE.update(source=source, monitors=monitors.build(flow=shared), seed=seed, shared_flow=shared)


def _init_worker(source: EvalSource | None = None, monitors: MonitorSet | None = None, seed: int = 0) -> None:
    import cv2

    if source is not None and monitors is not None:
        _build_state(source, monitors, seed)

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _angle_deg(a: Sequence[float] | None, b: np.ndarray) -> float:
    if a is None or np.linalg.norm(b) == 0:
        return float("nan")
    a = np.asarray(a, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def run_one(test: TestCase) -> dict:
    """One test, every monitor. Uses the source and monitors of this process (_STATE)."""
    source: EvalSource = _STATE["source"]
    monitors = _STATE["monitors"]
    seed = _STATE["seed"]
    rng = np.random.default_rng([seed, test.index])
    intr = source.intrinsics_of(test.view)
    image = source.sensor_image(test.view, rng)
    scene_map = _SharedRenders(source.map)
    if _STATE.get("shared_flow") is not None:
        _STATE["shared_flow"].cache.clear()
    x_gt, x_est = test.world_from_gt[:3, 3], test.world_from_est[:3, 3]
    row: dict = {
        "test": test.index, "view": test.view, "regime": test.regime, "position_error": test.position_error,
        "error_over_epsilon": test.position_error / test.epsilon, "rotation_error_deg": test.rotation_error_deg,
        "label": bool(test.label), "altitude": source.altitude_of(test.view),
    }
    for name, monitor in monitors.items():
        kw = {}
        if name == "verf-light-true-e":
            gt_from_est = np.linalg.inv(test.world_from_gt) @ test.world_from_est
            kw["true_relative"] = (gt_from_est[:3, :3], gt_from_est[:3, 3])
        v = monitor.check(image, test.world_from_est, intr, test.epsilon, scene_map, **kw)
        p = name + "."
        row[p + "confidence"] = v.confidence
        row[p + "accepted"] = bool(v.accepted)
        row[p + "verified"] = bool(v.verified)
        row[p + "reason"] = v.reason or ""
        row[p + "n"], row[p + "n1"], row[p + "n2"] = v.n_features, v.n_inliers, v.n_final
        row[p + "direction_error_deg"] = _angle_deg(v.direction_world, x_gt - x_est)
        row[p + "est_rotation_deg"] = np.nan if v.rotation_error_deg is None else v.rotation_error_deg
        row[p + "offset_norm"] = np.nan if v.offset_norm is None else v.offset_norm
        corrected = np.nan
        if v.corrected_world_from_cam is not None:
            corrected = float(np.linalg.norm(np.asarray(v.corrected_world_from_cam)[:3, 3] - x_gt))
        row[p + "corrected_error"] = corrected
        for stage in ("render", "flow", "geometry", "total"):
            row[p + "t_" + stage] = getattr(v.times, stage)
    return row


def run_tests(source: EvalSource, tests: Sequence[TestCase], monitors: MonitorSet, seed: int, workers: int = 0,
              progress: bool = True, desc: str = "tests") -> list[dict]:
    """Every test with every monitor; rows in test order. workers=0 uses every core, 1 runs in this process."""
    workers = workers or os.cpu_count() or 1
    _build_state(source, monitors, seed)
    bar = tqdm(total=len(tests), desc=desc, disable=not progress, unit="test", dynamic_ncols=True)
    rows: list[dict] = []
    try:
        if workers == 1 or len(tests) < 4:
            for t in tests:
                rows.append(run_one(t))
                bar.update()
        else:
            # spawn, not fork: a forked child can deadlock on thread pools (OpenBLAS, OpenCV) that the
            # parent started. Each worker receives the source once and builds its own ray-casting structure.
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(source, monitors, seed)) as pool:
                for row in pool.imap_unordered(run_one, tests, chunksize=2):
                    rows.append(row)
                    bar.update()
    finally:
        bar.close()
        _STATE.clear()
    rows.sort(key=lambda r: r["test"])
    return rows
