"""What every monitor shares: the verdict, stage timing and input checks."""

from __future__ import annotations

import math
import numbers
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Iterator, Protocol

import numpy as np

from verf.camera import Intrinsics, check_image
from verf.errors import InvalidInputError, VerfError
from verf.maps.base import SceneMap, check_map
from verf.maps.base import render_checked as map_render_checked
from verf.poses import check_pose


@dataclass
class StageTimes:
    """Wall time per stage of one check, seconds. Stages that ran at once on two cores (``verf.parallel``)
    each count their own wall time, so the stages can sum to more than ``total``, the check's wall time."""

    render: float = 0.0
    flow: float = 0.0
    geometry: float = 0.0
    total: float = 0.0

    @property
    def monitor(self) -> float:
        """Everything but map rendering: the monitor's own work."""
        return self.total - self.render

    def __add__(self, other: "StageTimes") -> "StageTimes":
        """The times of two pieces of work done one after the other."""
        return StageTimes(**{k: getattr(self, k) + getattr(other, k) for k in vars(self)})

    def __mul__(self, k: float) -> "StageTimes":
        """These times k times over (work counted by k monitors)."""
        return StageTimes(**{name: getattr(self, name) * k for name in vars(self)})

    def __sub__(self, other: "StageTimes") -> "StageTimes":
        """These times without ``other``'s, which they include (a shared observation counted twice)."""
        return StageTimes(**{k: max(getattr(self, k) - getattr(other, k), 0.0) for k in vars(self)})


class Stopwatch:
    """Adds wall time to named stages; ``start`` carries the times of work done before (a shared observation)."""

    def __init__(self, start: StageTimes | None = None) -> None:
        self.times = StageTimes(**vars(start)) if start is not None else StageTimes()
        self._before = self.times.total
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            setattr(self.times, name, getattr(self.times, name) + time.perf_counter() - t)

    def add(self, times: StageTimes, elapsed: bool) -> None:
        """Count work timed by another stopwatch in these stages; ``elapsed``: also in the total (work done
        earlier, outside this stopwatch's time, e.g. reused from a shared observation)."""
        for stage in ("render", "flow", "geometry"):
            setattr(self.times, stage, getattr(self.times, stage) + getattr(times, stage))
        if elapsed:
            self._before += times.total

    def finish(self) -> StageTimes:
        self.times.total = self._before + time.perf_counter() - self._t0
        return self.times


@dataclass
class Verdict:
    """A monitor's answer for one pose estimate."""

    method: str
    """'verf-light', 'verf-pnp' or 'disparity'."""
    confidence: float
    """Confidence in [0, 1] that the estimated position is within epsilon of the truth."""
    accepted: bool
    """True when confidence >= the cut-off: the estimate is judged within epsilon."""
    epsilon: float
    verified: bool = True
    """False when the check could not be carried out (see reason); confidence is then 0."""
    reason: str | None = None
    """Why the check could not verify, or None."""
    n_features: int = 0
    """n: good-features-to-track points on the render at the estimate."""
    n_inliers: int = 0
    """n': points consistent with the estimated epipolar geometry (Light) / triangulated (PnP)."""
    n_final: int = 0
    """n'': points left after all filters, the ones that vote."""
    direction_world: list[float] | None = None
    """Estimated unit direction from the estimate towards the true position, world frame."""
    offset_world: list[float] | None = None
    """VERF-PnP: estimated offset from the estimate to the true position, world frame and units."""
    offset_norm: float | None = None
    """VERF-PnP: its length."""
    rotation_error_deg: float | None = None
    """Estimated rotation between the estimate and the sensor camera, degrees."""
    corrected_world_from_cam: list[list[float]] | None = None
    """VERF-PnP: the pose corrected by PnP (the paper's appendix); None when not available or rejected."""
    correction_accepted: bool | None = None
    """VERF-PnP with validate_correction: whether VERF-Light found the corrected pose within epsilon."""
    times: StageTimes = field(default_factory=StageTimes)
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # A verdict never accepts what it could not verify, and never carries a non-finite confidence.
        if not self.verified or not math.isfinite(self.confidence):
            self.verified, self.accepted, self.confidence = False, False, 0.0
            self.reason = self.reason or "cannot verify: the confidence came out as a non-finite number"

    def to_dict(self) -> dict:
        """Every field as strict JSON values (non-finite numbers become null)."""
        d = asdict(self)
        d["times"]["monitor"] = self.times.monitor
        return strict_jsonable(d)

    def summary(self) -> str:
        status = "ACCEPT" if self.accepted else ("REJECT" if self.verified else "CANNOT VERIFY")
        lines = [f"{self.method}: {status}  confidence {self.confidence:.3f} (epsilon {self.epsilon:g})"]
        if not self.verified:
            lines.append(f"  {self.reason}")
        elif "too_close_to_call" in self.extras:
            lines.append(f"  {self.extras['too_close_to_call']}")
        lines.append(f"  points n={self.n_features} n'={self.n_inliers} n''={self.n_final}")
        if self.rotation_error_deg is not None:
            lines.append(f"  estimated rotation error {self.rotation_error_deg:.3f} deg")
        if self.direction_world is not None:
            lines.append("  direction to truth (world) [" + ", ".join(f"{v:+.3f}" for v in self.direction_world) + "]")
        if self.offset_norm is not None:
            lines.append(f"  estimated offset {self.offset_norm:.4g} ({self.offset_norm / self.epsilon:.2f} epsilon)")
        t = self.times
        lines.append(
            f"  time: render {1e3 * t.render:.1f} ms, flow {1e3 * t.flow:.1f} ms, geometry {1e3 * t.geometry:.1f} ms, "
            f"total {1e3 * t.total:.1f} ms"
        )
        return "\n".join(lines)


class Monitor(Protocol):
    name: str

    def check(
        self, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
        scene_map: SceneMap,
    ) -> Verdict:
        ...


def check_config(config, positive: tuple[str, ...] = (), fractions: tuple[str, ...] = (),
                 counts: tuple[str, ...] = (), nonnegative: tuple[str, ...] = ()) -> None:
    """A monitor setting out of range is an InvalidInputError naming the field (a careless --light.sigma-px -1
    would otherwise run, and answer nonsense): ``positive`` finite > 0, ``fractions`` in [0, 1], ``counts``
    whole numbers >= 0, ``nonnegative`` finite >= 0."""
    name = type(config).__name__
    for field_name in positive + fractions + counts + nonnegative:
        v = getattr(config, field_name)
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
            raise InvalidInputError(f"{name}.{field_name} must be a finite number, got {v!r:.40}")
        v = float(v)
        if field_name in positive and not v > 0:
            raise InvalidInputError(f"{name}.{field_name} must be positive, got {v:g}")
        if field_name in fractions and not 0.0 <= v <= 1.0:
            raise InvalidInputError(f"{name}.{field_name} must be in [0, 1], got {v:g}")
        if field_name in counts and (v < 0 or v != int(v)):
            raise InvalidInputError(f"{name}.{field_name} must be a whole number >= 0, got {v:g}")
        if field_name in nonnegative and v < 0:
            raise InvalidInputError(f"{name}.{field_name} must be >= 0, got {v:g}")


MAX_EPSILON = 1e12
"""Largest epsilon, map units: the monitors render cameras a few epsilon away, which must stay a finite pose."""


def check_epsilon(epsilon: object) -> float:
    """epsilon as a positive finite float; numbers only (no bool, str, bytes, complex, None)."""
    if isinstance(epsilon, np.ndarray) and epsilon.ndim == 0:
        epsilon = epsilon[()]
    if isinstance(epsilon, (bool, np.bool_)) or not isinstance(epsilon, numbers.Real):
        raise InvalidInputError(
            f"epsilon must be a number (a distance in the map's units), got {type(epsilon).__name__} {epsilon!r:.60}"
        )
    try:
        e = float(epsilon)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(f"epsilon must be a finite number, got {epsilon!r:.60}") from None
    if not math.isfinite(e) or e <= 0:
        raise InvalidInputError(f"epsilon must be a positive finite distance in the map's units, got {epsilon!r:.60}")
    if e > MAX_EPSILON:
        raise InvalidInputError(
            f"epsilon {e:g} is too large (at most {MAX_EPSILON:g} map units): the monitors render cameras a few "
            "epsilon from the estimate; state epsilon in the map's units"
        )
    return e


def check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate a check's inputs at the API boundary; returns (image float32, pose float64, epsilon)."""
    if not isinstance(intrinsics, Intrinsics):
        raise InvalidInputError(f"intrinsics must be a verf.Intrinsics, got {type(intrinsics).__name__}")
    pose = check_pose(world_from_est, "world_from_est")
    eps = check_epsilon(epsilon)
    image = check_image(sensor_image, "sensor_image", shape=intrinsics.shape)
    check_map(scene_map)  # an instance whose render(intrinsics, world_from_cam) can be called
    return image, pose, eps


def render_checked(scene_map: SceneMap, intrinsics: Intrinsics, world_from_cam: np.ndarray, what: str) -> np.ndarray:
    """Render and make sure the map kept its contract (MapRenderError naming the map and pose otherwise).

    The pose of a derived view (test, stereo right) is checked first: if the inputs put it out of range, that is
    an input error, not the map's.
    """
    try:
        check_pose(world_from_cam, f"the {what} camera")
    except InvalidInputError as e:
        raise InvalidInputError(f"{e}; it is derived from world_from_est and epsilon, so one of them is out of range") \
            from None
    return map_render_checked(scene_map, intrinsics, world_from_cam, what)


def unverified(method: str, epsilon: float, reason: str, cutoff: float, **kw) -> Verdict:
    """An honest 'cannot verify': confidence 0, never accepted, with the reason."""
    if not reason.startswith("cannot verify"):
        reason = "cannot verify: " + reason
    return Verdict(method=method, confidence=0.0, accepted=False, epsilon=epsilon, verified=False, reason=reason, **kw)


def decided(method: str, confidence: float, cutoff: float, epsilon: float, **kw) -> Verdict:
    """A verdict from a confidence; a confidence that is not a finite number is a 'cannot verify', not a 0."""
    q = float(confidence)
    if not math.isfinite(q):
        return unverified(method, epsilon, "the confidence came out as a non-finite number", cutoff, **kw)
    q = min(1.0, max(0.0, q))
    return Verdict(method=method, confidence=q, accepted=q >= cutoff, epsilon=epsilon, **kw)


def strict_jsonable(obj):
    """obj with every non-finite float replaced by None and numpy values made plain, for strict JSON."""
    if isinstance(obj, dict):
        return {str(k): strict_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj
