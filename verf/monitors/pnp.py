"""VERF-PnP (the paper, Section IV) and its pose correction (the appendix).

Render a stereo pair at the estimate and 2 epsilon to its right, triangulate the
good features from the flow between the two renders, track the same points into
the sensor image, and solve PnP with RANSAC. The sensor camera's centre in the
estimate's frame is the estimated offset; confidence = P(|offset| < epsilon)
with |offset| ~ N(estimate, (sigma_rel * epsilon)^2), scale-free by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from verf.camera import Intrinsics
from verf.flow import FlowBackend
from verf.geometry import PnPConfig, solve_pnp, triangulate_rendered_pair
from verf.maps.base import SceneMap
from verf.monitors.base import Stopwatch, Verdict, check_inputs, finite_confidence, render_checked, unverified
from verf.monitors.common import FlowSettings, render_estimate_points, track
from verf.poses import invert, make_pose, rotation_angle_deg


@dataclass(frozen=True)
class PnPMonitorConfig:
    """VERF-PnP parameters (one set for every scene)."""

    sigma_rel: float = 0.1
    """Standard deviation of the estimated offset length, as a fraction of epsilon."""
    baseline_factor: float = 2.0
    """Stereo baseline in units of epsilon (the paper's 2 epsilon, to the camera's right)."""
    cutoff: float = 0.5
    min_features: int = 20
    min_points: int = 12
    """Fewer triangulated points or PnP inliers than this: cannot verify."""
    max_triangulation_error_px: float = 1.0
    """Reprojection bound for a triangulated point in the two renders."""
    baseline_retries: int = 2
    """If fewer than a quarter of the points triangulate (stereo flow failed on a near scene), retry with the
    baseline divided by 4, at most this many times."""
    validate_correction: bool = False
    """Accept the corrected pose only when VERF-Light finds it within epsilon (two more renders)."""
    flow: FlowSettings = field(default_factory=FlowSettings)
    pnp: PnPConfig = field(default_factory=PnPConfig)


class VerfPnP:
    """VERF-PnP monitor; its verdict also carries the PnP-corrected pose."""

    name = "verf-pnp"

    def __init__(self, config: PnPMonitorConfig = PnPMonitorConfig(), flow: FlowBackend | None = None):
        self.config = config
        self.flow = flow if flow is not None else config.flow.build()

    def check(
        self, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
        scene_map: SceneMap,
    ) -> Verdict:
        image, T_est, eps = check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map)
        cfg, sw, K = self.config, Stopwatch(), intrinsics.K
        I_est, pts, failed = render_estimate_points(self.name, scene_map, intrinsics, T_est, eps, cfg.flow.features,
                                                    cfg.min_features, cfg.cutoff, sw)
        if failed is not None:
            return failed
        n = len(pts)
        with sw.stage("flow"):
            p_gt, in_g = track(self.flow, I_est, image, pts, intrinsics)
        # The paper's baseline is 2 epsilon. When the scene is so close that the stereo flow fails
        # (hundreds of pixels of disparity, e.g. 80 m of baseline at 200 m altitude), retry with a
        # shorter one: the baseline sets triangulation precision, not the answer's scale.
        baseline = cfg.baseline_factor * eps
        for attempt in range(cfg.baseline_retries + 1):
            world_from_right = T_est.copy()
            world_from_right[:3, 3] += baseline * T_est[:3, 0]  # camera x axis = right
            with sw.stage("render"):
                I_right = render_checked(scene_map, intrinsics, world_from_right, "stereo right")
            with sw.stage("flow"):
                p_right, in_r = track(self.flow, I_est, I_right, pts, intrinsics)
            with sw.stage("geometry"):
                X_est, valid = triangulate_rendered_pair(pts, p_right, K, np.eye(3), np.array([-baseline, 0.0, 0.0]),
                                                         cfg.max_triangulation_error_px)
                valid &= in_r & in_g
                n1 = int(valid.sum())
            if n1 >= max(cfg.min_points, 0.25 * n) or attempt == cfg.baseline_retries:
                break
            baseline /= 4.0
        with sw.stage("geometry"):
            if n1 < cfg.min_points:
                return unverified(self.name, eps, f"too few points triangulated from the rendered stereo pair "
                                  f"({n1} < {cfg.min_points})", cfg.cutoff, n_features=n, n_inliers=n1, times=sw.finish())
            sol = solve_pnp(X_est[valid], p_gt[valid], intrinsics, cfg.pnp)
        if sol is None or sol.inliers.sum() < cfg.min_points:
            n2 = 0 if sol is None else int(sol.inliers.sum())
            return unverified(self.name, eps, f"PnP RANSAC found no pose consistent with the sensor image ({n2} inliers)",
                              cfg.cutoff, n_features=n, n_inliers=n1, n_final=n2, times=sw.finish())
        gt_from_est = make_pose(sol.R, sol.t)
        offset_est = -sol.R.T @ sol.t  # sensor centre in the estimate's frame
        d = float(np.linalg.norm(offset_est))
        offset_world = T_est[:3, :3] @ offset_est
        q = finite_confidence(float(ndtr((eps - d) / (cfg.sigma_rel * eps))))
        corrected = T_est @ invert(gt_from_est)
        verdict = Verdict(
            method=self.name, confidence=q, accepted=q >= cfg.cutoff, epsilon=eps, n_features=n, n_inliers=n1,
            n_final=int(sol.inliers.sum()), direction_world=(offset_world / max(d, 1e-300)).tolist(),
            offset_world=offset_world.tolist(), offset_norm=d, rotation_error_deg=rotation_angle_deg(sol.R),
            corrected_world_from_cam=corrected.tolist(), times=sw.finish(),
            extras={"stereo_baseline": baseline},
        )
        if cfg.validate_correction:
            from verf.monitors.light import LightConfig, VerfLight

            light = VerfLight(LightConfig(flow=cfg.flow), flow=self.flow).check(image, corrected, intrinsics, eps, scene_map)
            verdict.correction_accepted = light.accepted
            verdict.extras["correction_light_confidence"] = light.confidence
            if not light.accepted:
                verdict.corrected_world_from_cam = None
            verdict.times.render += light.times.render
            verdict.times.flow += light.times.flow
            verdict.times.geometry += light.times.geometry
            verdict.times.total += light.times.total
        return verdict
