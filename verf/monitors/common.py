"""The first step every monitor shares: look at the sensor image and the render at the estimate.

``observe`` renders the map at the estimate, checks that the sensor image itself can be
used (the sensor gate: a dead, covered, dazzled or blurred camera cannot verify anything; then
the detail gate: a camera much blurrier than the map's render at the estimate),
picks good features on the render and tracks them into the sensor image by dense flow,
keeping only the points whose forward and backward flow agree. The result, an
:class:`Observation`, is what the three monitors decide on; ``verf.monitors.check_frame``
computes it once per frame and hands it to every monitor that shares its settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import cv2
import numpy as np

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.errors import InvalidInputError
from verf.flow import DISConfig, FeatureConfig, FlowBackend, FlowConfig, good_features, sample_flow
from verf.flow.classical import to_gray_u8
from verf.maps.base import render_with_depth_checked
from verf.monitors.base import StageTimes, Stopwatch, Verdict, render_checked, unverified
from verf.parallel import both
from verf.monitors.reliability import appearance_signals
from verf.poses import invert


@dataclass(frozen=True)
class FlowSettings:
    """Which dense flow the monitor uses, the sparse points it samples, and the flow consistency check."""

    backend: FlowConfig = DISConfig()
    """Dense flow backend, a FlowConfig: dis (OpenCV DIS, the default), farneback, or raft (needs a local weights
    file); each is its own config, whose ``setup()`` makes the backend."""
    render_backend: FlowConfig = DISConfig()
    """Dense flow between two renders of the map (VERF-Light's test image, VERF-PnP's stereo pair)."""
    between_renders: Literal["flow", "map-depth"] = "flow"
    """How a point of the render at the estimate is found in another render of the map (VERF-Light's test image,
    VERF-PnP's stereo partner). flow: the other render is made and the point tracked into it by ``render_backend``
    (the paper). map-depth: where the map renders depth (``render_with_depth`` or ``render_depth``: the mesh, the
    MPI, the Gaussians), the point is placed in 3-D by that depth and projected, exactly, and the other render is
    not made (two renders and two flows fewer per check; a map without depth falls back to flow). The photo's own
    flow then no longer errs like the flow between the renders, so verdicts near epsilon move: it is an option, and
    benchmarks/results/lever_map_depth_ab.json pairs it test by test against flow."""
    features: FeatureConfig = field(default_factory=FeatureConfig)
    forward_backward_px: float | None = 0.7
    """Forward-backward consistency (Sundaram, Brox and Keutzer 2010): drop a point whose flow w (render ->
    sensor) and backward flow w' (sensor -> render, at the point's target) give |w + w'|^2 >
    forward_backward_px^2 + 0.01 (|w|^2 + |w'|^2): about 0.7 px for small motion, 10 % of it for large.
    Occlusions, specular spots and mismatched texture fail it. None: no backward flow."""
    min_consistent_fraction: float = 0.2
    """Fewer forward-backward-consistent points than this fraction of the features: cannot verify
    (the image does not show what the map shows at the estimate)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.between_renders not in ("flow", "map-depth"):
            raise InvalidInputError(f"FlowSettings.between_renders must be flow or map-depth, got {self.between_renders!r}")

    def setup(self) -> FlowBackend:
        """The dense flow backend between the render and the sensor image."""
        return self.backend.setup()

    @classmethod
    def cheaper(cls) -> "FlowSettings":
        """Half the monitors' own work: DIS medium with patch stride 6 and 8 descent iterations between the render
        and the photo, DIS fast between two renders. The same summed accuracy as the default over room, terrain and
        LLFF fern, but single tables moved by up to 2 points on tests within 10 % of epsilon
        (benchmarks/studies/flow_settings_ab.py), so it is an option, not the default."""
        return cls(backend=DISConfig(patch_stride=6, gradient_descent_iterations=8), render_backend=DISConfig("fast"))


@dataclass(frozen=True)
class SensorGateConfig:
    """What a sensor image must show before any verdict is given on it.

    Every bound is far from what a working camera gives (measured on the built-in
    scenes and LLFF photos: contrast >= 18 grey levels, textured fraction >= 0.05,
    saturated fraction <= 0.07, noise <= 7 grey levels) and close to what a failed one gives.
    """

    min_contrast: float = 3.0
    """Standard deviation of the grey image, 8-bit levels. Below: a constant (dead, capped) frame."""
    max_dark_fraction: float = 0.9
    """Most pixels at grey level <= 5 (under-exposed, lens covered)."""
    max_saturated_fraction: float = 0.5
    """Most pixels at grey level >= 250 (over-exposed, dazzled by the sun)."""
    min_textured_fraction: float = 0.01
    """Fewest pixels with a Sobel gradient above 40 levels (blurred, defocused, fogged)."""
    min_corners: int = 20
    """Fewest FAST corners (threshold 6 levels) on the sensor image itself (low-contrast terrain from 300 m
    gives at least 170; a 40 px motion blur gives 0)."""
    max_noise_levels: float = 16.0
    """Most pixel noise, grey levels (Immerkaer's estimator: the mean absolute response of a Laplacian
    difference that cancels linear image structure). Sharp, textured photos give at most 7."""
    min_detail_ratio: float | None = 0.5
    """Fewest fine detail in the sensor image, as a fraction of the render's at the estimate (``detail``: the mean
    absolute difference to a 2 px Gaussian blur). Below: the camera is much blurrier than the map (motion blur,
    defocus), and flow on it is unreliable. Clean frames gave at least 0.61 (terrain), 0.77 (room) and 1.26 (LLFF
    fern) over the evaluation's tests (benchmarks/studies/detail_gate.py); 40 px of motion blur 0.19-0.56, 15 px 0.32-0.86,
    so the gate catches heavy blur, not all of it. None: no check (for a map much sharper than its camera)."""

    def __post_init__(self) -> None:
        check_types(self)


_NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def _noise_levels(gray: np.ndarray) -> float:
    """Standard deviation of white pixel noise, grey levels (J. Immerkaer, Fast noise variance estimation, 1996)."""
    r = cv2.filter2D(gray.astype(np.float32), -1, _NOISE_KERNEL)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2.0) * np.mean(np.abs(r)) / 6.0)


def detail(gray: np.ndarray) -> float:
    """Fine detail of a uint8 grey image: mean absolute difference to its 2 px Gaussian blur, grey levels."""
    g = gray.astype(np.float32)
    return float(cv2.mean(cv2.absdiff(g, cv2.GaussianBlur(g, (0, 0), 2.0)))[0])


def detail_gate(image: np.ndarray, render: np.ndarray, config: SensorGateConfig,
                gray: np.ndarray | None = None) -> str | None:
    """Why the sensor image is too blurred against the render at the estimate, or None. ``gray``: the sensor
    image's ``to_gray_u8``, when the caller has it already."""
    if config.min_detail_ratio is None:
        return None
    ref = detail(to_gray_u8(render))
    if ref <= 0.0:
        return None  # a render without detail: the feature count decides
    ratio = detail(to_gray_u8(image) if gray is None else gray) / ref
    if ratio < config.min_detail_ratio:
        return (f"the sensor image is much blurrier than the map's render at the estimate ({100 * ratio:.0f} % of its "
                f"fine detail, at least {100 * config.min_detail_ratio:.0f} % needed): motion blur or defocus")
    return None


def sensor_gate(image: np.ndarray, config: SensorGateConfig, gray: np.ndarray | None = None) -> str | None:
    """Why the sensor image cannot be used, or None when it can. ``gray``: its ``to_gray_u8``, when the caller has
    it already."""
    gray = to_gray_u8(image) if gray is None else gray
    contrast = float(cv2.meanStdDev(gray)[1][0, 0])
    if contrast < config.min_contrast:
        return (f"the sensor image is nearly uniform (contrast {contrast:.1f} grey levels < {config.min_contrast:g}): "
                "a dead, covered or badly exposed camera")
    dark = np.count_nonzero(gray <= 5) / gray.size
    if dark > config.max_dark_fraction:
        return f"the sensor image is under-exposed ({100 * dark:.0f} % of pixels black)"
    bright = np.count_nonzero(gray >= 250) / gray.size
    if bright > config.max_saturated_fraction:
        return f"the sensor image is over-exposed ({100 * bright:.0f} % of pixels saturated)"
    # |gx| + |gy| > 48, with both terms saturated at 255 (which changes no comparison with 48)
    gx = cv2.convertScaleAbs(cv2.Sobel(gray, cv2.CV_16S, 1, 0))
    gy = cv2.convertScaleAbs(cv2.Sobel(gray, cv2.CV_16S, 0, 1))
    textured = cv2.countNonZero(cv2.compare(cv2.add(gx, gy), 48, cv2.CMP_GT)) / gray.size
    if textured < config.min_textured_fraction:
        return (f"the sensor image shows almost no texture ({100 * textured:.2f} % of pixels with an edge): "
                "blurred, defocused or fogged")
    noise = _noise_levels(gray)
    if noise > config.max_noise_levels:
        return f"the sensor image is too noisy (noise about {noise:.0f} grey levels > {config.max_noise_levels:g})"
    corners = len(cv2.FastFeatureDetector_create(threshold=6).detect(gray))
    if corners < config.min_corners:
        return f"too few corners on the sensor image ({corners} < {config.min_corners})"
    return None


@dataclass
class Observation:
    """The render at the estimate and the good features tracked from it into the sensor image."""

    sensor_image: np.ndarray
    """float32 RGB (H, W, 3) in [0, 1]."""
    world_from_est: np.ndarray
    intrinsics: Intrinsics
    epsilon: float
    render: np.ndarray
    """The map rendered at the estimate."""
    points: np.ndarray
    """(N, 2) forward-backward-consistent points on the render."""
    points_sensor: np.ndarray
    """(N, 2) where they are in the sensor image."""
    n_features: int
    """n: good features on the render, before the consistency check."""
    times: StageTimes
    failure: str | None = None
    """Why no verdict can be given on this frame, or None."""
    extras: dict = field(default_factory=dict)
    point_ncc: np.ndarray | None = None
    """(N,) ZNCC of the render's and the photo's patches at each consistent point (``reliability.patch_ncc``)."""
    shared: dict = field(default_factory=dict)
    """Later per-frame work that monitors sharing this observation reuse (``shared_work``), by key."""
    depth: np.ndarray | None = None
    """(H, W) z-depth of the map at the estimate (+inf where no surface), when ``FlowSettings.between_renders`` is
    map-depth and the map renders depth; else None."""

    def fail(self, method: str, cutoff: float) -> Verdict:
        assert self.failure is not None
        return unverified(method, self.epsilon, self.failure, cutoff, n_features=self.n_features,
                          times=StageTimes(**vars(self.times)), extras=dict(self.extras))


@dataclass
class SharedWork:
    """One piece of per-frame work kept on an observation, what it cost, and who was charged for it."""

    value: object
    times: StageTimes
    charged: list = field(default_factory=list)
    """The stopwatches (one per monitor's decision) that count this work, each once."""

    @property
    def uses(self) -> int:
        return len(self.charged)


def shared_work(obs: Observation, key: tuple, compute: Callable[[Stopwatch], Any], sw: Stopwatch) -> Any:
    """``compute(stopwatch)`` once per observation and key; every monitor that asks is charged its time, once
    however often it asks.

    The pieces are disjoint (``compute`` must not call ``shared_work`` itself), so a caller that sums
    the work of several monitors on one observation subtracts each piece ``uses - 1`` times (``VerfFused``).
    """
    entry = obs.shared.get(key)
    if entry is None:
        own = Stopwatch()
        value = compute(own)
        entry = obs.shared[key] = SharedWork(value, own.finish())
        sw.add(entry.times, elapsed=False)  # the caller's clock ran meanwhile
        entry.charged.append(sw)
    elif not any(s is sw for s in entry.charged):
        sw.add(entry.times, elapsed=True)  # as if this monitor had done the work itself
        entry.charged.append(sw)
    return entry.value


def track(flow: FlowBackend, image0: np.ndarray, image1: np.ndarray, points: np.ndarray,
          intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Where points of image0 went in image1 by dense flow; (points1 (N, 2), inside-image mask (N,))."""
    return points_through(flow.flow(image0, image1), points, intr)


def points_through(flow_field: np.ndarray, points: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Where a flow field (H, W, 2) takes points (N, 2); (points1 (N, 2), inside-image mask (N,))."""
    p1 = points + sample_flow(flow_field, points)
    inside = (
        np.all(np.isfinite(p1), axis=1)
        & (p1[:, 0] >= 0) & (p1[:, 0] <= intr.width - 1)
        & (p1[:, 1] >= 0) & (p1[:, 1] <= intr.height - 1)
    )
    return p1, inside


def points_in_3d(obs: Observation, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Render points placed in 3-D by the map's depth at the estimate: (X (N, 3) in the estimate's camera frame,
    valid (N,): a surface at the point's nearest pixel). Needs ``obs.depth``."""
    assert obs.depth is not None
    h, w = obs.depth.shape
    u = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    z = obs.depth[v, u].astype(np.float64)
    valid = np.isfinite(z)
    z = np.where(valid, z, 0.0)
    K = obs.intrinsics
    X = np.stack([(pts[:, 0] - K.cx) / K.fx * z, (pts[:, 1] - K.cy) / K.fy * z, z], axis=1)
    return X, valid


def project_from_estimate(obs: Observation, X: np.ndarray, valid: np.ndarray,
                          world_from_other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where 3-D points of the estimate's camera frame appear in a camera at ``world_from_other``: (points (N, 2),
    inside (N,): valid, in front of it and inside its image). What ``track`` between two renders measures, exactly."""
    other_from_est = invert(world_from_other) @ obs.world_from_est
    Y = X @ other_from_est[:3, :3].T + other_from_est[:3, 3]
    K = obs.intrinsics
    front = valid & (Y[:, 2] > 1e-9)
    z = np.where(front, Y[:, 2], 1.0)
    p = np.stack([K.fx * Y[:, 0] / z + K.cx, K.fy * Y[:, 1] / z + K.cy], axis=1)
    inside = front & (p[:, 0] >= 0) & (p[:, 0] <= K.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= K.height - 1)
    return p, inside


def observe(scene_map, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
            flow: FlowBackend, settings: FlowSettings, gate: SensorGateConfig, min_features: int) -> Observation:
    """Render at the estimate, gate the sensor image, and track good features into it.

    Inputs are already validated (``check_inputs``). The observation's ``failure`` says why
    no monitor can decide on this frame.
    """
    sw = Stopwatch()
    empty = np.zeros((0, 2))
    obs = Observation(sensor_image, world_from_est, intrinsics, epsilon, render=np.zeros(0), points=empty,
                      points_sensor=empty, n_features=0, times=sw.times)
    with sw.stage("geometry"):
        gray = to_gray_u8(sensor_image)  # both gates look at it

    def render():
        if settings.between_renders == "map-depth":
            return render_with_depth_checked(scene_map, intrinsics, world_from_est, "estimate")
        return render_checked(scene_map, intrinsics, world_from_est, "estimate"), None

    # The sensor gate looks at the photo only, so it runs beside the render (verf.parallel). A photo it
    # refuses is refused whatever the render did, as when the gate ran first and nothing was rendered.
    rendered, gated = both(render, lambda: sensor_gate(sensor_image, gate, gray))
    sw.add(StageTimes(render=rendered.seconds, geometry=gated.seconds), elapsed=False)
    why = gated.get()
    if why is None:
        obs.render, obs.depth = rendered.get()
        with sw.stage("geometry"):
            why = detail_gate(sensor_image, obs.render, gate, gray)
    if why is not None:
        obs.failure = "cannot verify: " + why
    else:
        with sw.stage("geometry"):
            pts = good_features(obs.render, settings.features)
        obs.n_features = n = len(pts)
        if n < min_features:
            obs.failure = (f"cannot verify: too few features on the render at the estimate ({n} < {min_features}); "
                           "the map shows no texture here")
        else:
            with sw.stage("flow"):
                _track_consistent(obs, pts, flow, settings)
            k = len(obs.points)
            if k < max(min_features, settings.min_consistent_fraction * n):
                obs.failure = (f"cannot verify: the sensor image does not match the map at the estimate (only {k} of "
                               f"{n} points have consistent flow); a wrong place, an occluded or faulty camera, or an "
                               "estimate far off")
            else:
                with sw.stage("geometry"):
                    signals, obs.point_ncc = appearance_signals(obs.render, gray, pts, obs.points, obs.points_sensor,
                                                                intrinsics.width, intrinsics.height)
                obs.extras["reliability"] = signals
    sw.finish()
    return obs


def _track_consistent(obs: Observation, pts: np.ndarray, flow: FlowBackend, settings: FlowSettings) -> None:
    """Track the render's points into the sensor image; keep those whose forward and backward flow agree.

    The round trip's residual over all tracked points also measures the flow's noise on this frame
    (a robust per-axis sigma of one flow: the round trip adds two).
    """
    check_round_trip = settings.forward_backward_px is not None
    if check_round_trip and getattr(flow, "thread_safe", False):  # the two flows at once, on two cores
        forward, backward = both(lambda: flow.flow(obs.render, obs.sensor_image),
                                 lambda: flow.flow(obs.sensor_image, obs.render))
        forward, backward = forward.get(), backward.get()
    else:
        forward, backward = flow.flow(obs.render, obs.sensor_image), None
    p_sensor, keep = points_through(forward, pts, obs.intrinsics)
    if check_round_trip and keep.any():
        w = p_sensor - pts
        if backward is None:
            backward = flow.flow(obs.sensor_image, obs.render)
        w_back = sample_flow(backward, p_sensor)
        round_trip = w + w_back
        obs.extras["flow_noise_px"] = float(1.4826 * np.median(np.abs(round_trip[keep])) / np.sqrt(2.0))
        keep &= (np.sum(round_trip**2, axis=1)
                 <= settings.forward_backward_px**2 + 0.01 * (np.sum(w**2, axis=1) + np.sum(w_back**2, axis=1)))
    obs.points, obs.points_sensor = pts[keep], p_sensor[keep]
    obs.extras["n_flow_consistent"] = int(keep.sum())


class ObservingMonitor:
    """What the three monitors share: validate, observe (shared per frame), then decide.

    A subclass sets ``name`` and ``config`` (with ``flow``, ``gate``, ``min_features`` and
    ``cutoff``) and implements ``decide(observation, scene_map, stopwatch)``.
    """

    name: str = "monitor"

    def __init__(self, config, flow: FlowBackend | None = None):
        self.config = config
        self.flow = flow if flow is not None else config.flow.setup()
        """Render <-> sensor image."""
        self.render_flow = config.flow.render_backend.setup()
        """Render <-> render."""

    def check(self, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
              scene_map) -> Verdict:
        """Is the estimate's position within epsilon of the truth?

        sensor_image: (H, W, 3) RGB in [0, 1] taken at the unknown true pose; world_from_est:
        the 4x4 estimate (OpenCV camera frame); epsilon in the map's units; scene_map: anything
        with ``render(intrinsics, world_from_cam)``.
        """
        from verf.monitors.base import check_inputs

        image, T_est, eps = check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map)
        return self.assess(self.observe(image, T_est, intrinsics, eps, scene_map), scene_map)

    @property
    def observation_key(self) -> tuple:
        """Monitors with equal keys can share one observation of a frame."""
        c = self.config
        return (c.flow, c.gate, c.min_features)

    def observe(self, image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
                scene_map) -> Observation:
        c = self.config
        return observe(scene_map, image, world_from_est, intrinsics, epsilon, self.flow, c.flow, c.gate, c.min_features)

    def assess(self, observation: Observation, scene_map) -> Verdict:
        """The verdict on an observation (made by ``observe``, possibly shared with other monitors)."""
        if observation.failure is not None:
            return observation.fail(self.name, self.config.cutoff)
        return self.decide(observation, scene_map, Stopwatch(start=observation.times))

    def decide(self, observation: Observation, scene_map, sw: Stopwatch) -> Verdict:
        raise NotImplementedError


def check_frame(monitors, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
                scene_map, observations: dict | None = None) -> list[Verdict]:
    """Every monitor's verdict on one frame, rendering, gating and tracking once per shared setting.

    Each verdict's times include the shared observation's, as if that monitor had run alone. ``observations``, when
    given, is filled with the observations made (by ``observation_key``), e.g. to count their time once.
    """
    from verf.monitors.base import check_inputs

    image, T_est, eps = check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map)
    observations = {} if observations is None else observations
    out = []
    for m in monitors:
        key = m.observation_key
        if key not in observations:
            observations[key] = m.observe(image, T_est, intrinsics, eps, scene_map)
        out.append(m.assess(observations[key], scene_map))
    return out
