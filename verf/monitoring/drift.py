"""Built-in drift runs (``room-drift``, ``terrain-drift``): a recorded run with exact truth, made here.

The truth follows the scene's camera path (its views, interpolated: positions linearly, rotations by
slerp, at 10 Hz). The estimate is what a visual-odometry front end gives, in epsilon units:

1. a small wandering error (a random walk, steps of 0.02 epsilon, kept under 0.4 epsilon);
2. drift: a random walk with a steady bias of ``drift_per_frame`` epsilon per frame, so the error
   grows past epsilon;
3. a relocalisation that snaps the error back to 0.1 epsilon;
4. a sudden jump of 3 epsilon in a random direction, held for a few frames, then a second
   relocalisation;
5. a camera dropout: a stretch of blank (dark, noisy) frames while the estimate stays good;
6. small rotation error throughout (a random walk of 0.01 deg per frame, reset at relocalisation).

Everything is seeded, and the true error is known at every frame. The phases are given as
fractions of the run so that a short run (for tests) has all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from verf.config_checks import check_types
from verf.errors import InvalidInputError
from verf.monitoring.recorded import RecordedRun
from verf.poses import axis_angle

DRIFT_RUNS = {
    "room-drift": "the room scene's path, 100 frames at 10 Hz, epsilon 0.05 m",
    "terrain-drift": "the terrain ascent at 0.4-0.8 km above ground, 80 frames at 10 Hz, epsilon 40 m",
}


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


class DriftImages:
    """Sensor photos of the scene's world at the true poses; blank frames during the dropout."""

    def __init__(self, scene, world_from_gt: np.ndarray, blank: np.ndarray, seed: int):
        self.scene = scene
        self.world_from_gt = world_from_gt
        self.blank = blank
        self.seed = seed

    def __len__(self) -> int:
        return len(self.world_from_gt)

    def load(self, i: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 7, i])
        if self.blank[i]:
            h, w = self.scene.intrinsics.shape
            return np.clip(0.03 + 0.004 * rng.normal(size=(h, w, 3)), 0, 1).astype(np.float32)
        return self.scene.sensor_image(self.world_from_gt[i], rng)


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
    return d, R, ev


def make_drift_run(name: str, seed: int = 0, n_frames: int | None = None, plan: DriftPlan = DriftPlan(),
                   scene=None) -> RecordedRun:
    """The built-in drift run ``name`` (room-drift, terrain-drift, or tiny-drift for tests)."""
    from verf.scenes import build_scene

    if name == "room-drift":
        scene = scene or build_scene("room")
        n, first, per_gap = n_frames or 100, 0, 4
    elif name == "terrain-drift":
        scene = scene or build_scene("terrain")
        n, first, per_gap = n_frames or 80, 30, 4
    elif name == "tiny-drift":
        scene = scene or build_scene("tiny")
        n, first, per_gap = n_frames or 30, 0, 4
    else:
        raise InvalidInputError(f"unknown built-in run {name!r}; choose from {', '.join(DRIFT_RUNS)}")
    if n < 12:
        raise InvalidInputError(f"a drift run needs at least 12 frames, got {n}")
    n_key = int(np.ceil((n - 1) / per_gap)) + 1
    idx = (first + np.arange(n_key)) % len(scene.views)
    truth = interpolate_path(scene.views[idx], per_gap)[:n]
    rng = np.random.default_rng([seed, 1234])
    d, R, ev = drift_errors(n, plan, rng)
    est = []
    for i in range(n):
        T = truth[i].copy()
        T[:3, :3] = truth[i][:3, :3] @ R[i]
        T[:3, 3] = truth[i][:3, 3] + scene.epsilon * d[i]
        est.append(T)
    blank = np.zeros(n, bool)
    blank[ev["dropout"][0]:ev["dropout"][1]] = True
    times = np.arange(n) / 10.0
    return RecordedRun(name=name, timestamps=times, images=DriftImages(scene, truth, blank, seed), world_from_est=est,
                       intrinsics=scene.intrinsics, epsilon=scene.epsilon, map_spec=scene.map, world_from_gt=list(truth),
                       units=scene.units, source=f"built-in drift run {name} (seed {seed}, {n} frames at 10 Hz)",
                       events=ev, missing_reason=[None] * n)
