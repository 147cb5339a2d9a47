"""VERF-Light (the paper, Section V), with rotation compensation.

1. Render I_est at the estimate; track good features to the sensor image I_gt by
   dense flow; 5-point RANSAC gives gt_from_est = (R, t) and the direction to the
   true camera centre, -R^T t, up to scale (cheirality picks the sign).
   Beyond the paper, by default R comes from the map's depth instead (the PnP pose from a
   rendered stereo pair, ``stereo.map_depth_pose``) and t is fitted for that R: over a
   small baseline an essential matrix trades a rotation for a sideways translation, and
   that rotation was nearly all of VERF-Light's error on LLFF (benchmarks/studies/essential_study.py).
2. Render I_test epsilon along that direction. Beyond the paper, I_test gets the
   rotation R (world_from_est * R^T), so that I_test and I_gt share one orientation and
   their points lie on the same epipolar line. With ``FlowSettings.between_renders = "map-depth"``
   (an option) and a map that renders depth, I_test is not rendered at all: the points are placed
   in 3-D by the map's depth at the estimate and projected into the test camera, which is where
   dense flow between the two renders would find them, without its error.
3. Filter the test pairs by Sampson distance and cheirality, project both
   correspondences onto the epipolar lines of E_est,gt, and compare how far each
   moved from the point at infinity pi(K R K^-1 r) (with R = I this is the
   paper's flow magnitude). Confidence = mean Phi((|v_test| - |v_gt|) / sigma).
4. Beyond the paper: when an epsilon move shifts the image by less than
   ``min_epsilon_shift_sigma`` sigmas of flow noise the flow cannot tell inside from outside, and the answer
   is "cannot verify at this epsilon", with the shift that was measured.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from scipy.special import ndtr

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.flow import FlowBackend
from verf.geometry import (
    EssentialConfig, RelativePose, cheirality_mask, essential_from_pose, estimate_relative_pose,
    fundamental_from_essential, normalise, points_at_infinity, prefer_no_rotation, project_onto_epipolar_lines,
    relative_pose_given_rotation, relative_pose_with_inliers, sampson_distance,
)
from verf.errors import InvalidInputError
from verf.monitors.base import Stopwatch, Verdict, check_config, decided, render_checked, unverified
from verf.monitors.common import (
    FlowSettings, ObservingMonitor, Observation, SensorGateConfig, points_in_3d, project_from_estimate, track,
)
from verf.monitors.reliability import ReliabilityConfig, assess
from verf.monitors.stereo import StereoPnPConfig, essential_pose, map_depth_pose
from verf.poses import invert, make_pose, rotation_angle_deg

RelativePoseEstimator = Callable[[np.ndarray, np.ndarray, Intrinsics], "RelativePose | None"]
"""(points on the render, points in the sensor image, intrinsics) -> gt_from_est, or None."""


@dataclass(frozen=True)
class LightConfig:
    """VERF-Light parameters (one set for every scene)."""

    sigma_px: float = 0.5
    """Standard deviation of the flow-magnitude difference in the normal CDF, pixels (the paper's 0.5). Beyond the
    paper, a frame whose flow is noisier (measured from the forward-backward round trip) uses its own noise."""
    cutoff: float = 0.5
    """Accept the estimate when confidence >= cutoff."""
    compensate_rotation: bool = True
    """Render the test image with the rotation the essential matrix implies and measure flow from the point
    at infinity. False is the paper's original method, which assumes no rotation error."""
    min_features: int = 20
    """Fewer good features than this on the render: cannot verify."""
    min_inliers: int = 12
    """Fewer epipolar inliers (n') or final points (n'') than this: cannot verify."""
    min_inlier_fraction: float = 0.25
    """Fewer epipolar inliers than this fraction of the consistently tracked points: cannot verify
    (the sensor image does not show the mapped scene from anywhere near the estimate)."""
    min_final_fraction: float = 0.5
    """Fewer final points (n'') than this fraction of the epipolar inliers (n'): cannot verify. The test image is an
    exact render on the estimated epipolar geometry, so a right E keeps most points (at least 72 % in every clean
    test of room, terrain and LLFF); losing most of them means E fits the image but not the map (a mirrored frame,
    another view of a repetitive scene)."""
    rotation_from: Literal["map-depth", "essential"] = "map-depth"
    """Where the rotation between the estimate and the sensor camera comes from (with compensate_rotation).
    map-depth: the PnP pose from a rendered stereo pair (``stereo``; one more render and render-to-render flow,
    solved once per frame when VERF-PnP runs too), then the direction fitted for that rotation; when PnP finds no
    pose, the essential matrix. essential: the essential matrix alone (cheaper; LLFF fern held-out, 200 tests:
    95.0 % against 98.5 %, benchmarks/studies/essential_study.py --depth-rotation)."""
    stereo: StereoPnPConfig = field(default_factory=StereoPnPConfig)
    """The stereo pair and PnP solve behind rotation_from=map-depth (the same defaults as VERF-PnP's)."""
    rotation_significance: float | None = None
    """With rotation_from=essential: when set, keep the rotation of the estimated essential matrix only when it explains the points significantly
    better than no rotation, at this level (a chi-square test, ``geometry.prefer_no_rotation``); otherwise use R = I
    and the best pure translation. Over a small baseline a rotation and a sideways translation look alike, and the
    estimated rotation is then VERF-Light's main error (benchmarks/studies/essential_study.py). The test treats flow errors as
    independent; they are spatially correlated, so it still finds small spurious rotations significant (measured: 95.5
    against 95.0 % on LLFF fern held-out, no change on room), hence off by default. None: always keep it."""
    min_epsilon_shift_sigma: float = 1.0
    """An epsilon move must shift the image by at least this many sigma_px (median over the points), or the
    answer is "cannot verify at this epsilon": below one sigma of flow noise, the noise decides, not the geometry
    (a point then votes between Phi(-1) and Phi(1) whether the truth is at 0 or 2 epsilon)."""
    flow: FlowSettings = field(default_factory=FlowSettings)
    gate: SensorGateConfig = field(default_factory=SensorGateConfig)
    essential: EssentialConfig = field(default_factory=EssentialConfig)
    reliability: ReliabilityConfig = field(default_factory=ReliabilityConfig)
    """When the map cannot support a verdict at the estimate (verf.monitors.reliability)."""

    def __post_init__(self) -> None:
        check_types(self)
        check_config(self, positive=("sigma_px",), fractions=("cutoff", "min_inlier_fraction", "min_final_fraction"),
                     counts=("min_features", "min_inliers"), nonnegative=("min_epsilon_shift_sigma",))
        if self.rotation_from not in ("map-depth", "essential"):
            raise InvalidInputError(f"LightConfig.rotation_from must be map-depth or essential, got {self.rotation_from!r}")


def pairs_fit_known_geometry(F: np.ndarray, test_from_est_R: np.ndarray, test_from_est_t: np.ndarray, K: np.ndarray,
                           pts: np.ndarray, p_test: np.ndarray, threshold_px: float) -> np.ndarray:
    """(N,) which (render, test image) pairs fit the exactly known geometry between the two renders: within
    ``threshold_px`` of their epipolar lines (Sampson distance under F) and in front of both cameras. A pair that
    fails is a flow error (an occlusion, a repeated texture), not a measurement of the offset."""
    keep = sampson_distance(F, pts, p_test) < threshold_px
    keep &= cheirality_mask(test_from_est_R, test_from_est_t, normalise(pts, K), normalise(p_test, K))
    return keep


def known_relative_pose(gt_from_est: np.ndarray, threshold_px: float) -> RelativePoseEstimator:
    """An estimator that returns a known gt_from_est (the paper's "true E" study), with the inliers it implies."""
    R, t = np.asarray(gt_from_est, float)[:3, :3], np.asarray(gt_from_est, float)[:3, 3]

    def estimate(p1: np.ndarray, p2: np.ndarray, intr: Intrinsics) -> RelativePose | None:
        return None if len(p1) < 5 else relative_pose_with_inliers(R, t, p1, p2, intr, threshold_px)

    return estimate


class VerfLight(ObservingMonitor):
    """VERF-Light monitor. ``check`` returns a :class:`Verdict`."""

    name = "verf-light"

    def __init__(self, config: LightConfig = LightConfig(), flow: FlowBackend | None = None,
                 relative_pose: RelativePoseEstimator | None = None):
        super().__init__(config, flow)
        self.config: LightConfig = config
        self.given_relative_pose = relative_pose
        """An injected estimator (the true-E study) replaces the monitor's own, or None."""

    def essential_relative_pose(self, p1: np.ndarray, p2: np.ndarray, intr: Intrinsics) -> RelativePose | None:
        """gt_from_est from the essential matrix alone, on bare points: what ``relative_pose`` gives with
        rotation_from=essential (as an estimator for benchmarks/studies/essential_study.py)."""
        return self._rotation_test(estimate_relative_pose(p1, p2, intr, intr, self.config.essential), p1, p2, intr)

    def _rotation_test(self, rel: RelativePose | None, p1: np.ndarray, p2: np.ndarray,
                       intr: Intrinsics) -> RelativePose | None:
        """With rotation_significance set, keep the essential matrix's rotation only when it is significant."""
        cfg = self.config
        if rel is None or cfg.rotation_significance is None:
            return rel
        return prefer_no_rotation(rel, p1, p2, intr, cfg.essential.threshold_px, cfg.rotation_significance)

    def relative_pose(self, obs: Observation, scene_map, sw: Stopwatch) -> tuple[RelativePose | None, str]:
        """gt_from_est (R, unit t, inliers) and where its rotation came from."""
        cfg = self.config
        if self.given_relative_pose is not None:
            with sw.stage("geometry"):
                return self.given_relative_pose(obs.points, obs.points_sensor, obs.intrinsics), "given"
        if cfg.compensate_rotation and cfg.rotation_from == "map-depth":
            sol = map_depth_pose(obs, scene_map, self.render_flow, cfg.stereo, sw).solution
            if sol is not None and sol.inliers.sum() >= cfg.min_inliers:
                with sw.stage("geometry"):
                    rel = relative_pose_given_rotation(sol.R, obs.points, obs.points_sensor, obs.intrinsics,
                                                       cfg.essential.threshold_px)
                if rel is not None:
                    return rel, "map-depth"
        rel = essential_pose(obs, cfg.essential, sw)  # shared with the stereo partner's placement
        with sw.stage("geometry"):
            return self._rotation_test(rel, obs.points, obs.points_sensor, obs.intrinsics), "essential"

    def decide(self, obs: Observation, scene_map, sw: Stopwatch) -> Verdict:
        cfg = self.config
        depth = None
        if cfg.compensate_rotation and cfg.rotation_from == "map-depth" and self.given_relative_pose is None:
            depth = map_depth_pose(obs, scene_map, self.render_flow, cfg.stereo, sw)  # shared: solved once per frame
        signals, why = assess(obs, depth, cfg.reliability)
        if why is not None:
            verdict = unverified(self.name, obs.epsilon, why, cfg.cutoff, n_features=obs.n_features, times=sw.finish())
        else:
            verdict = self._decide(obs, scene_map, sw)
        verdict.extras["reliability"] = signals
        return verdict

    def _decide(self, obs: Observation, scene_map, sw: Stopwatch) -> Verdict:
        cfg, eps = self.config, obs.epsilon
        rel, rotation_from = self.relative_pose(obs, scene_map, sw)
        if rel is None:
            return unverified(self.name, eps, "RANSAC found no essential matrix between the render and the sensor image "
                              "(no consistent matches: the estimate may be far off)", cfg.cutoff,
                              n_features=obs.n_features, times=sw.finish())
        n1 = int(rel.inliers.sum())
        dir_world = obs.world_from_est[:3, :3] @ rel.centre2_in_cam1
        common = dict(n_features=obs.n_features, n_inliers=n1, rotation_error_deg=rotation_angle_deg(rel.R),
                      direction_world=dir_world.tolist())
        need = max(cfg.min_inliers, cfg.min_inlier_fraction * len(obs.points))
        if n1 < need:
            return unverified(self.name, eps, f"no consistent epipolar geometry: {n1} of {len(obs.points)} tracked "
                              f"points are inliers (at least {need:.0f} needed)", cfg.cutoff, times=sw.finish(), **common)
        return self._test_image_vote(obs, scene_map, rel, dir_world, sw, common, rotation_from)

    def _test_image_vote(self, obs: Observation, scene_map, rel: RelativePose, dir_world: np.ndarray, sw: Stopwatch,
                         common: dict, rotation_from: str) -> Verdict:
        """Render epsilon along the direction, track the inliers into it, and vote point by point."""
        cfg, eps, K, T_est = self.config, obs.epsilon, obs.intrinsics.K, obs.world_from_est
        pts, p_gt = obs.points[rel.inliers], obs.points_sensor[rel.inliers]
        R_rel = rel.R if cfg.compensate_rotation else np.eye(3)
        world_from_test = make_pose(T_est[:3, :3] @ R_rel.T, T_est[:3, 3] + eps * dir_world)
        if obs.depth is not None:  # the map's depth places the points: their exact motion, no test render
            with sw.stage("geometry"):
                p_test, inside = project_from_estimate(obs, *points_in_3d(obs, pts), world_from_test)
        else:
            with sw.stage("render"):
                I_test = render_checked(scene_map, obs.intrinsics, world_from_test, "test")
            with sw.stage("flow"):
                p_test, inside = track(self.render_flow, obs.render, I_test, pts, obs.intrinsics)
        with sw.stage("geometry"):
            test_from_est = invert(world_from_test) @ T_est
            R_t, t_t = test_from_est[:3, :3], test_from_est[:3, 3]
            if not np.linalg.norm(t_t) > 0:
                return unverified(self.name, eps, f"cannot verify at this epsilon: a move of {eps:g} is below the "
                                  "floating-point resolution of the estimate's position", cfg.cutoff,
                                  times=sw.finish(), **common)
            # E_est,test is known exactly from the two rendered poses; it equals E_est,gt up to scale.
            F = fundamental_from_essential(essential_from_pose(R_t, t_t / np.linalg.norm(t_t)), K, K)
            keep = inside & pairs_fit_known_geometry(F, R_t, t_t, K, pts, p_test, cfg.essential.threshold_px)
            n2 = int(keep.sum())
            need = max(cfg.min_inliers, cfg.min_final_fraction * len(pts))
            if n2 < need:
                return unverified(self.name, eps, f"too few points survive the test-image filters ({n2} of "
                                  f"{len(pts)}, at least {need:.0f} needed): the epipolar geometry fits the image "
                                  "but not the map", cfg.cutoff, n_final=n2, times=sw.finish(), **common)
            r = pts[keep]
            r_inf = points_at_infinity(R_rel, K, K, r)
            v_gt = np.linalg.norm(project_onto_epipolar_lines(fundamental_from_essential(rel.E, K, K), r, p_gt[keep])
                                  - r_inf, axis=1)
            v_test = np.linalg.norm(project_onto_epipolar_lines(F, r, p_test[keep]) - r_inf, axis=1)
            shift = float(np.median(v_test))
            # The flow's noise on this frame, when it exceeds the configured sigma (noise, blur, compression).
            sigma = max(cfg.sigma_px, float(obs.extras.get("flow_noise_px", 0.0)))
            extras = {"median_flow_gt_px": float(np.median(v_gt)), "median_flow_test_px": shift, "sigma_px": sigma,
                      "rotation_from": rotation_from}
            need_px = cfg.min_epsilon_shift_sigma * sigma
            if shift < need_px:
                return unverified(self.name, eps, f"cannot verify at this epsilon: an epsilon move shifts the image by "
                                  f"{shift:.2f} px; at least {need_px:g} px is needed", cfg.cutoff,
                                  n_final=n2, times=sw.finish(), extras=extras, **common)
            q = float(np.mean(ndtr((v_test - v_gt) / sigma)))
        return decided(self.name, q, cfg.cutoff, eps, n_final=n2, times=sw.finish(), extras=extras, **common)
