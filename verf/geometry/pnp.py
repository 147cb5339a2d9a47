"""Stereo triangulation from a rendered pair and PnP with RANSAC plus refinement."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from verf.camera import Intrinsics
from verf.geometry.epipolar import (
    PoselibOptions, normalise, poselib_camera, poselib_options, ransac_value, triangulate_depths,
)


def triangulate_rendered_pair(
    p1: np.ndarray, p2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, max_reproj_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) in camera 1's frame from correspondences between two renders
    of known relative pose cam2_from_cam1 = (R, t), and a validity mask (N,).

    A point is valid when it lies in front of both cameras and reprojects within
    ``max_reproj_px`` in both images.
    """
    x1, x2 = normalise(p1, K), normalise(p2, K)
    l1, l2 = triangulate_depths(R, t, x1, x2)
    X1 = x1 * l1[:, None]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(l1) & np.isfinite(l2) & (l1 > 0) & (l2 > 0)
    X1 = np.where(valid[:, None], X1, 0.0)
    X2 = X1 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        q1 = X1[:, :2] / X1[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        q2 = X2[:, :2] / X2[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        err = np.maximum(np.linalg.norm(q1 - p1, axis=1), np.linalg.norm(q2 - p2, axis=1))
        valid &= err < max_reproj_px
    return X1, valid


@dataclass(frozen=True)
class PnPConfig(PoselibOptions):
    """Absolute pose from 2-D/3-D matches: P3P in LO-RANSAC, then non-linear refinement."""

    backend: Literal["poselib", "opencv"] = "poselib"
    """poselib (LO-RANSAC + bundle adjustment) or OpenCV solvePnPRansac (SQPnP + LM refine)."""
    threshold_px: float = 2.0
    """Reprojection inlier threshold, pixels."""


@dataclass
class AbsolutePose:
    """cam_from_points (R, t): x ~ K (R X + t)."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray  # (N,) bool


def solve_pnp(points3d: np.ndarray, points2d: np.ndarray, intr: Intrinsics, config: PnPConfig = PnPConfig()) -> AbsolutePose | None:
    """RANSAC PnP; None when no pose is found."""
    if len(points3d) < 6:
        return None
    if config.backend == "poselib":
        import poselib

        cam = poselib_camera(intr)
        ransac = poselib_options("ransac", config.ransac, max_reproj_error=config.threshold_px)
        bundle = poselib_options("bundle", config.bundle)
        try:
            pose, info = poselib.estimate_absolute_pose(points2d.astype(np.float64), points3d.astype(np.float64), cam,
                                                        ransac, bundle)
        except (RuntimeError, ValueError):
            return None
        inl = np.asarray(info.get("inliers", []), dtype=bool)
        R, t = np.asarray(pose.R), np.asarray(pose.t).reshape(3)
        if inl.size != len(points3d) or inl.sum() < 6 or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return None
        return AbsolutePose(R, t, inl)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points3d.astype(np.float64), points2d.astype(np.float64), intr.K, None, iterationsCount=int(ransac_value(config.ransac, "max_iterations")),
            reprojectionError=config.threshold_px, confidence=float(ransac_value(config.ransac, "success_prob")), flags=cv2.SOLVEPNP_SQPNP,
        )
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 6:
        return None
    idx = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(points3d[idx].astype(np.float64), points2d[idx].astype(np.float64), intr.K, None, rvec, tvec)
    mask = np.zeros(len(points3d), dtype=bool)
    mask[idx] = True
    return AbsolutePose(cv2.Rodrigues(rvec)[0], tvec.reshape(3), mask)


def centre_covariance(sol: AbsolutePose, points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray,
                      min_sigma_px: float = 0.1) -> tuple[np.ndarray, float]:
    """First-order covariance (3, 3) of the camera centre c = -R^T t of a PnP solution, and the pixel noise used.

    The pixel noise sigma is the RMS reprojection residual of the inliers (n - 6 degrees of
    freedom), at least ``min_sigma_px``. Each inlier contributes J^T J / sigma^2, with J the
    2x6 Jacobian of its projection with respect to a small rotation (left-multiplied) and the
    centre: p = R (X - c), dp/dw = -[p]x, dp/dc = -R. Flow errors are spatially correlated, so
    this is a lower bound on the true spread.
    """
    inl = sol.inliers
    X, x = points3d[inl], points2d[inl]
    c = -sol.R.T @ sol.t
    p = (X - c) @ sol.R.T
    z = p[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    proj = np.stack([fx * p[:, 0] / z + K[0, 2], fy * p[:, 1] / z + K[1, 2]], axis=1)
    dof = max(len(X) - 6, 1)
    sigma = max(float(np.sqrt(np.sum((proj - x) ** 2) / (2 * dof))), min_sigma_px)
    du_dp = np.zeros((len(X), 2, 3))
    du_dp[:, 0, 0] = fx / z
    du_dp[:, 0, 2] = -fx * p[:, 0] / z**2
    du_dp[:, 1, 1] = fy / z
    du_dp[:, 1, 2] = -fy * p[:, 1] / z**2
    skew_p = np.zeros((len(X), 3, 3))
    skew_p[:, 0, 1], skew_p[:, 0, 2], skew_p[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    skew_p[:, 1, 0], skew_p[:, 2, 0], skew_p[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    dp = np.concatenate([-skew_p, np.broadcast_to(-sol.R, (len(X), 3, 3))], axis=2)  # (N, 3, 6)
    J = (du_dp @ dp).reshape(-1, 6)
    info = J.T @ J / sigma**2
    try:
        cov = np.linalg.inv(info)[3:, 3:]
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    if not np.all(np.isfinite(cov)):
        cov = np.full((3, 3), np.inf)
    return cov, sigma
