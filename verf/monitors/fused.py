"""verf-fused: one calibrated probability from VERF-Light, VERF-PnP and the estimated rotation error.

A logistic model on a few features of the two verdicts (each monitor's confidence and whether it
could verify, VERF-PnP's offset in epsilon, the estimated rotation error). Its coefficients are
fitted on the built-in synthetic scenes only and ship with the package
(``fused_calibration.json``); ``python -m verf.evaluation.fit_fusion RUN_FOLDER...`` refits them
from evaluation run folders. It also carries a split-conformal threshold: on the calibration
scenes, at most ``alpha`` of the estimates whose error is at least epsilon score above it, so
accepting only above it bounds the false-accept rate by ``alpha`` for frames exchangeable with
the calibration set (docs/protocol.md says how this holds up on scenes it never saw).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from verf.config_checks import check_types
from verf.errors import InvalidInputError
from verf.monitors.base import StageTimes, Verdict, unverified
from verf.monitors.common import check_frame
from verf.monitors.light import LightConfig, VerfLight
from verf.monitors.pnp import PnPMonitorConfig, VerfPnP

FEATURES = ("light_confidence", "light_verified", "pnp_confidence", "pnp_verified", "pnp_offset_eps",
            "rotation_deg")


def feature_vector(light_confidence: float, light_verified: bool, pnp_confidence: float, pnp_verified: bool,
                   pnp_offset_eps: float | None, rotation_deg: float | None) -> np.ndarray:
    """The model's inputs; a monitor that could not verify contributes zeros and its flag."""
    d = pnp_offset_eps if (pnp_verified and pnp_offset_eps is not None and math.isfinite(pnp_offset_eps)) else 0.0
    rot = rotation_deg if (rotation_deg is not None and math.isfinite(rotation_deg)) else 0.0
    return np.array([light_confidence if light_verified else 0.0, float(light_verified),
                     pnp_confidence if pnp_verified else 0.0, float(pnp_verified), min(d, 4.0), min(rot, 5.0)])


def features(light: Verdict, pnp: Verdict) -> np.ndarray:
    """The model's inputs from the two verdicts on one frame."""
    d = pnp.offset_norm / pnp.epsilon if pnp.offset_norm is not None else None
    rot = pnp.rotation_error_deg if pnp.verified else (light.rotation_error_deg if light.verified else None)
    return feature_vector(light.confidence, light.verified, pnp.confidence, pnp.verified, d, rot)


@dataclass(frozen=True)
class FusionCalibration:
    """A fitted logistic model and its conformal threshold."""

    weights: tuple[float, ...]
    bias: float
    conformal_threshold: float
    """Accept only above this probability to bound the false-accept rate by ``alpha``."""
    alpha: float
    fitted_on: tuple[str, ...] = ()
    """The run folders (scenes) the model was fitted on."""
    n_calibration: int = 0

    def probability(self, x: np.ndarray) -> float:
        z = float(np.dot(self.weights, x) + self.bias)
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0

    @staticmethod
    def load(path: str | Path | None = None) -> "FusionCalibration":
        """The shipped calibration, or one written by ``verf.evaluation.fit_fusion``."""
        try:
            text = (Path(path).read_text() if path is not None
                    else resources.files("verf.monitors").joinpath("fused_calibration.json").read_text())
            d = json.loads(text)
            cal = FusionCalibration(tuple(float(w) for w in d["weights"]), float(d["bias"]),
                                    float(d["conformal_threshold"]), float(d["alpha"]), tuple(d.get("fitted_on", ())),
                                    int(d.get("n_calibration", 0)))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InvalidInputError(f"cannot read the fusion calibration {path or 'shipped with verf'}: {e}") from None
        if len(cal.weights) != len(FEATURES) or not all(math.isfinite(w) for w in (*cal.weights, cal.bias)):
            raise InvalidInputError(f"the fusion calibration must hold {len(FEATURES)} finite weights ({FEATURES})")
        return cal

    def to_json(self) -> str:
        return json.dumps({"features": FEATURES, "weights": list(self.weights), "bias": self.bias,
                           "conformal_threshold": self.conformal_threshold, "alpha": self.alpha,
                           "fitted_on": list(self.fitted_on), "n_calibration": self.n_calibration}, indent=2)


@dataclass(frozen=True)
class FusedConfig:
    """verf-fused: the two monitors it combines and how it decides."""

    operating_point: str = "calibrated"
    """calibrated: accept when the fused probability >= 0.5 (the paper's cut-off); conformal: accept only above the
    conformal threshold (false-accept rate at most alpha on frames like the calibration scenes); safe: accept only
    when the monitors are confident the error is below epsilon (see ``safe_pnp_confidence``): a call too close to
    make is a reject, and the verdict says so. ``verf check`` and ``verf monitor`` default to safe."""
    safe_pnp_confidence: float = 0.7
    """With operating_point=safe, accept only when the fused probability is above the conformal threshold, both
    monitors verified and accepted, and VERF-PnP's P(|offset| < epsilon) is at least this (its one-sided bound: with
    its sigma of 0.1 epsilon, 0.7 asks for an offset of at most 0.948 epsilon). On the development sources, good and
    bad maps, every value from 0.5 to 0.95 left the same pooled false-accept rate (none; benchmarks/
    map_reliability.py safe, results/map_reliability.json). 0.7 is a margin of 5 % of epsilon against an offset
    measured short: it covers the largest median shortfall near epsilon that VERF-PnP's second pass left on a
    development source (3.8 %, the room's jittered mesh; 1.1 % on LLFF fern; docs/design.md, "Short offsets near
    epsilon"), at 0.6 points of pooled accuracy there against 0.5."""
    calibration: str | None = None
    """A calibration file from `python -m verf.evaluation.fit_fusion` (None: the one shipped with verf)."""
    light: LightConfig = field(default_factory=LightConfig)
    pnp: PnPMonitorConfig = field(default_factory=PnPMonitorConfig)

    def __post_init__(self) -> None:
        check_types(self)


class VerfFused:
    """Runs VERF-Light and VERF-PnP on a frame (sharing their first step) and fuses their verdicts."""

    def __init__(self, config: FusedConfig = FusedConfig(), flow=None):
        if config.operating_point not in ("calibrated", "conformal", "safe"):
            raise InvalidInputError(f"operating_point must be calibrated, conformal or safe, got {config.operating_point!r}")
        if not 0.0 <= config.safe_pnp_confidence <= 1.0:
            raise InvalidInputError(f"safe_pnp_confidence must lie in [0, 1], got {config.safe_pnp_confidence!r}")
        self.config = config
        self.name = "verf-fused-safe" if config.operating_point == "safe" else "verf-fused"
        self.calibration = FusionCalibration.load(config.calibration)
        self.light = VerfLight(config.light, flow=flow)
        self.pnp = VerfPnP(config.pnp, flow=flow if flow is not None else self.light.flow)

    @property
    def cutoff(self) -> float:
        return self.calibration.conformal_threshold if self.config.operating_point in ("conformal", "safe") else 0.5

    def check(self, sensor_image, world_from_est, intrinsics, epsilon, scene_map) -> Verdict:
        observations: dict = {}
        light, pnp = check_frame([self.light, self.pnp], sensor_image, world_from_est, intrinsics, epsilon, scene_map,
                                 observations)
        return self.combine(light, pnp, shared=observations.get(self.light.observation_key)
                            if self.light.observation_key == self.pnp.observation_key else None)

    def combine(self, light: Verdict, pnp: Verdict, shared=None) -> Verdict:
        """The fused verdict from the two monitors' verdicts on one frame.

        Its times are both monitors' work; ``shared``, the observation both verdicts were decided on (if they shared
        one), is counted once, and so is the work they reused from it (the map-depth pose).
        """
        once = StageTimes()
        if shared is not None:  # the observation, and the SharedWork pieces reused from it (the map-depth pose),
            once = shared.times  # which every monitor that used them counts
            for reused in shared.shared.values():
                once = once + reused.times * (reused.uses - 1)
        times = light.times + pnp.times - once
        if not light.verified and not pnp.verified:
            return unverified(self.name, light.epsilon, f"neither monitor could verify (verf-light: {light.reason}; "
                              f"verf-pnp: {pnp.reason})", self.cutoff, n_features=light.n_features, times=times)
        p = self.calibration.probability(features(light, pnp))
        src = pnp if pnp.verified else light
        # The conformal bound counts scores above the threshold, so it accepts strictly above it.
        accepted = p > self.cutoff if self.config.operating_point in ("conformal", "safe") else p >= self.cutoff
        extras = {}
        if accepted and not (light.verified and light.accepted) and not (pnp.verified and pnp.accepted):
            # The fusion weighs the monitors' calls; it never accepts what neither accepted (a logistic model
            # extrapolates: a bad map's large estimated rotation once scored 0.87 with both monitors against).
            accepted = False
            extras["neither_monitor_accepted"] = True
        if self.config.operating_point == "safe":
            why = self._too_close(light, pnp, p)
            if why is not None:
                # a frame the paper's cut-off would accept is a call too close to make; any other is a plain reject
                if accepted or p >= 0.5:
                    extras["too_close_to_call"] = why
                accepted = False
        return Verdict(
            method=self.name, confidence=p, accepted=accepted, epsilon=light.epsilon, n_features=src.n_features, n_inliers=src.n_inliers,
            n_final=src.n_final, direction_world=src.direction_world, offset_world=pnp.offset_world,
            offset_norm=pnp.offset_norm, rotation_error_deg=src.rotation_error_deg,
            corrected_world_from_cam=pnp.corrected_world_from_cam, times=times,
            extras={"verf-light": light.confidence if light.verified else None,
                    "verf-pnp": pnp.confidence if pnp.verified else None, "operating_point": self.config.operating_point,
                    "threshold": self.cutoff, **extras},
        )

    def _too_close(self, light: Verdict, pnp: Verdict, p: float) -> str | None:
        """Why the safe operating point will not accept this frame, or None when it may."""
        c = self.config
        if not pnp.verified:
            return ("too close to call: verf-pnp could not verify, and verf-light alone measures no offset to bound "
                    "the error with")
        if light.verified and light.accepted != pnp.accepted:
            return (f"too close to call: the monitors disagree (verf-light {light.confidence:.2f}, verf-pnp "
                    f"{pnp.confidence:.2f})")
        if pnp.confidence < c.safe_pnp_confidence:
            return (f"too close to call: the measured offset is {pnp.offset_norm / pnp.epsilon:.2f} epsilon; "
                    f"P(error < epsilon) = {pnp.confidence:.2f} < {c.safe_pnp_confidence:g}")
        if not p > self.cutoff:
            return f"too close to call: the fused probability {p:.3f} is not above the conformal threshold {self.cutoff:.3f}"
        return None


_SAFE: "VerfFused | None" = None


def fuse_safe(verdicts) -> Verdict | None:
    """verf-fused at its safe operating point from {method: Verdict} of one frame (VERF-Light's and VERF-PnP's), or
    None without both: the default decision of ``verf monitor`` and ``verf check``."""
    global _SAFE
    if "verf-light" not in verdicts or "verf-pnp" not in verdicts:
        return None
    if _SAFE is None:
        _SAFE = VerfFused(FusedConfig(operating_point="safe"))
    return _SAFE.combine(verdicts["verf-light"], verdicts["verf-pnp"])
