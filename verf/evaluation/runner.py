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
from verf.monitors import DisparityCheck, DisparityConfig, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP, check_frame

METHODS = ("disparity", "verf-pnp", "verf-light")


@dataclass(frozen=True)
class MonitorSet:
    """The monitors' configurations: one set for every scene (docs/protocol.md)."""

    light: LightConfig = field(default_factory=LightConfig)
    pnp: PnPMonitorConfig = field(default_factory=PnPMonitorConfig)
    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    methods: tuple[str, ...] = METHODS
    """Which monitors to run, of ALL_METHODS: disparity, verf-pnp, verf-light, verf-light-paper (no rotation
    compensation), verf-light-true-e (the paper's true-E study) and verf-fused (needs verf-light and verf-pnp)."""

    def build(self, flow=None) -> dict:
        from dataclasses import replace

        from verf.errors import InvalidInputError
        from verf.monitors.fused import FusedConfig, VerfFused

        if "verf-fused" in self.methods and not {"verf-light", "verf-pnp"} <= set(self.methods):
            raise InvalidInputError("verf-fused combines verf-light and verf-pnp: list both among the methods")
        out = {}
        for m in self.methods:
            if m == "disparity":
                out[m] = DisparityCheck(self.disparity, flow=flow)
            elif m == "verf-pnp":
                out[m] = VerfPnP(self.pnp, flow=flow)
            elif m in ("verf-light", "verf-light-true-e"):
                out[m] = VerfLight(self.light, flow=flow)
            elif m == "verf-light-paper":
                out[m] = VerfLight(replace(self.light, compensate_rotation=False), flow=flow)
            elif m == "verf-fused":
                out[m] = VerfFused(FusedConfig(light=self.light, pnp=self.pnp), flow=flow)
            else:
                raise InvalidInputError(f"unknown method {m!r}; choose from {ALL_METHODS}")
        return out


ALL_METHODS = METHODS + ("verf-light-paper", "verf-light-true-e", "verf-fused")


_STATE: dict = {}
"""Per-process state of the workers: the source, the monitors and the seed (set by the pool initializer)."""


def _build_state(source, monitors: "MonitorSet", seed: int) -> None:
    flows = {m.flow for m in (monitors.light, monitors.pnp, monitors.disparity)}
    shared = monitors.light.flow.setup() if len(flows) == 1 else None  # one backend object for all monitors
    _STATE.update(source=source, monitors=monitors.build(flow=shared), seed=seed)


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
    x_gt, x_est = test.world_from_gt[:3, 3], test.world_from_est[:3, 3]
    row: dict = {
        "test": test.index, "view": test.view, "regime": test.regime, "position_error": test.position_error,
        "error_over_epsilon": test.position_error / test.epsilon, "rotation_error_deg": test.rotation_error_deg,
        "label": bool(test.label), "altitude": source.altitude_of(test.view),
    }
    names = [m for m in monitors if m != "verf-fused"]  # verf-fused combines the verdicts of two of them
    frame_monitors = [monitors[m] for m in names]
    if "verf-light-true-e" in monitors:  # the paper's true-E study: the same monitor, given the exact gt_from_est
        from verf.monitors.light import VerfLight, known_relative_pose

        m = monitors["verf-light-true-e"]
        gt_from_est = np.linalg.inv(test.world_from_gt) @ test.world_from_est
        frame_monitors[names.index("verf-light-true-e")] = VerfLight(
            m.config, flow=m.flow, relative_pose=known_relative_pose(gt_from_est, m.config.essential.threshold_px))
    verdicts = check_frame(frame_monitors, image, test.world_from_est, intr, test.epsilon, source.map)
    if "verf-fused" in monitors:
        names.append("verf-fused")
        verdicts.append(monitors["verf-fused"].combine(verdicts[names.index("verf-light")],
                                                       verdicts[names.index("verf-pnp")]))
    for name, v in zip(names, verdicts):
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
        for key in ("median_flow_test_px", "offset_std", "n_flow_consistent"):
            row[p + key] = float(v.extras.get(key, np.nan))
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
