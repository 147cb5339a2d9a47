"""The paper's baseline: mean flow disparity between the render at the estimate and the
sensor image, scored with a folded normal (sigma 4 px). It ignores scene scale."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from verf.config_checks import check_types
from verf.flow import FlowBackend
from verf.geometry import EssentialConfig, estimate_relative_pose
from verf.monitors.base import Stopwatch, Verdict, check_config, decided
from verf.monitors.common import FlowSettings, ObservingMonitor, Observation, SensorGateConfig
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
    gate: SensorGateConfig = field(default_factory=SensorGateConfig)
    essential: EssentialConfig = field(default_factory=EssentialConfig)

    def __post_init__(self) -> None:
        check_types(self)
        check_config(self, positive=("sigma_px",), fractions=("cutoff",), counts=("min_features",))



class DisparityCheck(ObservingMonitor):
    name = "disparity"

    def __init__(self, config: DisparityConfig = DisparityConfig(), flow: FlowBackend | None = None):
        super().__init__(config, flow)
        self.config: DisparityConfig = config

    def decide(self, obs: Observation, scene_map, sw: Stopwatch) -> Verdict:
        cfg, n = self.config, len(obs.points)
        with sw.stage("geometry"):
            disparity = float(np.mean(np.linalg.norm(obs.points_sensor - obs.points, axis=1)))
            # Survival of a folded normal N(0, sigma^2): P(|X| >= mean disparity).
            q = 2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px)))
            rot = None
            if cfg.estimate_rotation and n >= 5:
                rel = estimate_relative_pose(obs.points, obs.points_sensor, obs.intrinsics, obs.intrinsics, cfg.essential)
                rot = None if rel is None else rotation_angle_deg(rel.R)
        return decided(self.name, q, cfg.cutoff, obs.epsilon, n_features=obs.n_features, n_inliers=n, n_final=n,
                       rotation_error_deg=rot, times=sw.finish(), extras={"mean_disparity_px": disparity})
