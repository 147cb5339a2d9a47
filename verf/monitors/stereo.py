"""The pose of the sensor camera from the map's depth: the depth the map renders, or a rendered stereo pair; then PnP.

With ``FlowSettings.between_renders = "map-depth"`` (an option) and a map that renders depth at the estimate (the
mesh, the MPI, the Gaussians), the render's points are placed in 3-D by it and no stereo pair is rendered. By
default, as in the paper:

The stereo partner is rendered along the direction to the sensor camera that the essential matrix
between the render and the sensor image gives, not to the camera's right as in the paper. Dense flow
is not equally accurate in every direction and at every motion: it smooths the parallax between near
and far points, and more so across the flow than along it. With a partner to the right, PnP then
explains part of a vertical or forward offset with a rotation and shortens the offset (LLFF fern
held-out, 100 tests a variant: median -2.9 % translation, -3.1 % rotation variant). With the partner
along the offset, the stereo flow and the sensor flow are distorted alike and most of the bias
cancels (2 epsilon away, the default: -1.3 % and -1.5 %; 1 epsilon away: -0.6 % and -0.7 %, with the
same median absolute error of about 1.5 %; benchmarks/studies/pnp_bias.py, with --partner right for the
paper's pair).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from verf.config_checks import check_types
from verf.flow import FlowBackend
from verf.geometry import (
    AbsolutePose, EssentialConfig, PnPConfig, RelativePose, estimate_relative_pose, solve_pnp, triangulate_rendered_pair,
)
from verf.errors import InvalidInputError
from verf.monitors.base import Stopwatch, check_config, render_checked
from verf.monitors.common import Observation, points_in_3d, project_from_estimate, shared_work, track


@dataclass(frozen=True)
class StereoPnPConfig:
    """The rendered stereo pair, its triangulation, and the PnP solve."""

    partner: Literal["offset", "right"] = "offset"
    """Where the stereo partner is rendered. offset: along the direction to the sensor camera from the essential
    matrix between the render and the sensor image (``essential``), or to the right when there is none. right:
    to the camera's right (the paper)."""
    baseline_factor: float = 2.0
    """Stereo baseline in units of epsilon (the paper's 2). 1 and 2 along the offset scored alike on room and terrain
    (200 tests a table, every table within 0.5 points), and 2 triangulates more precisely where an epsilon move
    shifts the image by under a pixel (room-far: VERF-PnP 95.0 against 92.5 %). The two were also compared on the
    LLFF held-out views (97.9 % with 1), so that choice saw held-out data (docs/design.md); on LLFF fern's offset bias
    alone, 1 was slightly better (benchmarks/studies/pnp_bias.py --baseline-factor 1)."""
    max_triangulation_error_px: float = 1.0
    """Reprojection bound for a triangulated point in the two renders."""
    baseline_retries: int = 2
    """If fewer than a quarter of the points triangulate (stereo flow failed on a near scene), retry with the
    baseline divided by 4, at most this many times."""
    min_points: int = 12
    """Fewer triangulated points than this: no pose (and VERF-PnP, which also needs this many PnP inliers, cannot
    verify)."""
    min_shift_px: float = 0.5
    """When too few points triangulate and the partner shifts them by less than this (median), the pair could not
    measure depth at this epsilon, and VERF-PnP says so ("cannot verify at this epsilon", with the shift). The
    same 0.5 px as VERF-Light's bound on an epsilon move. Where points do triangulate, the offset's own
    uncertainty decides (``PnPMonitorConfig.max_offset_std_rel``)."""
    pnp: PnPConfig = field(default_factory=PnPConfig)
    essential: EssentialConfig = field(default_factory=EssentialConfig)
    """The essential matrix whose direction places the partner (partner=offset)."""

    def __post_init__(self) -> None:
        check_types(self)
        check_config(self, positive=("baseline_factor", "max_triangulation_error_px"), nonnegative=("min_shift_px",),
                     counts=("baseline_retries", "min_points"))
        if self.partner not in ("offset", "right"):
            raise InvalidInputError(f"StereoPnPConfig.partner must be offset or right, got {self.partner!r}")



@dataclass
class MapDepthPose:
    """The observation's points in 3-D and the sensor camera's pose solved from them."""

    points3d: np.ndarray
    """(N, 3) in the estimate's camera frame, one per observation point (rows where ``valid`` is False are 0)."""
    valid: np.ndarray
    """(N,) triangulated within the reprojection bound and inside both renders."""
    baseline: float
    direction: np.ndarray
    """(3,) unit direction from the estimate to the stereo partner, in the estimate's frame."""
    shift_px: float
    """Median shift of the points between the estimate's render and the partner, pixels."""
    solution: AbsolutePose | None
    """sensor_from_estimate (R, t) with its inliers among the valid points; None when PnP found no pose."""

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def map_depth_pose(obs: Observation, scene_map, render_flow: FlowBackend, config: StereoPnPConfig,
                   sw: Stopwatch) -> MapDepthPose:
    """The pose of the sensor camera from a rendered stereo pair, solved once per observation and settings."""
    direction = np.array([1.0, 0.0, 0.0])  # the camera's right
    if config.partner == "offset":
        rel = essential_pose(obs, config.essential, sw)
        if rel is not None:
            direction = rel.centre2_in_cam1

    def solve(own: Stopwatch) -> MapDepthPose:
        X, valid, baseline, shift = _triangulate(obs, scene_map, render_flow, config, direction, own)
        sol = None
        if valid.sum() >= config.min_points:
            with own.stage("geometry"):
                sol = solve_pnp(X[valid], obs.points_sensor[valid], obs.intrinsics, config.pnp)
        return MapDepthPose(X, valid, baseline, direction, shift, sol)

    # repr: its poselib option dicts make the config unhashable; it fixes the direction too
    return shared_work(obs, ("map-depth-pose", repr(config)), solve, sw)


def essential_pose(obs: Observation, config: EssentialConfig, sw: Stopwatch) -> RelativePose | None:
    """gt_from_est from the essential matrix between the render and the sensor image, once per observation."""
    def solve(own: Stopwatch) -> RelativePose | None:
        with own.stage("geometry"):
            return estimate_relative_pose(obs.points, obs.points_sensor, obs.intrinsics, obs.intrinsics, config)

    return shared_work(obs, ("essential", repr(config)), solve, sw)


def _triangulate(obs: Observation, scene_map, render_flow: FlowBackend, cfg: StereoPnPConfig, direction: np.ndarray,
                 sw: Stopwatch) -> tuple[np.ndarray, np.ndarray, float, float]:
    """3-D points in the estimate's frame from a rendered stereo pair; (X (N, 3), valid (N,), baseline, median
    shift of the points between the pair in pixels). With the map's depth at the estimate (``obs.depth``) the points
    are placed by it, and the shift is that of their exact projections into the partner, which is not rendered.

    The partner is ``baseline_factor`` epsilon along ``direction`` (estimate's frame). When the scene
    is so close that the stereo flow fails (hundreds of pixels of disparity, e.g. 80 m of baseline
    at 200 m altitude), retry with a shorter one: the baseline sets triangulation precision, not the
    answer's scale.
    """
    T_est, K = obs.world_from_est, obs.intrinsics.K
    baseline = cfg.baseline_factor * obs.epsilon
    if obs.depth is not None:  # the map's own depth: no partner render, no flow, no triangulation error
        with sw.stage("geometry"):
            X, valid = points_in_3d(obs, obs.points)
            world_from_partner = T_est.copy()
            world_from_partner[:3, 3] += baseline * (T_est[:3, :3] @ direction)
            p_partner, inside = project_from_estimate(obs, X, valid, world_from_partner)
            moved = np.linalg.norm(p_partner - obs.points, axis=1)[inside]
            X[~valid] = 0.0
            return X, valid, baseline, float(np.median(moved)) if moved.size else 0.0
    for attempt in range(cfg.baseline_retries + 1):
        world_from_partner = T_est.copy()
        world_from_partner[:3, 3] += baseline * (T_est[:3, :3] @ direction)
        with sw.stage("render"):
            I_partner = render_checked(scene_map, obs.intrinsics, world_from_partner, "stereo partner")
        with sw.stage("flow"):
            p_partner, inside = track(render_flow, obs.render, I_partner, obs.points, obs.intrinsics)
        with sw.stage("geometry"):
            X, valid = triangulate_rendered_pair(obs.points, p_partner, K, np.eye(3), -baseline * direction,
                                                 cfg.max_triangulation_error_px)
            valid &= inside
            moved = np.linalg.norm(p_partner - obs.points, axis=1)[inside]
            shift = float(np.median(moved)) if moved.size else 0.0
        if valid.sum() >= max(cfg.min_points, 0.25 * len(obs.points)) or attempt == cfg.baseline_retries:
            break
        baseline /= 4.0
    return X, valid, baseline, shift
