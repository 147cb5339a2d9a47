"""Built-in drift runs: recorded runs with exact truth, made here, one per profile of error.

The truth follows the scene's camera path (its views, interpolated: positions linearly, rotations by
slerp, at 10 Hz). The estimate is what a visual-odometry front end gives, in epsilon units. Every run
has a small rotation error throughout (a random walk of 0.01 deg per frame, reset at relocalisation)
and is drawn from a seed: the seed changes the error's realisation (directions, random walks), the
sensor noise of every photo and where a faulty frame's blur or occluder falls. The phases are given as
fractions of the run so that a short run (for tests) has all of them. Runs are named
``SCENE-PROFILE``: ``room-drift``, ``terrain-drift``, ``room-slow-drift``, ... (``tiny-...`` for tests).

Profiles (``PROFILES``):

- ``drift`` (:class:`DriftPlan`):
  1. a small wandering error (a random walk, steps of 0.02 epsilon, kept under 0.4 epsilon);
  2. drift: a random walk with a steady bias of ``drift_per_frame`` epsilon per frame, so the error
     grows past epsilon;
  3. a relocalisation that snaps the error back to 0.1 epsilon;
  4. a sudden jump of 3 epsilon in a random direction, held for a few frames, then a second
     relocalisation;
  5. a camera dropout: a stretch of blank (dark, noisy) frames while the estimate stays good.
- ``slow-drift`` (:class:`SlowDriftPlan`): the error starts at 0.3 epsilon and grows by 0.02 epsilon per
  frame along one direction (with 0.01 epsilon of jitter per axis), so it crosses epsilon 35 frames
  after the drift starts (``events["expected_crossing"]``), until a relocalisation.
- ``hover`` (:class:`HoverPlan`): after a good start the error's norm hovers around epsilon, 1 + 0.1 x a
  smooth random process (an AR(1), unit variance), clipped to [0.8, 1.2] epsilon, in a slowly turning
  direction; then a relocalisation. Many short spans over epsilon, and many frames too close to call.
- ``intermittent`` (:class:`FaultPlan`): the ``drift`` profile's first half (wander, a drift past
  epsilon, a relocalisation) while every ``every``-th frame is faulty, and two short bursts of
  ``burst`` consecutive faulty frames; a faulty frame is motion-blurred (35 px on the room), half
  occluded by an object the map does not hold, or black (the kinds take turns; a burst is black or
  blurred throughout; ``events["faulty"]``). Blurred and black frames are unverifiable; an occluded
  one keeps half the view, so a monitor may verify it (scored by ``scoring.score_faults``).
- ``bad-map`` (:class:`BadMapPlan`): for a stretch of the path the map is poor: the monitors render
  ``verf.evaluation.bad_maps.degraded_mesh_map`` (vertices jittered by epsilon, texture blurred by 4
  texels) there and the scene's own map elsewhere (:class:`RegionalMap`), while the estimate stays good;
  after the stretch, a drift past epsilon and a relocalisation. The monitor should go blind there
  ("cannot verify: the map is unreliable here"), neither accept nor alarm.

Every run's ``events`` hold the frames of its phases; ``events["unverifiable"]`` lists the spans
[first, last + 1) of frames no monitor should verify (dropout, black and blurred frames, the bad-map stretch),
which ``verf.monitoring.scoring.score_blind`` scores.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from verf.config_checks import check_types
from verf.errors import InvalidInputError
from verf.monitoring.recorded import RecordedRun
from verf.poses import axis_angle

PROFILES = {
    "drift": "wander, a drift past epsilon, a relocalisation, a 3-epsilon jump, a dropout of blank frames",
    "slow-drift": "a slow drift of 0.02 epsilon per frame from 0.3 epsilon, crossing epsilon 35 frames after it starts",
    "hover": "an error hovering around epsilon (0.8-1.2 epsilon, a smooth random process) for 70 % of the run",
    "intermittent": "a drift past epsilon while every 6th frame is blurred, occluded or black, and two bursts of 3",
    "bad-map": "a stretch of the path where the map is poor (degraded mesh), estimate good; then a drift past epsilon",
}

DRIFT_RUNS = {
    "room-drift": "the room scene's path, 100 frames at 10 Hz, epsilon 0.05 m",
    "terrain-drift": "the terrain ascent at 0.4-0.8 km above ground, 80 frames at 10 Hz, epsilon 40 m",
    "room-slow-drift": "the room's path, 60 frames: " + PROFILES["slow-drift"],
    "room-hover": "the room's path, 50 frames: " + PROFILES["hover"],
    "room-intermittent": "the room's path, 50 frames: " + PROFILES["intermittent"],
    "room-bad-map": "the room's path, 50 frames: " + PROFILES["bad-map"],
}

DEFAULT_FRAMES = {"drift": 100, "slow-drift": 60, "hover": 50, "intermittent": 50, "bad-map": 50}
"""Frames of each profile's run unless n_frames is given (terrain-drift: 80)."""

FAULT_KINDS = ("blur", "occluded", "black")


@dataclass(frozen=True)
class DriftPlan:
    """When each event of a drift run happens (fractions of the run) and how big it is (epsilon units)."""

    drift_start: float = 0.08
    relocalise: float = 0.40
    jump: float = 0.55
    jump_end: float = 0.63
    dropout: float = 0.72
    dropout_end: float = 0.80
    wander_step: float = 0.02
    """Random-walk step of the small error, epsilon per frame and axis."""
    wander_max: float = 0.4
    drift_per_frame: float = 0.08
    """The drift's bias, epsilon per frame."""
    jump_size: float = 3.0
    residual: float = 0.1
    """Error left by a relocalisation, epsilon."""
    rotation_step_deg: float = 0.01

    def __post_init__(self) -> None:
        check_types(self)


@dataclass(frozen=True)
class SlowDriftPlan:
    """``slow-drift``: a steady drift of ``drift_per_frame`` epsilon per frame from ``start_error``."""

    drift_start: float = 0.05
    relocalise: float = 0.85
    start_error: float = 0.3
    """The error when the drift starts (epsilon), in the drift's direction."""
    drift_per_frame: float = 0.02
    jitter: float = 0.01
    """Per-frame noise of the error, epsilon per axis (not accumulated)."""
    wander_step: float = 0.02
    wander_max: float = 0.4
    residual: float = 0.1
    rotation_step_deg: float = 0.01

    def __post_init__(self) -> None:
        check_types(self)


@dataclass(frozen=True)
class HoverPlan:
    """``hover``: the error's norm hovers around ``centre`` epsilon between ``hover_start`` and ``hover_end``."""

    hover_start: float = 0.15
    hover_end: float = 0.85
    centre: float = 1.0
    spread: float = 0.1
    """Standard deviation of the hover's norm around ``centre``, epsilon."""
    low: float = 0.8
    high: float = 1.2
    """The hover's norm is clipped to [low, high] epsilon."""
    correlation: float = 0.7
    """Frame-to-frame correlation of the hover's random process (AR(1))."""
    turn: float = 0.05
    """How fast the error's direction turns: a random step of this size per frame on the unit sphere."""
    wander_step: float = 0.02
    wander_max: float = 0.4
    residual: float = 0.1
    rotation_step_deg: float = 0.01

    def __post_init__(self) -> None:
        check_types(self)


@dataclass(frozen=True)
class FaultPlan:
    """``intermittent``: a drift past epsilon (as in :class:`DriftPlan`) with faulty frames throughout."""

    drift_start: float = 0.3
    relocalise: float = 0.62
    drift_per_frame: float = 0.1
    every: int = 6
    """Every ``every``-th frame (from frame ``every - 1``) is faulty."""
    bursts: tuple[float, ...] = (0.15, 0.8)
    """Where the bursts of consecutive faulty frames start, fractions of the run."""
    burst: int = 3
    """Frames in a burst."""
    blur_fraction: float = 0.07
    """Motion blur length as a fraction of the image width (35 px on the room's 504)."""
    occluded_fraction: float = 0.5
    """Width of the unmodelled occluder as a fraction of the image (its full height)."""
    wander_step: float = 0.02
    wander_max: float = 0.4
    residual: float = 0.1
    rotation_step_deg: float = 0.01

    def __post_init__(self) -> None:
        check_types(self)
        if self.every < 2 or self.burst < 1:
            raise InvalidInputError(f"FaultPlan: every must be >= 2 and burst >= 1, got {self.every}, {self.burst}")


@dataclass(frozen=True)
class BadMapPlan:
    """``bad-map``: the map is degraded along [bad_start, bad_end) of the path; then a drift past epsilon."""

    bad_start: float = 0.3
    bad_end: float = 0.6
    drift_start: float = 0.62
    relocalise: float = 0.9
    drift_per_frame: float = 0.1
    jitter: float | None = None
    """Vertex jitter of the degraded mesh, world units (None: epsilon)."""
    blur_texels: float = 4.0
    wander_step: float = 0.02
    wander_max: float = 0.4
    residual: float = 0.1
    rotation_step_deg: float = 0.01

    def __post_init__(self) -> None:
        check_types(self)


PLANS = {"drift": DriftPlan, "slow-drift": SlowDriftPlan, "hover": HoverPlan, "intermittent": FaultPlan,
         "bad-map": BadMapPlan}


def _blank(shape, rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    return np.clip(0.03 + 0.004 * rng.normal(size=(h, w, 3)), 0, 1).astype(np.float32)


def motion_blur(image: np.ndarray, length: int, angle_rad: float) -> np.ndarray:
    """A linear motion blur of ``length`` pixels along ``angle_rad``."""
    import cv2

    length = max(3, int(length) | 1)
    k = np.zeros((length, length), np.float32)
    c = length // 2
    d = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    for t in np.linspace(-c, c, 4 * length):
        x, y = np.round(c + t * d).astype(int)
        k[y, x] = 1.0
    return cv2.filter2D(image, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def occlude(image: np.ndarray, width_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The image with an unmodelled object in front: a full-height band of ``width_fraction`` of the width,
    textured with smooth random blotches (a person or a box close to the camera), at a random place."""
    import cv2

    h, w = image.shape[:2]
    bw = max(2, int(round(width_fraction * w)))
    x0 = int(rng.integers(0, w - bw + 1))
    small = rng.uniform(0.15, 0.85, size=(max(2, h // 12), max(2, bw // 12), 3)).astype(np.float32)
    tex = cv2.resize(small, (bw, h), interpolation=cv2.INTER_CUBIC)
    tex += 0.02 * rng.normal(size=tex.shape).astype(np.float32)
    out = image.copy()
    out[:, x0:x0 + bw] = np.clip(tex, 0.0, 1.0)
    return out


class DriftImages:
    """Sensor photos of the scene's world at the true poses; blank frames during the dropout, and faulty ones
    (``faults``: frame -> 'blur', 'occluded' or 'black')."""

    def __init__(self, scene, world_from_gt: np.ndarray, blank: np.ndarray, seed: int, faults: dict | None = None,
                 plan: FaultPlan | None = None):
        self.scene = scene
        self.world_from_gt = world_from_gt
        self.blank = blank
        self.seed = seed
        self.faults = dict(faults or {})
        self.plan = plan or FaultPlan()

    def __len__(self) -> int:
        return len(self.world_from_gt)

    def load(self, i: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 7, i])
        kind = self.faults.get(i)
        if self.blank[i] or kind == "black":
            return _blank(self.scene.intrinsics.shape, rng)
        img = self.scene.sensor_image(self.world_from_gt[i], rng)
        if kind == "blur":
            w = img.shape[1]
            return motion_blur(img, int(round(self.plan.blur_fraction * w)), float(rng.uniform(0, np.pi)))
        if kind == "occluded":
            return occlude(img, self.plan.occluded_fraction, rng)
        return img


class RegionalMap:
    """A map that is poor along part of the path: it renders ``bad`` for a camera whose nearest point of the path
    (``path_positions``, (N, 3)) is flagged in ``bad_at`` (N,), and ``good`` elsewhere."""

    def __init__(self, good, bad, path_positions: np.ndarray, bad_at: np.ndarray):
        self.good, self.bad = good, bad
        self.path_positions = np.asarray(path_positions, float).reshape(-1, 3)
        self.bad_at = np.asarray(bad_at, bool)
        if len(self.bad_at) != len(self.path_positions):
            raise InvalidInputError("RegionalMap: path_positions and bad_at differ in length")
        self.name = f"{getattr(getattr(good, 'mesh', None), 'name', 'map')}-bad-stretch"

    def _pick(self, world_from_cam):
        c = np.asarray(world_from_cam, float)[:3, 3]
        i = int(np.argmin(np.linalg.norm(self.path_positions - c, axis=1)))
        return self.bad if self.bad_at[i] else self.good

    def render(self, intrinsics, world_from_cam):
        return self._pick(world_from_cam).render(intrinsics, world_from_cam)

    def render_depth(self, intrinsics, world_from_cam):
        return self._pick(world_from_cam).render_depth(intrinsics, world_from_cam)

    def render_with_depth(self, intrinsics, world_from_cam):
        m = self._pick(world_from_cam)
        if callable(getattr(m, "render_with_depth", None)):
            return m.render_with_depth(intrinsics, world_from_cam)
        return m.render(intrinsics, world_from_cam), m.render_depth(intrinsics, world_from_cam)


def interpolate_path(keyframes: np.ndarray, per_gap: int) -> np.ndarray:
    """world_from_cam keyframes (K, 4, 4) -> (per_gap * (K - 1) + 1) poses: positions linear, rotations slerp."""
    from scipy.spatial.transform import Rotation, Slerp

    K = len(keyframes)
    key_t = np.arange(K, dtype=float)
    t = np.linspace(0, K - 1, per_gap * (K - 1) + 1)
    slerp = Slerp(key_t, Rotation.from_matrix(keyframes[:, :3, :3]))
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = slerp(t).as_matrix()
    for a in range(3):
        out[:, a, 3] = np.interp(t, key_t, keyframes[:, a, 3])
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def drift_errors(n: int, plan: DriftPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """Position error vectors (n, 3) in epsilon units, rotation errors (n, 3, 3) and the event frames."""
    f = lambda x: int(round(x * n))  # noqa: E731
    ev = {"drift_start": f(plan.drift_start), "relocalisations": [f(plan.relocalise), f(plan.jump_end)],
          "jump": f(plan.jump), "dropout": [f(plan.dropout), f(plan.dropout_end)]}
    if not (0 < ev["drift_start"] < ev["relocalisations"][0] < ev["jump"] < ev["relocalisations"][1]
            <= ev["dropout"][0] < ev["dropout"][1] <= n):
        raise InvalidInputError(f"a drift run needs more frames to hold every phase: {n} frames give events {ev}")
    d = np.zeros((n, 3))
    R = np.tile(np.eye(3), (n, 1, 1))
    cur = plan.residual * _unit(rng.normal(size=3))
    rot = np.eye(3)
    bias = plan.drift_per_frame * _unit(rng.normal(size=3))
    jump = plan.jump_size * _unit(rng.normal(size=3))
    r0, r1 = ev["relocalisations"]
    for i in range(n):
        if i in (r0, r1):
            cur = plan.residual * _unit(rng.normal(size=3))
            rot = np.eye(3)
        step = plan.wander_step * rng.normal(size=3)
        if ev["drift_start"] <= i < r0:
            cur = cur + bias + step
        else:
            cur = cur + step
            norm = np.linalg.norm(cur)
            if norm > plan.wander_max:
                cur *= plan.wander_max / norm
        w = rng.normal(size=3)
        rot = axis_angle(w / np.linalg.norm(w), np.radians(plan.rotation_step_deg)) @ rot
        d[i] = cur + (jump if ev["jump"] <= i < r1 else 0.0)
        R[i] = rot
    ev["unverifiable"] = [list(ev["dropout"])]
    return d, R, ev


class _Wander:
    """The small error between events: a random walk of ``step`` epsilon per axis kept under ``max_`` epsilon,
    and the rotation's random walk; ``reset`` is a relocalisation."""

    def __init__(self, plan, rng: np.random.Generator):
        self.plan, self.rng = plan, rng
        self.cur = plan.residual * _unit(rng.normal(size=3))
        self.rot = np.eye(3)

    def reset(self) -> None:
        self.cur = self.plan.residual * _unit(self.rng.normal(size=3))
        self.rot = np.eye(3)

    def step(self, bias: np.ndarray | None = None) -> np.ndarray:
        s = self.plan.wander_step * self.rng.normal(size=3)
        if bias is not None:  # drifting: no bound
            self.cur = self.cur + bias + s
        else:
            self.cur = self.cur + s
            norm = np.linalg.norm(self.cur)
            if norm > self.plan.wander_max:
                self.cur *= self.plan.wander_max / norm
        return self.cur

    def rotate(self) -> np.ndarray:
        w = self.rng.normal(size=3)
        self.rot = axis_angle(w / np.linalg.norm(w), np.radians(self.plan.rotation_step_deg)) @ self.rot
        return self.rot


def _frames(n: int, **fractions) -> dict:
    return {k: int(round(v * n)) for k, v in fractions.items()}


def _need(ok: bool, n: int, profile: str, ev: dict) -> None:
    if not ok:
        raise InvalidInputError(f"a {profile} run needs more frames to hold every phase: {n} frames give events {ev}")


def slow_drift_errors(n: int, plan: SlowDriftPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """``slow-drift``: position errors (n, 3) in epsilon, rotations (n, 3, 3), events (with the expected crossing)."""
    ev = _frames(n, drift_start=plan.drift_start, relocalise=plan.relocalise)
    a, r = ev["drift_start"], ev.pop("relocalise")
    k_cross = int(np.ceil((1.0 - plan.start_error) / plan.drift_per_frame - 1e-9))
    ev.update(relocalisations=[r], expected_crossing=a + k_cross, unverifiable=[])
    _need(0 < a and a + k_cross < r <= n - 2, n, "slow-drift", ev)
    w = _Wander(plan, rng)
    u = _unit(rng.normal(size=3))
    d, R = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1))
    for i in range(n):
        if i == r:
            w.reset()
        if a <= i < r:
            d[i] = (plan.start_error + plan.drift_per_frame * (i - a)) * u + plan.jitter * rng.normal(size=3)
        else:
            d[i] = w.step()
        R[i] = w.rotate()
    return d, R, ev


def hover_errors(n: int, plan: HoverPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """``hover``: position errors (n, 3) in epsilon, rotations (n, 3, 3), events."""
    ev = _frames(n, hover_start=plan.hover_start, hover_end=plan.hover_end)
    a, b = ev["hover_start"], ev["hover_end"]
    ev.update(hover=[a, b], relocalisations=[b], unverifiable=[])
    _need(0 < a < b - 5 and b <= n - 2, n, "hover", ev)
    w = _Wander(plan, rng)
    u = _unit(rng.normal(size=3))
    s = rng.normal()
    c = plan.correlation
    d, R = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1))
    for i in range(n):
        if i == b:
            w.reset()
        if a <= i < b:
            s = c * s + np.sqrt(1 - c * c) * rng.normal()
            u = _unit(u + plan.turn * rng.normal(size=3))
            d[i] = float(np.clip(plan.centre + plan.spread * s, plan.low, plan.high)) * u
        else:
            d[i] = w.step()
        R[i] = w.rotate()
    return d, R, ev


def fault_schedule(n: int, plan: FaultPlan, seed: int) -> dict[int, str]:
    """frame -> fault kind for the ``intermittent`` profile: every ``every``-th frame, the kinds taking turns from a
    seeded start, and the bursts, each of one kind (black or blurred, taking turns: a covered or shaken camera)."""
    start = int(np.random.default_rng([seed, 11]).integers(len(FAULT_KINDS)))
    out = {f: FAULT_KINDS[(start + j) % len(FAULT_KINDS)] for j, f in enumerate(range(plan.every - 1, n, plan.every))}
    for j, x in enumerate(plan.bursts):
        a = int(round(x * n))
        for f in range(a, min(n, a + plan.burst)):
            out[f] = ("black", "blur")[(start + j) % 2]
    return dict(sorted(out.items()))


UNVERIFIABLE_FAULTS = ("blur", "black")
"""Fault kinds that leave nothing to verify on (an occluded frame keeps half the view: a monitor may verify it)."""


def fault_errors(n: int, plan: FaultPlan, rng: np.random.Generator, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
    """``intermittent``: position errors (n, 3) in epsilon, rotations (n, 3, 3), events (with the faulty frames)."""
    ev = _frames(n, drift_start=plan.drift_start, relocalise=plan.relocalise)
    a, r = ev["drift_start"], ev.pop("relocalise")
    faults = fault_schedule(n, plan, seed)
    bursts = [[int(round(x * n)), min(n, int(round(x * n)) + plan.burst)] for x in plan.bursts]
    ev.update(relocalisations=[r], faulty={str(k): v for k, v in sorted(faults.items())}, bursts=bursts,
              unverifiable=_runs([f for f, k in faults.items() if k in UNVERIFIABLE_FAULTS]))
    _need(0 < a < r - 3 and r <= n - 2, n, "intermittent", ev)
    w = _Wander(plan, rng)
    bias = plan.drift_per_frame * _unit(rng.normal(size=3))
    d, R = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1))
    for i in range(n):
        if i == r:
            w.reset()
        d[i] = w.step(bias if a <= i < r else None)
        R[i] = w.rotate()
    return d, R, ev


def bad_map_errors(n: int, plan: BadMapPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """``bad-map``: position errors (n, 3) in epsilon, rotations (n, 3, 3), events (with the bad-map stretch)."""
    ev = _frames(n, bad_start=plan.bad_start, bad_end=plan.bad_end, drift_start=plan.drift_start,
                 relocalise=plan.relocalise)
    a, b, s, r = ev["bad_start"], ev["bad_end"], ev["drift_start"], ev.pop("relocalise")
    ev.update(bad_map=[a, b], relocalisations=[r], unverifiable=[[a, b]])
    _need(0 < a < b <= s < r - 3 and r <= n - 2, n, "bad-map", ev)
    w = _Wander(plan, rng)
    bias = plan.drift_per_frame * _unit(rng.normal(size=3))
    d, R = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1))
    for i in range(n):
        if i == r:
            w.reset()
        d[i] = w.step(bias if s <= i < r else None)
        R[i] = w.rotate()
    return d, R, ev


def _runs(frames: list[int]) -> list[list[int]]:
    """Sorted frame numbers -> spans [first, last + 1) of consecutive ones."""
    out: list[list[int]] = []
    for f in frames:
        if out and out[-1][1] == f:
            out[-1][1] = f + 1
        else:
            out.append([f, f + 1])
    return out


def profile_errors(profile: str, n: int, plan, rng: np.random.Generator, seed: int = 0
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The error of a profile's run: position errors (n, 3) in epsilon, rotations (n, 3, 3) and the events."""
    if profile not in PLANS:
        raise InvalidInputError(f"unknown drift profile {profile!r}; choose from {', '.join(PLANS)}")
    plan = PLANS[profile]() if plan is None else plan
    if not isinstance(plan, PLANS[profile]):
        raise InvalidInputError(f"the {profile} profile takes a {PLANS[profile].__name__}, got {type(plan).__name__}")
    if profile == "drift":
        return drift_errors(n, plan, rng)
    if profile == "slow-drift":
        return slow_drift_errors(n, plan, rng)
    if profile == "hover":
        return hover_errors(n, plan, rng)
    if profile == "intermittent":
        return fault_errors(n, plan, rng, seed)
    return bad_map_errors(n, plan, rng)


def split_name(name: str) -> tuple[str, str]:
    """'room-slow-drift' -> ('room', 'slow-drift'); the scene is room, terrain or tiny."""
    scene, _, profile = str(name).partition("-")
    if scene not in ("room", "terrain", "tiny") or profile not in PROFILES:
        raise InvalidInputError(f"unknown built-in run {name!r}; choose from {', '.join(DRIFT_RUNS)}")
    return scene, profile


MAX_DRIFT_FRAMES = 1000
"""Most frames of a built-in run: its photos are rendered up front (1,000 room frames: about 2.3 GB, 10 minutes of
checks on two cores)."""


def make_drift_run(name: str, seed: int = 0, n_frames: int | None = None, plan=None, scene=None) -> RecordedRun:
    """The built-in drift run ``name`` (see DRIFT_RUNS; ``tiny-PROFILE`` for tests), drawn from ``seed``.

    ``plan``: the profile's plan (DriftPlan, SlowDriftPlan, HoverPlan, FaultPlan or BadMapPlan; None: its
    defaults)."""
    from verf.scenes import build_scene

    scene_name, profile = split_name(name)
    first, per_gap = (30, 4) if scene_name == "terrain" else (0, 4)
    default = DEFAULT_FRAMES[profile]
    if profile == "drift":  # the first runs' lengths
        default = {"room": 100, "terrain": 80, "tiny": 30}[scene_name]
    n = default if n_frames is None else n_frames
    if n < 12:
        raise InvalidInputError(f"a drift run needs at least 12 frames, got {n}")
    if n > MAX_DRIFT_FRAMES:
        raise InvalidInputError(f"a built-in run holds at most {MAX_DRIFT_FRAMES} frames (all are rendered into memory "
                                f"before the run starts, 2-3 MB each), got {n}")
    scene = scene or build_scene(scene_name)
    n_key = int(np.ceil((n - 1) / per_gap)) + 1
    idx = (first + np.arange(n_key)) % len(scene.views)
    truth = interpolate_path(scene.views[idx], per_gap)[:n]
    rng = np.random.default_rng([seed, 1234])
    plan = PLANS[profile]() if plan is None else plan
    d, R, ev = profile_errors(profile, n, plan, rng, seed)
    est = []
    for i in range(n):
        T = truth[i].copy()
        T[:3, :3] = truth[i][:3, :3] @ R[i]
        T[:3, 3] = truth[i][:3, 3] + scene.epsilon * d[i]
        est.append(T)
    blank = np.zeros(n, bool)
    faults = None
    if profile == "drift":
        blank[ev["dropout"][0]:ev["dropout"][1]] = True
    elif profile == "intermittent":
        faults = {int(k): v for k, v in ev["faulty"].items()}
    map_spec = scene.map
    notes: list[str] = [f"profile {profile}: {PROFILES[profile]}"]
    if profile == "bad-map":
        from verf.evaluation.bad_maps import degraded_mesh_map

        a, b = ev["bad_map"]
        bad_at = np.zeros(n, bool)
        bad_at[a:b] = True
        map_spec = RegionalMap(scene.map, degraded_mesh_map(scene, plan.jitter, plan.blur_texels, seed=seed),
                               truth[:, :3, 3], bad_at)
        notes.append(f"frames {a}-{b - 1}: the map is the degraded mesh (vertices jittered by "
                     f"{scene.epsilon if plan.jitter is None else plan.jitter:g} {scene.units}, texture blurred by "
                     f"{plan.blur_texels:g} texels)")
    times = np.arange(n) / 10.0
    images = DriftImages(scene, truth, blank, seed, faults, plan if profile == "intermittent" else None)
    return RecordedRun(name=name, timestamps=times, images=images, world_from_est=est,
                       intrinsics=scene.intrinsics, epsilon=scene.epsilon, map_spec=map_spec, world_from_gt=list(truth),
                       units=scene.units, source=f"built-in drift run {name} (seed {seed}, {n} frames at 10 Hz)",
                       notes=notes, events=ev, missing_reason=[None] * n)
