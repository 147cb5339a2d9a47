"""VERF-Light (the paper, Section V), with rotation compensation.

1. Render I_est at the estimate; track good features to the sensor image I_gt by
   dense flow; 5-point RANSAC gives gt_from_est = (R, t) and the direction to the
   true camera centre, -R^T t, up to scale (cheirality picks the sign).
2. Render I_test epsilon along that direction. Beyond the paper, I_test gets the
   rotation the essential matrix implies (world_from_est * R^T), so that I_test
   and I_gt share one orientation and their points lie on the same epipolar line.
3. Filter the test pairs by Sampson distance and cheirality, project both
   correspondences onto the epipolar lines of E_est,gt, and compare how far each
   moved from the point at infinity pi(K R K^-1 r) (with R = I this is the
   paper's flow magnitude). Confidence = mean Phi((|v_test| - |v_gt|) / sigma).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from verf.camera import Intrinsics
from verf.flow import FlowBackend
from verf.geometry import (
    EssentialConfig, cheirality_mask, essential_from_pose, estimate_relative_pose, fundamental_from_essential, normalise,
    points_at_infinity, project_onto_epipolar_lines, sampson_distance,
)
from verf.maps.base import SceneMap
from verf.monitors.base import Stopwatch, Verdict, check_inputs, finite_confidence, render_checked, unverified
from verf.monitors.common import FlowSettings, render_estimate_points, track
from verf.poses import invert, make_pose, rotation_angle_deg


@dataclass(frozen=True)
class LightConfig:
    """VERF-Light parameters (one set for every scene)."""

    sigma_px: float = 0.5
    """Standard deviation of the flow-magnitude difference in the normal CDF, pixels (the paper's 0.5)."""
    cutoff: float = 0.5
    """Accept the estimate when confidence >= cutoff."""
    compensate_rotation: bool = True
    """Render the test image with the rotation the essential matrix implies and measure flow from the point
    at infinity. False is the paper's original method, which assumes no rotation error."""
    min_features: int = 20
    """Fewer good features than this on the render: cannot verify."""
    min_inliers: int = 12
    """Fewer epipolar inliers (n') or final points (n'') than this: cannot verify."""
    flow: FlowSettings = field(default_factory=FlowSettings)
    essential: EssentialConfig = field(default_factory=EssentialConfig)


class VerfLight:
    """VERF-Light monitor. ``check`` returns a :class:`Verdict`."""

    name = "verf-light"

    def __init__(self, config: LightConfig = LightConfig(), flow: FlowBackend | None = None):
        self.config = config
        self.flow = flow if flow is not None else config.flow.build()

    def check(
        self, sensor_image: np.ndarray, world_from_est: np.ndarray, intrinsics: Intrinsics, epsilon: float,
        scene_map: SceneMap, true_relative: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Verdict:
        """Is the estimate's position within epsilon of the truth?

        sensor_image: (H, W, 3) float32 RGB in [0, 1] taken at the unknown true pose.
        world_from_est: 4x4 pose estimate (OpenCV camera frame).
        true_relative: optional exact gt_from_est (R, t) to replace the RANSAC
        estimate (the paper's "true E" study); never used at run time.
        """
        image, T_est, eps = check_inputs(sensor_image, world_from_est, intrinsics, epsilon, scene_map)
        cfg, sw = self.config, Stopwatch()
        K = intrinsics.K

        I_est, pts, failed = render_estimate_points(self.name, scene_map, intrinsics, T_est, eps, cfg.flow.features,
                                                    cfg.min_features, cfg.cutoff, sw)
        if failed is not None:
            return failed
        n = len(pts)
        with sw.stage("flow"):
            p_gt, inside = track(self.flow, I_est, image, pts, intrinsics)
        pts, p_gt = pts[inside], p_gt[inside]
        with sw.stage("geometry"):
            if true_relative is not None:
                from verf.geometry import RelativePose

                R, t = np.asarray(true_relative[0], float), np.asarray(true_relative[1], float)
                t = t / max(np.linalg.norm(t), 1e-300)
                F = fundamental_from_essential(essential_from_pose(R, t), K, K)
                keep = sampson_distance(F, pts, p_gt) < cfg.essential.threshold_px
                keep &= cheirality_mask(R, t, normalise(pts, K), normalise(p_gt, K))
                rel = RelativePose(R, t, keep) if len(pts) >= 5 else None
            else:
                rel = estimate_relative_pose(pts, p_gt, intrinsics, intrinsics, cfg.essential)
        if rel is None:
            return unverified(self.name, eps, "RANSAC found no essential matrix between the render and the sensor image "
                              "(no consistent matches: the estimate may be far off)", cfg.cutoff, n_features=n, times=sw.finish())
        n1 = int(rel.inliers.sum())
        rot_err = rotation_angle_deg(rel.R)
        dir_est = rel.centre2_in_cam1
        dir_world = T_est[:3, :3] @ dir_est
        common = dict(n_features=n, n_inliers=n1, rotation_error_deg=rot_err, direction_world=dir_world.tolist())
        if n1 < cfg.min_inliers:
            return unverified(self.name, eps, f"no consistent epipolar geometry: {n1} inliers < {cfg.min_inliers}",
                              cfg.cutoff, times=sw.finish(), **common)
        pts, p_gt = pts[rel.inliers], p_gt[rel.inliers]

        # The test camera: epsilon along the direction, oriented like the sensor camera (if compensating).
        R_rel = rel.R if cfg.compensate_rotation else np.eye(3)
        world_from_test = make_pose(T_est[:3, :3] @ R_rel.T, T_est[:3, 3] + eps * dir_world)
        with sw.stage("render"):
            I_test = render_checked(scene_map, intrinsics, world_from_test, "test")
        with sw.stage("flow"):
            p_test, inside = track(self.flow, I_est, I_test, pts, intrinsics)
        with sw.stage("geometry"):
            test_from_est = invert(world_from_test) @ T_est
            R_t, t_t = test_from_est[:3, :3], test_from_est[:3, 3]
            # E_est,test is known exactly from the two rendered poses; it equals E_est,gt up to scale.
            F = fundamental_from_essential(essential_from_pose(R_t, t_t / np.linalg.norm(t_t)), K, K)
            F_gt = fundamental_from_essential(rel.E, K, K)
            keep = inside & (sampson_distance(F, pts, p_test) < cfg.essential.threshold_px)
            keep &= cheirality_mask(R_t, t_t, normalise(pts, K), normalise(p_test, K))
            n2 = int(keep.sum())
            if n2 < cfg.min_inliers:
                return unverified(self.name, eps, f"too few points survive the test-image filters ({n2} < {cfg.min_inliers})",
                                  cfg.cutoff, n_final=n2, times=sw.finish(), **common)
            r, r_gt, r_test = pts[keep], p_gt[keep], p_test[keep]
            r_gt = project_onto_epipolar_lines(F_gt, r, r_gt)
            r_test = project_onto_epipolar_lines(F, r, r_test)
            r_inf = points_at_infinity(R_rel, K, K, r)
            v_gt = np.linalg.norm(r_gt - r_inf, axis=1)
            v_test = np.linalg.norm(r_test - r_inf, axis=1)
            q = finite_confidence(float(np.mean(ndtr((v_test - v_gt) / cfg.sigma_px))))
        return Verdict(
            method=self.name, confidence=q, accepted=q >= cfg.cutoff, epsilon=eps, n_final=n2, times=sw.finish(),
            extras={"median_flow_gt_px": float(np.median(v_gt)), "median_flow_test_px": float(np.median(v_test))},
            **common,
        )
