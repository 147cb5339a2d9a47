"""One frame of a run: checking it with the chosen monitors, deciding, and its result record.

The checking half (:class:`FrameChecker`) is a pure function of (image, estimate): it runs in
worker processes. The deciding half (alerts) needs the frames in order and runs in the parent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.errors import InvalidInputError
from verf.monitors.base import strict_jsonable
from verf.monitoring.alerts import AlertConfig, Decision

MONITOR_NAMES = ("verf-light", "verf-pnp", "disparity")

FuseFn = Callable[[Mapping[str, object]], object]
"""The fused-verdict hook: takes {method: Verdict} of one frame and returns one Verdict-like object
(with .verified, .accepted, .confidence, .reason), or None when it has no opinion. The default decision
(decide_by 'safe') is ``verf.monitors.fused.fuse_safe``; another, passed as ``MonitoringConfig(fuse=...)``
(a module-level function, so that worker processes can receive it), replaces it."""


@dataclass(frozen=True)
class MonitoringConfig:
    """Which monitors judge each frame, how their verdicts become one decision, and the alert rule."""

    methods: tuple[str, ...] = ("verf-light", "verf-pnp")
    """Monitors run on every frame, of verf-light, verf-pnp and disparity."""
    decide_by: str = "safe"
    """How verdicts become a frame's decision: 'safe' (the default: verf-fused at its safe operating point, which
    accepts only when VERF-Light and VERF-PnP both verified and are confident the error is below epsilon; needs both
    monitors, and acts as 'any' with fewer), 'any' (reject when any verified monitor rejects), 'all' (reject only when every verified monitor
    rejects) or one monitor's name. Cannot-verify when no monitor verified. Ignored when ``fuse`` is set."""
    alert: AlertConfig = field(default_factory=AlertConfig)
    flow: str = "dis"
    """Dense flow backend of every monitor."""
    fuse: FuseFn | None = None
    """Hook for a fused verdict (see FuseFn). None: use decide_by."""

    def __post_init__(self) -> None:
        check_types(self)
        if not self.methods:
            raise InvalidInputError("choose at least one monitor (methods)")
        bad = [m for m in self.methods if m not in MONITOR_NAMES]
        if bad:
            raise InvalidInputError(f"unknown monitor(s) {bad}; choose from {MONITOR_NAMES}")
        if len(set(self.methods)) != len(self.methods):
            raise InvalidInputError(f"methods lists a monitor twice: {self.methods}")
        if self.decide_by == "safe":
            pass  # with fewer than both of verf-light and verf-pnp there is nothing to fuse: it acts as 'any'
        elif self.decide_by not in ("any", "all") and self.decide_by not in self.methods:
            raise InvalidInputError(
                f"decide_by must be 'safe', 'any', 'all' or one of the chosen monitors {self.methods}, got "
                f"{self.decide_by!r}")


def verdict_record(v) -> dict:
    """The parts of a Verdict a run log keeps (strict JSON: no NaN)."""
    def num(x):
        return None if x is None or not math.isfinite(float(x)) else float(x)

    return {
        "confidence": num(v.confidence) or 0.0, "accepted": bool(v.accepted), "verified": bool(v.verified),
        "reason": v.reason, "n_final": int(v.n_final), "offset_norm": num(v.offset_norm),
        "rotation_error_deg": num(v.rotation_error_deg), "time_s": num(v.times.total),
    }


def decide(verdicts: Mapping[str, dict], decide_by: str, fused: dict | None = None) -> Decision:
    """Verdict records of one frame -> 'accept', 'reject' or 'cannot-verify'.

    A verdict with verified=False is "cannot verify", never a vote for the estimate.
    """
    if fused is not None:
        if not fused["verified"]:
            return "cannot-verify"
        return "accept" if fused["accepted"] else "reject"
    if decide_by in ("any", "all", "safe"):  # safe without both monitors to fuse: as any
        votes = [v["accepted"] for v in verdicts.values() if v["verified"]]
        if not votes:
            return "cannot-verify"
        ok = all(votes) if decide_by == "any" else any(votes)
        return "accept" if ok else "reject"
    v = verdicts[decide_by]
    if not v["verified"]:
        return "cannot-verify"
    return "accept" if v["accepted"] else "reject"


@dataclass
class FrameResult:
    """Everything about one frame of a run: what was checked, the verdicts, the decision and the alert state."""

    index: int
    """Frame number in the run, from 0."""
    timestamp: float
    """Seconds (the image's time stamp)."""
    status: str
    """'checked', 'skipped' (the real-time budget ran out), or 'no-estimate' (no pose within the association tolerance)."""
    decision: str | None = None
    """'accept', 'reject', 'cannot-verify', or None when the frame was not checked."""
    verdicts: dict = field(default_factory=dict)
    """{method: verdict record} of each monitor (see verdict_record)."""
    fused: dict | None = None
    """The fused verdict that decided the frame (decide_by 'safe', or MonitoringConfig.fuse), or None."""
    alert: bool = False
    """The alert state after this frame (k-of-n rule)."""
    blind: bool = False
    """The blind state after this frame (a run of cannot-verify frames)."""
    events: list[str] = field(default_factory=list)
    """'alert-raised', 'alert-cleared', 'blind-raised', 'blind-cleared' at this frame."""
    reason: str | None = None
    """Why the frame was skipped, had no estimate, or could not be verified."""
    latency_s: float | None = None
    """Wall time of the frame's checks (and in real-time mode, of its wait in the queue too)."""
    position_est: list[float] | None = None
    """The estimated camera centre, world frame."""
    true_error: float | None = None
    """With ground truth: distance between the estimated and the true camera centre."""
    true_error_over_epsilon: float | None = None
    true_rotation_error_deg: float | None = None

    @property
    def state(self) -> str:
        if self.alert and self.blind:
            return "alert+blind"
        return "alert" if self.alert else ("blind" if self.blind else "ok")

    def to_dict(self) -> dict:
        from dataclasses import asdict

        d = asdict(self)
        d["state"] = self.state
        return strict_jsonable(d)


class FrameChecker:
    """Runs the chosen monitors on one frame through ``verf.monitors.check_frame``, which renders at the
    estimate, gates the sensor image (a blank or dead frame is 'cannot verify') and tracks features once
    for all of them."""

    def __init__(self, scene_map, intrinsics: Intrinsics, epsilon: float, config: MonitoringConfig = MonitoringConfig()):
        from verf.monitors import DisparityCheck, DisparityConfig, FlowSettings, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP
        from verf.monitors.base import check_epsilon

        if not isinstance(intrinsics, Intrinsics):
            raise InvalidInputError(f"intrinsics must be a verf.Intrinsics, got {type(intrinsics).__name__}")
        if not callable(getattr(scene_map, "render", None)):
            raise InvalidInputError(f"scene_map must have render(intrinsics, world_from_cam), got {type(scene_map).__name__}")
        self.epsilon = check_epsilon(epsilon)
        self.intrinsics = intrinsics
        self.scene_map = scene_map
        self.config = config
        from verf.flow import flow_preset

        fs = FlowSettings(backend=flow_preset(config.flow))
        flow = fs.setup()
        build = {
            "verf-light": lambda: VerfLight(LightConfig(flow=fs), flow=flow),
            "verf-pnp": lambda: VerfPnP(PnPMonitorConfig(flow=fs), flow=flow),
            "disparity": lambda: DisparityCheck(DisparityConfig(flow=fs), flow=flow),
        }
        self.monitors = {m: build[m]() for m in config.methods}

    def check(self, image: np.ndarray, world_from_est: np.ndarray) -> tuple[dict, dict | None, str | None]:
        """-> ({method: verdict record}, fused record or None, the reason when no monitor could verify)."""
        from verf.monitors import check_frame

        verdicts = check_frame(list(self.monitors.values()), image, world_from_est, self.intrinsics, self.epsilon,
                               self.scene_map)
        raw = dict(zip(self.monitors, verdicts))
        fused = None
        fuse = self.config.fuse
        if fuse is None and self.config.decide_by == "safe":
            from verf.monitors.fused import fuse_safe as fuse
        if fuse is not None:
            fv = fuse(raw)
            fused = verdict_record(fv) if fv is not None else None
        return {m: verdict_record(v) for m, v in raw.items()}, fused, None


def first_reason(verdicts: Mapping[str, dict], names: Sequence[str]) -> str | None:
    for n in names:
        r = verdicts.get(n, {}).get("reason")
        if r:
            return f"{n}: {r}"
    return None
