"""VERF-PnP (the paper, Section IV) and its pose correction (the appendix).

Render a stereo pair at the estimate and 2 epsilon away (the paper: to its right; here, by
default, along the direction to the sensor camera: verf.monitors.stereo), triangulate the
good features from the flow between the two renders, track the same points into
the sensor image, and solve PnP with RANSAC. The sensor camera's centre in the
estimate's frame is the estimated offset; confidence = P(|offset| < epsilon) with
|offset| ~ N(estimate, sigma^2), where sigma combines the paper's scale-free
sigma_rel * epsilon with the offset's own first-order uncertainty (the PnP Jacobian
and the reprojection residuals). When that uncertainty is too large for epsilon to be
resolved, the answer is "cannot verify at this epsilon".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from verf.config_checks import check_types
from verf.flow import FlowBackend
from verf.geometry import centre_covariance
from verf.monitors.base import Stopwatch, Verdict, check_config, decided, unverified
from verf.monitors.common import FlowSettings, ObservingMonitor, Observation, SensorGateConfig
from verf.monitors.reliability import ReliabilityConfig, assess
from verf.monitors.stereo import StereoPnPConfig, map_depth_pose
from verf.errors import InvalidInputError
from verf.poses import camera_centre, invert, make_pose, rotation_angle_deg


@dataclass(frozen=True)
class PnPMonitorConfig:
    """VERF-PnP parameters (one set for every scene)."""

    sigma_rel: float = 0.1
    """Standard deviation of the estimated offset length, as a fraction of epsilon (added in quadrature to the
    offset's own first-order uncertainty)."""
    max_offset_std_rel: float = 0.5
    """When the offset's own standard deviation along its direction exceeds this fraction of epsilon, epsilon
    cannot be resolved: cannot verify at this epsilon."""
    cutoff: float = 0.5
    min_features: int = 20
    min_inlier_fraction: float = 0.25
    """Fewer PnP inliers than this fraction of the triangulated points: cannot verify (the sensor image does
    not show the mapped scene from anywhere near the estimate)."""
    validate_correction: bool = False
    """Accept the corrected pose only when VERF-Light finds it within epsilon (its own check at the corrected pose:
    three more renders)."""
    flow: FlowSettings = field(default_factory=FlowSettings)
    gate: SensorGateConfig = field(default_factory=SensorGateConfig)
    stereo: StereoPnPConfig = field(default_factory=StereoPnPConfig)
    """The rendered stereo pair, triangulation and PnP solve (shared with VERF-Light's rotation)."""
    reliability: ReliabilityConfig = field(default_factory=ReliabilityConfig)
    """When the map cannot support a verdict at the estimate (verf.monitors.reliability)."""
    refine_band: tuple[float, float] | None = (0.7, 1.3)
    """Where the first offset measured (in epsilon) falls in this band, measure again from the corrected pose (a
    second render and flow) and decide on the distance from the estimate to the second corrected pose. Dense flow
    shortens a large offset by a few percent; from the corrected pose the residual is small and so is its
    shortening (docs/design.md, "Short offsets near epsilon"). None: one pass, as the paper."""

    def __post_init__(self) -> None:
        check_types(self)
        check_config(self, positive=("sigma_rel", "max_offset_std_rel"), fractions=("cutoff", "min_inlier_fraction"),
                     counts=("min_features",))
        if self.refine_band is not None:
            lo, hi = self.refine_band
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
                raise InvalidInputError(f"PnPMonitorConfig.refine_band must be (low, high) epsilons with 0 <= low < "
                                        f"high, or None; got {self.refine_band}")



class VerfPnP(ObservingMonitor):
    """VERF-PnP monitor; its verdict also carries the PnP-corrected pose."""

    name = "verf-pnp"

    def __init__(self, config: PnPMonitorConfig = PnPMonitorConfig(), flow: FlowBackend | None = None):
        super().__init__(config, flow)
        self.config: PnPMonitorConfig = config

    def decide(self, obs: Observation, scene_map, sw: Stopwatch) -> Verdict:
        depth = map_depth_pose(obs, scene_map, self.render_flow, self.config.stereo, sw)
        signals, why = assess(obs, depth, self.config.reliability)
        if why is not None and depth.n_valid >= self.config.stereo.min_points:
            verdict = unverified(self.name, obs.epsilon, why, self.config.cutoff, n_features=obs.n_features,
                                 n_inliers=depth.n_valid, times=sw.finish())
        else:
            verdict = self._decide(obs, scene_map, depth, sw)
            if self._in_refine_band(verdict):
                verdict = self._refine(obs, scene_map, verdict)
        verdict.extras["reliability"] = signals
        return verdict

    def _in_refine_band(self, verdict: Verdict) -> bool:
        band = self.config.refine_band
        return (band is not None and verdict.verified and verdict.corrected_world_from_cam is not None
                and band[0] <= verdict.offset_norm / verdict.epsilon <= band[1])

    def _refine(self, obs: Observation, scene_map, first: Verdict) -> Verdict:
        """The second pass: VERF-PnP again from the first pass's corrected pose T1. The offset is then the distance
        from the estimate to the second corrected pose T2. T1 is exact (it is where the map was rendered), so T2 is
        as uncertain as the second solve, along the new offset's direction; the confidence uses the larger of that
        and the first pass's uncertainty, never a sharper one than one pass gives. Where the second pass does not
        verify (its map gate and VERF-Light's check of T2 included), the first pass's verdict stands, saying why."""
        cfg, eps, T_est = self.config, obs.epsilon, obs.world_from_est
        d1 = first.offset_norm
        T1 = np.asarray(first.corrected_world_from_cam, float)
        record = {"first_offset_over_epsilon": d1 / eps, "first_confidence": first.confidence,
                  "first_seconds": first.times.total}
        obs2 = self.observe(obs.sensor_image, T1, obs.intrinsics, eps, scene_map)
        second, why = None, obs2.failure
        if obs2.failure is None:
            sw2 = Stopwatch(start=obs2.times)
            depth2 = map_depth_pose(obs2, scene_map, self.render_flow, cfg.stereo, sw2)
            _, gate_why = assess(obs2, depth2, cfg.reliability)
            if gate_why is not None:
                why, times2 = gate_why, sw2.finish()
            else:
                second = self._decide(obs2, scene_map, depth2, sw2)
                times2 = second.times
                why = (second.reason if not second.verified else None if second.corrected_world_from_cam is not None
                       else "VERF-Light did not confirm the second corrected pose")
        else:
            times2 = obs2.times
        times = first.times + times2
        if why is not None or second is None:
            first.extras["pass_2"] = {"ran": False, **record, "why": why}
            first.times = times
            return first
        T2 = np.asarray(second.corrected_world_from_cam, float)
        offset_world = camera_centre(T2) - camera_centre(T_est)
        d2 = float(np.linalg.norm(offset_world))
        u = T1[:3, :3].T @ (offset_world / d2) if d2 > 0 else np.zeros(3)
        cov2 = np.asarray(second.extras["offset_covariance"], float)
        std2 = float(np.sqrt(max(u @ cov2 @ u, 0.0))) if np.all(np.isfinite(cov2)) else math.inf
        offset_std = max(first.extras["offset_std"], std2)
        if not offset_std <= cfg.max_offset_std_rel * eps:
            first.extras["pass_2"] = {"ran": False, **record, "why": f"the second offset is uncertain by "
                                      f"{offset_std / eps:.2f} epsilon (1 sigma)"}
            first.times = times
            return first
        sigma = math.hypot(cfg.sigma_rel * eps, offset_std)
        R = T_est[:3, :3].T @ T1[:3, :3]  # the second camera's axes in the estimate's, where the offset is reported
        extras = dict(second.extras, stereo_baseline=first.extras["stereo_baseline"], offset_std=offset_std,
                      offset_covariance=(R @ cov2 @ R.T).tolist(),
                      pass_2={"ran": True, **record, "second_offset_over_epsilon": d2 / eps,
                              "second_offset_std_over_epsilon": std2 / eps,
                              "residual_over_epsilon": (second.offset_norm or 0.0) / eps})
        verdict = decided(self.name, float(ndtr((eps - d2) / sigma)), cfg.cutoff, eps, n_features=first.n_features,
                          n_inliers=first.n_inliers, n_final=first.n_final,
                          direction_world=(offset_world / d2).tolist() if d2 > 0 else first.direction_world,
                          offset_world=offset_world.tolist(), offset_norm=d2,
                          rotation_error_deg=rotation_angle_deg(invert(T_est)[:3, :3] @ T2[:3, :3]),
                          corrected_world_from_cam=T2.tolist(), times=times, extras=extras)
        verdict.correction_accepted = second.correction_accepted
        return verdict

    def _decide(self, obs: Observation, scene_map, depth, sw: Stopwatch) -> Verdict:
        cfg, eps = self.config, obs.epsilon
        n1 = depth.n_valid
        min_points = cfg.stereo.min_points
        if n1 < min_points:
            if depth.shift_px < cfg.stereo.min_shift_px:
                why = (f"cannot verify at this epsilon: a stereo partner {depth.baseline / eps:.3g} epsilon away shifts "
                       f"the image by {depth.shift_px:.3f} px, and {n1} points triangulated (at least {min_points} "
                       f"needed); a shift of {cfg.stereo.min_shift_px:g} px or more is needed to measure depth")
            else:
                why = f"too few points triangulated from the rendered stereo pair ({n1} < {min_points})"
            return unverified(self.name, eps, why, cfg.cutoff, n_features=obs.n_features, n_inliers=n1,
                              times=sw.finish())
        sol = depth.solution
        n2 = 0 if sol is None else int(sol.inliers.sum())
        need = max(min_points, cfg.min_inlier_fraction * n1)
        if sol is None or n2 < need:
            return unverified(self.name, eps, f"PnP RANSAC found no pose consistent with the sensor image ({n2} of {n1} "
                              f"points are inliers, at least {need:.0f} needed)", cfg.cutoff,
                              n_features=obs.n_features, n_inliers=n1, n_final=n2, times=sw.finish())
        with sw.stage("geometry"):
            X, x = depth.points3d[depth.valid], obs.points_sensor[depth.valid]
            verdict = self._verdict(obs, sol, X, x, n1, depth.baseline, sw)
        if cfg.validate_correction and verdict.corrected_world_from_cam is not None:
            self._validate_correction(obs, scene_map, verdict)
        return verdict

    def _verdict(self, obs: Observation, sol, X: np.ndarray, x: np.ndarray, n1: int, baseline: float,
                 sw: Stopwatch) -> Verdict:
        """Confidence P(|offset| < epsilon) from the offset and its uncertainty, or 'cannot verify at this epsilon'."""
        cfg, eps, T_est = self.config, obs.epsilon, obs.world_from_est
        offset_est = -sol.R.T @ sol.t  # sensor centre in the estimate's frame
        d = float(np.linalg.norm(offset_est))
        u = offset_est / d if d > 0 else np.array([0.0, 0.0, 1.0])
        cov, sigma_px = centre_covariance(sol, X, x, obs.intrinsics.K)
        offset_std = float(np.sqrt(max(u @ cov @ u, 0.0))) if np.all(np.isfinite(cov)) else math.inf
        offset_world = T_est[:3, :3] @ offset_est
        common = dict(n_features=obs.n_features, n_inliers=n1, n_final=int(sol.inliers.sum()),
                      direction_world=(T_est[:3, :3] @ u).tolist(), offset_world=offset_world.tolist(), offset_norm=d,
                      rotation_error_deg=rotation_angle_deg(sol.R),
                      extras={"stereo_baseline": baseline, "offset_std": offset_std, "reprojection_sigma_px": sigma_px,
                              "offset_covariance": np.asarray(cov, float).tolist()})
        if not offset_std <= cfg.max_offset_std_rel * eps:
            return unverified(self.name, eps, f"cannot verify at this epsilon: the estimated offset is uncertain by "
                              f"{offset_std / eps:.2f} epsilon (1 sigma); at most {cfg.max_offset_std_rel:g} is needed",
                              cfg.cutoff, times=sw.finish(), **common)
        sigma = math.hypot(cfg.sigma_rel * eps, offset_std)
        corrected = T_est @ invert(make_pose(sol.R, sol.t))
        return decided(self.name, float(ndtr((eps - d) / sigma)), cfg.cutoff, eps,
                       corrected_world_from_cam=corrected.tolist(), times=sw.finish(), **common)

    def _validate_correction(self, obs: Observation, scene_map, verdict: Verdict) -> None:
        """The paper's appendix: keep the corrected pose only when VERF-Light finds it within epsilon."""
        from verf.monitors.light import LightConfig, VerfLight

        light = VerfLight(LightConfig(flow=self.config.flow, gate=self.config.gate), flow=self.flow)
        corrected = np.asarray(verdict.corrected_world_from_cam)
        check = light.check(obs.sensor_image, corrected, obs.intrinsics, obs.epsilon, scene_map)
        verdict.correction_accepted = check.accepted
        verdict.extras["correction_light_confidence"] = check.confidence
        if not check.accepted:
            verdict.corrected_world_from_cam = None
        verdict.times = verdict.times + check.times
