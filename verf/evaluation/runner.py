"""Run the protocol's tests with every monitor: in this process, over the local cores, or on a Ray cluster.

A test's result depends only on the source, the monitor set, the seed and the test itself (its sensor
noise is drawn from ``default_rng([seed, test.index])``), so every executor gives the same results.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import dataclass, field, fields
from typing import Iterator, Literal, Protocol, Sequence, runtime_checkable

import numpy as np

from verf.config_checks import check_types
from verf.evaluation.protocol import TestCase
from verf.evaluation.sources import EvalSource
from verf.monitors import DisparityCheck, DisparityConfig, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP, check_frame
from verf.monitors.base import Verdict, strict_jsonable
from verf.progress import progress_bar

Method = Literal["disparity", "verf-pnp", "verf-light", "verf-light-paper", "verf-light-true-e", "verf-fused",
                 "verf-fused-safe"]
METHODS: tuple[Method, ...] = ("disparity", "verf-pnp", "verf-light")
ALL_METHODS: tuple[Method, ...] = METHODS + ("verf-light-paper", "verf-light-true-e", "verf-fused", "verf-fused-safe")
FUSED = ("verf-fused", "verf-fused-safe")
DEFAULT_METHODS: tuple[Method, ...] = METHODS + FUSED
"""What ``verf evaluate`` and ``verf demo`` run unless told otherwise: every monitor, and the two fused operating
points side by side (the paper's 0.5 cut-off and the safe one)."""
Executor = Literal["process", "ray"]


# --------------------------------------------------------------------------------------------------
# The monitors
# --------------------------------------------------------------------------------------------------


@runtime_checkable
class PerTestMonitor(Protocol):
    """A method whose monitor depends on the test's truth: ``for_test`` builds the monitor for one test.

    Only the evaluation has the truth, so such a method is a study, never a run-time monitor.
    """

    def for_test(self, test: TestCase): ...


class TrueEssentialStudy:
    """verf-light-true-e: VERF-Light given each test's exact relative pose instead of estimating it from the
    points (the paper's "true E" study: how good VERF-Light would be with a perfect essential matrix)."""

    def __init__(self, config: LightConfig, flow):
        self.config = config
        self._light = VerfLight(config, flow=flow)  # built once; each test gets a copy with its own estimator

    @property
    def flow(self):
        return self._light.flow

    def for_test(self, test: TestCase) -> VerfLight:
        import copy

        from verf.monitors.light import known_relative_pose

        gt_from_est = np.linalg.inv(test.world_from_gt) @ test.world_from_est
        monitor = copy.copy(self._light)
        monitor.given_relative_pose = known_relative_pose(gt_from_est, self.config.essential.threshold_px)
        return monitor


@dataclass(frozen=True)
class MonitorSet:
    """The monitors' configurations: one set for every scene (docs/protocol.md)."""

    light: LightConfig = field(default_factory=LightConfig)
    """VERF-Light (also used by verf-light-paper, verf-light-true-e and verf-fused)."""
    pnp: PnPMonitorConfig = field(default_factory=PnPMonitorConfig)
    """VERF-PnP (also used by verf-fused)."""
    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    """Disparity Check, the paper's baseline."""
    methods: tuple[Method, ...] = DEFAULT_METHODS
    """Which monitors to run: disparity, verf-pnp, verf-light; verf-light-paper is VERF-Light without rotation
    compensation (the paper's); verf-light-true-e is given each test's true relative pose (a study of the
    evaluation, not a monitor); verf-fused combines verf-light and verf-pnp at the paper's 0.5 cut-off and
    verf-fused-safe at the safe operating point (verf check's and verf monitor's default); both need verf-light and
    verf-pnp listed."""

    def __post_init__(self) -> None:
        check_types(self)

    def build(self) -> "Monitors":
        """The monitors, one flow backend per distinct flow config (set up once, shared)."""
        from dataclasses import replace

        from verf.errors import InvalidInputError
        from verf.monitors.fused import FusedConfig, VerfFused

        if set(FUSED) & set(self.methods) and not {"verf-light", "verf-pnp"} <= set(self.methods):
            raise InvalidInputError("verf-fused and verf-fused-safe combine verf-light and verf-pnp: list both among "
                                    "the methods")
        if len(set(self.methods)) != len(self.methods) or not self.methods:
            raise InvalidInputError(f"list each method once (at least one), got {self.methods}")
        backends: dict = {}

        def flow(config):
            if config.flow.backend not in backends:
                backends[config.flow.backend] = config.flow.setup()
            return backends[config.flow.backend]

        frame: dict = {}
        for m in self.methods:
            if m == "disparity":
                frame[m] = DisparityCheck(self.disparity, flow=flow(self.disparity))
            elif m == "verf-pnp":
                frame[m] = VerfPnP(self.pnp, flow=flow(self.pnp))
            elif m == "verf-light":
                frame[m] = VerfLight(self.light, flow=flow(self.light))
            elif m == "verf-light-paper":
                frame[m] = VerfLight(replace(self.light, compensate_rotation=False), flow=flow(self.light))
            elif m == "verf-light-true-e":
                frame[m] = TrueEssentialStudy(self.light, flow(self.light))
            elif m not in FUSED:
                raise InvalidInputError(f"unknown method {m!r}; choose from {', '.join(ALL_METHODS)}")
        fused = {m: VerfFused(FusedConfig(operating_point="safe" if m == "verf-fused-safe" else "calibrated",
                                          light=self.light, pnp=self.pnp), flow=flow(self.light))
                 for m in self.methods if m in FUSED}
        return Monitors(self.methods, frame, fused)


class Monitors:
    """A MonitorSet's monitors, built: ``verdicts`` runs them all on one frame."""

    def __init__(self, methods: Sequence[str], frame: dict, fused=None):
        self.methods = tuple(methods)
        self.frame = frame
        """The monitors that look at the frame, by method (a PerTestMonitor is built for each test)."""
        self.fused = fused or {}
        """verf-fused and verf-fused-safe by method (those asked for), which combine verf-light's and verf-pnp's
        verdicts."""

    def verdicts(self, image: np.ndarray, world_from_est: np.ndarray, intrinsics, epsilon: float, scene_map,
                 test: TestCase | None = None) -> dict[str, Verdict]:
        """Every method's verdict on one frame, in the order of ``methods``; rendering, gating and tracking once
        per shared setting (``verf.monitors.check_frame``). ``test`` is needed only by a PerTestMonitor."""
        from verf.errors import InvalidInputError

        monitors = []
        for name, m in self.frame.items():
            if isinstance(m, PerTestMonitor):
                if test is None:
                    raise InvalidInputError(f"{name} needs the test's true pose: it runs only in an evaluation")
                m = m.for_test(test)
            monitors.append(m)
        observations: dict = {}
        out = dict(zip(self.frame, check_frame(monitors, image, world_from_est, intrinsics, epsilon, scene_map,
                                               observations)))
        for name, fused in self.fused.items():
            light, pnp = self.frame["verf-light"], self.frame["verf-pnp"]
            shared = observations.get(light.observation_key) if light.observation_key == pnp.observation_key else None
            out[name] = fused.combine(out["verf-light"], out["verf-pnp"], shared=shared)
        return {m: out[m] for m in self.methods}


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------


def _angle_deg(a: Sequence[float] | None, b: np.ndarray) -> float:
    if a is None or np.linalg.norm(b) == 0:
        return float("nan")
    a = np.asarray(a, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def _num(x) -> float:
    return float("nan") if x is None else float(x)


@dataclass
class MethodResult:
    """One method's verdict on one test, with what the report needs of it (NaN where it does not apply)."""

    confidence: float
    accepted: bool
    verified: bool
    reason: str
    """Why it could not verify; empty when it could."""
    n: int
    """Good features on the render at the estimate."""
    n1: int
    """n': epipolar inliers (VERF-Light) / triangulated points (VERF-PnP)."""
    n2: int
    """n'': the points that vote."""
    direction_error_deg: float
    """Angle between the estimated and the true direction from the estimate to the truth."""
    est_rotation_deg: float
    """Estimated rotation between the estimate and the sensor camera."""
    offset_norm: float
    """VERF-PnP: length of the estimated offset."""
    corrected_error: float
    """VERF-PnP: position error of the corrected pose."""
    median_flow_test_px: float
    offset_std: float
    n_flow_consistent: float
    map_ncc: float
    """Map reliability (verf.monitors.reliability): median patch ZNCC of the render and the photo at the matches."""
    map_support: float
    """Fraction of the render's features that match the photo in flow and appearance."""
    map_spread: float
    """Fraction of the textured grid cells holding an agreeing match."""
    map_pnp_support: float
    """Fraction of the render's features that are inliers of the map-depth pose."""
    map_pnp_inliers: float
    """Fraction of the points placed on the map's depth that are inliers of the map-depth pose."""
    map_score: float
    """The map's own reliability score at the estimate (its ``reliability`` hook), NaN without one."""
    t_render: float
    t_flow: float
    t_geometry: float
    t_total: float

    @classmethod
    def from_verdict(cls, v: Verdict, test: TestCase) -> "MethodResult":
        x_gt, x_est = test.world_from_gt[:3, 3], test.world_from_est[:3, 3]
        corrected = float("nan")
        rel = dict(v.extras.get("reliability") or {})
        rel["ncc"] = rel.get("ncc_median")
        if v.corrected_world_from_cam is not None:
            corrected = float(np.linalg.norm(np.asarray(v.corrected_world_from_cam)[:3, 3] - x_gt))
        return cls(
            confidence=float(v.confidence), accepted=bool(v.accepted), verified=bool(v.verified), reason=v.reason or "",
            n=v.n_features, n1=v.n_inliers, n2=v.n_final, direction_error_deg=_angle_deg(v.direction_world, x_gt - x_est),
            est_rotation_deg=_num(v.rotation_error_deg), offset_norm=_num(v.offset_norm), corrected_error=corrected,
            median_flow_test_px=_num(v.extras.get("median_flow_test_px")), offset_std=_num(v.extras.get("offset_std")),
            n_flow_consistent=_num(v.extras.get("n_flow_consistent")),
            **{f"map_{k}": _num(rel.get(k)) for k in ("ncc", "support", "spread", "pnp_support", "pnp_inliers")},
            map_score=_num(rel.get("map_score")),
            t_render=v.times.render, t_flow=v.times.flow, t_geometry=v.times.geometry, t_total=v.times.total,
        )


_METHOD_FIELDS = [f.name for f in fields(MethodResult)]


@dataclass
class TestResult:
    """One test of the protocol and every method's result on it."""

    __test__ = False  # not a pytest test class

    test: int
    view: int
    regime: str
    position_error: float
    error_over_epsilon: float
    rotation_error_deg: float
    label: bool
    """Ground truth: the estimate is within epsilon."""
    altitude: float | None
    methods: dict[str, MethodResult]
    """By method name, in the order of the MonitorSet's methods."""

    def to_row(self) -> dict:
        """A flat CSV row: the test's columns, then METHOD.FIELD for each method."""
        row = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "methods"}
        for name, r in self.methods.items():
            for k in _METHOD_FIELDS:
                row[f"{name}.{k}"] = getattr(r, k)
        return row

    def to_jsonable(self) -> dict:
        """The row for strict JSON (results.json's rows): non-finite numbers are null."""
        return strict_jsonable(self.to_row())

    @classmethod
    def from_row(cls, row: dict, methods: Sequence[str]) -> "TestResult":
        """Back from ``to_row`` / ``to_jsonable`` (e.g. the rows of an earlier results.json) for the given methods."""
        def num(x):
            return float("nan") if x is None or x == "" else float(x)

        def flag(x):
            return x in (True, "True", "true", 1, "1")

        ms = {}
        for m in methods:
            vals = {k: row.get(f"{m}.{k}") for k in _METHOD_FIELDS}  # a field newer than the row: NaN
            for k in ("accepted", "verified"):
                vals[k] = flag(vals[k])
            for k in ("n", "n1", "n2"):
                vals[k] = int(num(vals[k])) if math.isfinite(num(vals[k])) else 0
            vals["reason"] = vals["reason"] or ""
            for k in _METHOD_FIELDS:
                if k not in ("accepted", "verified", "n", "n1", "n2", "reason"):
                    vals[k] = num(vals[k])
            ms[m] = MethodResult(**vals)
        alt = row.get("altitude")
        return cls(test=int(row["test"]), view=int(row["view"]), regime=str(row["regime"]),
                   position_error=num(row["position_error"]), error_over_epsilon=num(row["error_over_epsilon"]),
                   rotation_error_deg=num(row["rotation_error_deg"]), label=flag(row["label"]),
                   altitude=None if alt in (None, "") else float(alt), methods=ms)


# --------------------------------------------------------------------------------------------------
# Running the tests
# --------------------------------------------------------------------------------------------------


def _single_threaded() -> None:
    """One thread per worker process: the workers are the parallelism."""
    import cv2

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


class Worker:
    """Runs tests: holds the source, the monitor set and the seed, and builds the monitors on first use.

    Picklable (the built monitors stay behind), so it travels to worker processes and Ray actors,
    which each build their own monitors once.
    """

    def __init__(self, source: EvalSource, monitors: MonitorSet, seed: int):
        self.source, self.monitor_set, self.seed = source, monitors, seed
        self._monitors: Monitors | None = None

    def __getstate__(self):
        return {"source": self.source, "monitor_set": self.monitor_set, "seed": self.seed}

    def __setstate__(self, state):
        self.__init__(state["source"], state["monitor_set"], state["seed"])

    @property
    def monitors(self) -> Monitors:
        if self._monitors is None:
            self._monitors = self.monitor_set.build()
        return self._monitors

    def __call__(self, test: TestCase) -> TestResult:
        """One test, every method."""
        source = self.source
        rng = np.random.default_rng([self.seed, test.index])
        image = source.sensor_image(test.view, rng)
        verdicts = self.monitors.verdicts(image, test.world_from_est, source.intrinsics_of(test.view), test.epsilon,
                                          source.map, test=test)
        return TestResult(test=test.index, view=test.view, regime=test.regime, position_error=test.position_error,
                          error_over_epsilon=test.position_error / test.epsilon,
                          rotation_error_deg=test.rotation_error_deg, label=bool(test.label),
                          altitude=source.altitude_of(test.view),
                          methods={m: MethodResult.from_verdict(v, test) for m, v in verdicts.items()})

    run = __call__  # the name a Ray actor method is called by


_process_worker: Worker | None = None
"""The Worker of a pool process, set once by the pool's initializer (a pool task can only reach it so)."""


def _init_process(worker: Worker) -> None:
    global _process_worker
    _single_threaded()
    _process_worker = worker
    worker.monitors  # build them once, before the first test


def _run_in_process(test: TestCase) -> TestResult:
    assert _process_worker is not None, "the pool initializer sets the worker"
    return _process_worker(test)


def _run_process_pool(worker: Worker, tests: Sequence[TestCase], workers: int) -> Iterator[TestResult]:
    # spawn, not fork: a forked child can deadlock on thread pools (OpenBLAS, OpenCV) that the
    # parent started. Each worker receives the source once and builds its own ray-casting structure.
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_process, initargs=(worker,)) as pool:
        yield from pool.imap_unordered(_run_in_process, tests, chunksize=2)


class _RayWorker:
    """A Ray actor around a Worker: built once per actor, then runs tests."""

    def __init__(self, worker: Worker):
        _single_threaded()
        self.worker = worker
        worker.monitors

    def run(self, test: TestCase) -> TestResult:
        return self.worker(test)


def _run_ray(worker: Worker, tests: Sequence[TestCase], workers: int, address: str | None) -> Iterator[TestResult]:
    from verf.errors import BackendUnavailableError

    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise BackendUnavailableError("--executor ray needs Ray; install it with: pip install 'verf[ray]'") from None
    started = not ray.is_initialized()
    if started:
        # None: a local Ray on this machine; "auto": the cluster this machine is part of; "ray://HOST:10001": a
        # remote cluster's client server. verf must be installed on every node (same version).
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    n = min(n, len(tests))
    actor = ray.remote(num_cpus=1)(_RayWorker)
    from verf.datasets.shared_frames import frames_by_copy

    with frames_by_copy():  # an actor may run on another node, which cannot map this machine's frames file
        ref = ray.put(worker)  # the source travels once to the object store, not once per actor
    actors = [actor.remote(ref) for _ in range(n)]
    try:
        yield from ActorPool(actors).map_unordered(lambda a, t: a.run.remote(t), list(tests))
    finally:  # the actors hold the source and a CPU each: free them, and the Ray verf started
        for a in actors:
            ray.kill(a)
        if started:
            ray.shutdown()


def run_tests(source: EvalSource, tests: Sequence[TestCase], monitors: MonitorSet, seed: int, workers: int = 0,
              progress: bool = True, desc: str = "tests", executor: Executor = "process",
              ray_address: str | None = None) -> list[TestResult]:
    """Every test with every monitor; results in test order.

    executor "process": a pool of local processes (workers=0: every core; 1, or fewer than 4 tests: in this
    process). "ray": Ray actors, on a local Ray (ray_address None, unless Ray is already initialised) or a
    cluster ("auto", "ray://HOST:10001"); workers=0 uses every CPU of the cluster.
    """
    worker = Worker(source, monitors, seed)
    worker.monitors  # fail here, not in every worker, on a bad monitor set or flow backend
    bar = progress_bar(total=len(tests), desc=desc, disable=not progress, unit="test", dynamic_ncols=True)
    if executor == "ray":
        results_iter = _run_ray(worker, tests, workers, ray_address)
    elif executor == "process":
        n = workers or os.cpu_count() or 1
        results_iter = map(worker, tests) if n == 1 or len(tests) < 4 else _run_process_pool(worker, tests, n)
    else:
        from verf.errors import InvalidInputError

        raise InvalidInputError(f"unknown executor {executor!r}; choose process or ray")
    results: list[TestResult] = []
    try:
        for r in results_iter:
            results.append(r)
            bar.update()
    finally:
        bar.close()
    results.sort(key=lambda r: r.test)
    return results
