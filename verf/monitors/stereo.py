"""The pose of the sensor camera from the map's depth: a rendered stereo pair, then PnP.

VERF-PnP decides on this pose's offset. VERF-Light takes its rotation: over the small baselines a
monitor sees, an essential matrix trades a rotation for a sideways translation (both move the image
alike), while 3-D points pin the rotation down (benchmarks/essential_study.py). The result is kept
on the frame's :class:`Observation`, so monitors that share an observation and these settings solve
it once per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from verf.flow import FlowBackend
from verf.geometry import AbsolutePose, PnPConfig, solve_pnp, triangulate_rendered_pair
from verf.monitors.base import StageTimes, Stopwatch, check_config, render_checked
from verf.monitors.common import Observation, track


@dataclass(frozen=True)
class StereoPnPConfig:
    """The rendered stereo pair, its triangulation, and the PnP solve."""

    baseline_factor: float = 2.0
    """Stereo baseline in units of epsilon (the paper's 2 epsilon, to the camera's right)."""
    max_triangulation_error_px: float = 1.0
    """Reprojection bound for a triangulated point in the two renders."""
    baseline_retries: int = 2
    """If fewer than a quarter of the points triangulate (stereo flow failed on a near scene), retry with the
    baseline divided by 4, at most this many times."""
    min_points: int = 12
    """Fewer triangulated points than this: no pose."""
    pnp: PnPConfig = field(default_factory=PnPConfig)

    def __post_init__(self) -> None:
        check_config(self, positive=("baseline_factor", "max_triangulation_error_px"),
                     counts=("baseline_retries", "min_points"))



@dataclass
class MapDepthPose:
    """The observation's points in 3-D and the sensor camera's pose solved from them."""

    points3d: np.ndarray
    """(N, 3) in the estimate's camera frame, one per observation point (rows where ``valid`` is False are 0)."""
    valid: np.ndarray
    """(N,) triangulated within the reprojection bound and inside both renders."""
    baseline: float
    solution: AbsolutePose | None
    """sensor_from_estimate (R, t) with its inliers among the valid points; None when PnP found no pose."""
    times: StageTimes
    """The work this took (added to the time of every monitor that uses it)."""

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def map_depth_pose(obs: Observation, scene_map, render_flow: FlowBackend, config: StereoPnPConfig,
                   sw: Stopwatch) -> MapDepthPose:
    """The pose of the sensor camera from a rendered stereo pair, solved once per observation and settings."""
    key = ("map-depth-pose", repr(config))  # its poselib option dicts make the config unhashable
    cached = obs.shared.get(key)
    if cached is None:
        own = Stopwatch()
        X, valid, baseline = _triangulate(obs, scene_map, render_flow, config, own)
        sol = None
        if valid.sum() >= config.min_points:
            with own.stage("geometry"):
                sol = solve_pnp(X[valid], obs.points_sensor[valid], obs.intrinsics, config.pnp)
        result = obs.shared[key] = MapDepthPose(X, valid, baseline, sol, own.finish())
        sw.add(result.times, elapsed=False)  # the caller's clock ran meanwhile
    else:
        result = cached
        sw.add(result.times, elapsed=True)  # as if this monitor had done the work itself
    return result


def _triangulate(obs: Observation, scene_map, render_flow: FlowBackend, cfg: StereoPnPConfig,
                 sw: Stopwatch) -> tuple[np.ndarray, np.ndarray, float]:
    """3-D points in the estimate's frame from a rendered stereo pair; (X (N, 3), valid (N,), baseline).

    The paper's baseline is 2 epsilon. When the scene is so close that the stereo flow fails
    (hundreds of pixels of disparity, e.g. 80 m of baseline at 200 m altitude), retry with a
    shorter one: the baseline sets triangulation precision, not the answer's scale.
    """
    T_est, K = obs.world_from_est, obs.intrinsics.K
    baseline = cfg.baseline_factor * obs.epsilon
    for attempt in range(cfg.baseline_retries + 1):
        world_from_right = T_est.copy()
        world_from_right[:3, 3] += baseline * T_est[:3, 0]  # camera x axis = right
        with sw.stage("render"):
            I_right = render_checked(scene_map, obs.intrinsics, world_from_right, "stereo right")
        with sw.stage("flow"):
            p_right, in_r = track(render_flow, obs.render, I_right, obs.points, obs.intrinsics)
        with sw.stage("geometry"):
            X, valid = triangulate_rendered_pair(obs.points, p_right, K, np.eye(3),
                                                 np.array([-baseline, 0.0, 0.0]), cfg.max_triangulation_error_px)
            valid &= in_r
        if valid.sum() >= max(cfg.min_points, 0.25 * len(obs.points)) or attempt == cfg.baseline_retries:
            break
        baseline /= 4.0
    return X, valid, baseline
