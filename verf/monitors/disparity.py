"""The paper's baseline: mean flow disparity between the render at the estimate and the
sensor image, scored with a folded normal (sigma 4 px). It ignores scene scale."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from verf.camera import Intrinsics
from verf.flow import FlowBackend
from verf.geometry import EssentialConfig, estimate_relative_pose
from verf.maps.base import SceneMap
from verf.monitors.base import Stopwatch, Verdict, check_inputs, finite_confidence
from verf.monitors.common import FlowSettings, render_estimate_points, track
from verf.poses import rotation_angle_deg


@dataclass(frozen=True)
class DisparityConfig:
    sigma_px: float = 4.0
    """Folded-normal standard deviation, pixels (the paper's 4)."""
    cutoff: float = 0.5
    min_features: int = 20
    estimate_rotation: bool = True
    """Also fit an essential matrix, only to report the rotation error (not used in the score)."""
    flow: FlowSettings = field(default_factory=FlowSettings)
    essential: EssentialConfig = field(default_factory=EssentialConfig)


class DisparityCheck:
    name = "disparity"

    def __init__(self, config: DisparityConfig = DisparityConfig(), flow: FlowBackend | None = None):
        self.config = config
        self.flow = flow if flow is not None else config.flow.build()

    def check(
        self, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
        scene_map: SceneMap,
    ) -> Verdict:
        image, T_est, eps = check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map)
        cfg, sw = self.config, Stopwatch()
        I_est, pts, failed = render_estimate_points(self.name, scene_map, intrinsics, T_est, eps, cfg.flow.features,
                                                    cfg.min_features, cfg.cutoff, sw)
        if failed is not None:
            return failed
        n = len(pts)
        with sw.stage("flow"):
            p_gt, inside = track(self.flow, I_est, image, pts, intrinsics)
        with sw.stage("geometry"):
            disparity = float(np.mean(np.linalg.norm(p_gt[inside] - pts[inside], axis=1))) if inside.any() else np.inf
            # Survival of a folded normal N(0, sigma^2): P(|X| >= mean disparity).
            q = finite_confidence(2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px))))
            rot = None
            if cfg.estimate_rotation and inside.sum() >= 5:
                rel = estimate_relative_pose(pts[inside], p_gt[inside], intrinsics, intrinsics, cfg.essential)
                rot = None if rel is None else rotation_angle_deg(rel.R)
        return Verdict(
            method=self.name, confidence=q, accepted=q >= cfg.cutoff, epsilon=eps, n_features=n, n_inliers=int(inside.sum()),
            n_final=int(inside.sum()), rotation_error_deg=rot, times=sw.finish(), extras={"mean_disparity_px": disparity},
        )
