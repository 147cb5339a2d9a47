"""Two-view geometry on pixel correspondences: essential matrix, cheirality,
Sampson distance, epipolar projection, triangulation.

Relative poses are ``cam2_from_cam1`` (R, t): X2 = R X1 + t, the convention of
OpenCV and poselib. With image 1 the render at the estimate and image 2 the
sensor image, the sensor camera's centre in the estimate's frame is -R^T t.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import math

import cv2
import numpy as np

from verf.camera import Intrinsics
from verf.config_checks import check_types


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t]x R for cam2_from_cam1 (R, t): x2^T E x1 = 0 in normalised coordinates."""
    return skew(np.asarray(t, dtype=np.float64).reshape(3)) @ R


def fundamental_from_essential(E: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> np.ndarray:
    return np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)


def normalise(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> homogeneous normalised rays (N, 3) with z = 1."""
    x = (points[:, 0] - K[0, 2]) / K[0, 0]
    y = (points[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def sampson_distance(F: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels) of correspondences p1 <-> p2 (N, 2) to F."""
    x1 = np.column_stack([p1, np.ones(len(p1))])
    x2 = np.column_stack([p2, np.ones(len(p2))])
    Fx1 = x1 @ F.T
    Ftx2 = x2 @ F
    num = np.einsum("ij,ij->i", x2, Fx1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def project_onto_epipolar_lines(F: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Closest points to p2 (N, 2) on the epipolar lines F p1 in image 2."""
    x1 = np.column_stack([p1, np.ones(len(p1))])
    lines = x1 @ F.T  # (a, b, c): a u + b v + c = 0
    a, b, c = lines[:, 0], lines[:, 1], lines[:, 2]
    n2 = np.maximum(a * a + b * b, 1e-300)
    d = (a * p2[:, 0] + b * p2[:, 1] + c) / n2
    return np.stack([p2[:, 0] - a * d, p2[:, 1] - b * d], axis=1)


def triangulate_depths(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (lambda1, lambda2) of each ray pair x1 (N, 3), x2 (N, 3) (normalised, z = 1).

    Least squares of lambda2 x2 = lambda1 R x1 + t, vectorised. A point is in
    front of both cameras (the cheirality condition) when both are positive.
    """
    a = x1 @ R.T  # R x1
    b = -x2
    # Normal equations of [a b] [l1 l2]^T = -t.
    aa = np.einsum("ij,ij->i", a, a)
    bb = np.einsum("ij,ij->i", b, b)
    ab = np.einsum("ij,ij->i", a, b)
    at = -(a @ t)
    bt = -(b @ t)
    det = aa * bb - ab * ab
    det = np.where(np.abs(det) < 1e-15, np.nan, det)
    l1 = (bb * at - ab * bt) / det
    l2 = (aa * bt - ab * at) / det
    return l1, l2


def cheirality_mask(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """True where the triangulated point lies in front of both cameras."""
    l1, l2 = triangulate_depths(R, t, x1, x2)
    with np.errstate(invalid="ignore"):
        return np.isfinite(l1) & np.isfinite(l2) & (l1 > 0) & (l2 > 0)


def pose_from_essential(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (R, t) of E's four decompositions with the most points in front of both cameras.

    Our own cheirality vote rather than cv2.recoverPose, whose default
    distanceThresh of 50 rejects every point of a scene more than 50 baselines away.
    Returns R, unit t, and the cheirality mask of the winner.
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.reshape(3)
    best = None
    for R in (R1, R2):
        for s in (1.0, -1.0):
            m = cheirality_mask(R, s * t, x1, x2)
            if best is None or m.sum() > best[2].sum():
                best = (R, s * t, m)
    assert best is not None
    R, t, m = best
    return R, t / np.linalg.norm(t), m


RANSAC_DEFAULTS: dict[str, float] = {"success_prob": 0.9999, "max_iterations": 1000, "min_iterations": 50}
"""verf's RANSAC options (poselib's own defaults run 1000-100000 iterations: ten times the time for no measured gain)."""


POSELIB_LOSSES = ("TRIVIAL", "TRUNCATED", "HUBER", "CAUCHY", "TRUNCATED_LE_ZACH")
"""The robust losses poselib's bundle adjustment knows (its BundleOptions.loss_type)."""


def poselib_options(kind: Literal["ransac", "bundle"], given: dict, **fixed) -> dict:
    """poselib's option dict from a config's pass-through dict, checked against the options poselib knows."""
    import poselib

    from verf.errors import InvalidInputError

    known = dict(poselib.RansacOptions() if kind == "ransac" else poselib.BundleOptions())
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise InvalidInputError(f"unknown poselib {kind} option(s) {unknown}; poselib knows {sorted(known)}")
    for key, value in given.items():
        default = known[key]
        number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        ok = isinstance(value, bool) if isinstance(default, bool) else (
            isinstance(value, str) if isinstance(default, str) else number)
        if not ok:
            raise InvalidInputError(f"poselib {kind} option {key}={value!r} must be of type {type(default).__name__} "
                                    f"(poselib's default is {default!r})")
    loss = given.get("loss_type") if kind == "bundle" else None
    if loss is not None and loss not in POSELIB_LOSSES:
        raise InvalidInputError(f"poselib bundle option loss_type={loss!r} is not one of {POSELIB_LOSSES} "
                                "(poselib would silently use its default)")
    return {**given, **fixed}


@dataclass(frozen=True)
class PoselibOptions:
    """poselib's own RANSAC and refinement options, passed through (as hloc passes pycolmap's), checked at construction."""

    ransac: dict[str, float] = field(default_factory=lambda: dict(RANSAC_DEFAULTS))
    """poselib RansacOptions (the inlier threshold comes from threshold_px); OpenCV reads success_prob and
    max_iterations."""
    bundle: dict[str, float | str] = field(default_factory=dict)
    """poselib BundleOptions for the final refinement on the inliers ({} keeps poselib's)."""

    def __post_init__(self) -> None:
        check_types(self)
        poselib_options("ransac", self.ransac)
        poselib_options("bundle", self.bundle)


@dataclass(frozen=True)
class EssentialConfig(PoselibOptions):
    """5-point essential matrix with locally optimised RANSAC (poselib)."""

    backend: Literal["poselib", "opencv"] = "poselib"
    """poselib (LO-RANSAC + bundle refinement) or OpenCV USAC_ACCURATE; see benchmarks/studies/geometry_solvers.py."""
    threshold_px: float = 1.0
    """Inlier threshold on the epipolar (Sampson) error, pixels; also the paper's delta."""


@dataclass
class RelativePose:
    """cam2_from_cam1 estimated from correspondences."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,), unit length
    inliers: np.ndarray  # (N,) bool: RANSAC inlier and in front of both cameras

    @property
    def E(self) -> np.ndarray:
        return essential_from_pose(self.R, self.t)

    @property
    def centre2_in_cam1(self) -> np.ndarray:
        """Unit direction from camera 1's centre to camera 2's, in camera 1's frame."""
        c = -self.R.T @ self.t
        return c / np.linalg.norm(c)


def ransac_value(options: dict, key: str) -> float:
    """A RANSAC option for the OpenCV backend: the config's, else verf's default."""
    return options.get(key, RANSAC_DEFAULTS[key])


def poselib_camera(intr: Intrinsics) -> dict:
    """The poselib camera dictionary of a pinhole camera."""
    return {"model": "PINHOLE", "width": int(intr.width), "height": int(intr.height),
            "params": [intr.fx, intr.fy, intr.cx, intr.cy]}


def estimate_relative_pose(
    p1: np.ndarray, p2: np.ndarray, intr1: Intrinsics, intr2: Intrinsics, config: EssentialConfig = EssentialConfig()
) -> RelativePose | None:
    """RANSAC 5-point relative pose; None when no model is found (too few points, degenerate data)."""
    if len(p1) < 5:
        return None
    K1, K2 = intr1.K, intr2.K
    x1, x2 = normalise(p1, K1), normalise(p2, K2)
    if config.backend == "poselib":
        import poselib

        ransac = poselib_options("ransac", config.ransac, max_epipolar_error=config.threshold_px)
        bundle = poselib_options("bundle", config.bundle)
        try:
            pose, info = poselib.estimate_relative_pose(
                p1.astype(np.float64), p2.astype(np.float64), poselib_camera(intr1), poselib_camera(intr2), ransac, bundle
            )
        except (RuntimeError, ValueError):
            return None
        inl = np.asarray(info.get("inliers", []), dtype=bool)
        if inl.size != len(p1) or inl.sum() < 5:
            return None
        R = np.asarray(pose.R, dtype=np.float64)
        t = np.asarray(pose.t, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(R)) or np.linalg.norm(t) < 1e-12:
            return None
        t = t / np.linalg.norm(t)
        inl &= cheirality_mask(R, t, x1, x2)
        return RelativePose(R, t, inl)
    # OpenCV USAC on normalised coordinates (identity K), threshold scaled to normalised units.
    f = 0.5 * (K1[0, 0] + K1[1, 1])
    try:
        E, mask = cv2.findEssentialMat(
            x1[:, :2], x2[:, :2], np.eye(3), method=cv2.USAC_ACCURATE, prob=float(ransac_value(config.ransac, "success_prob")),
            threshold=config.threshold_px / f, maxIters=int(ransac_value(config.ransac, "max_iterations")),
        )
    except cv2.error:
        return None
    if E is None or E.shape[0] < 3 or mask is None:
        return None
    E = E[:3]
    inl = mask.ravel().astype(bool)
    if inl.sum() < 5:
        return None
    R, t, cheir = pose_from_essential(E, x1[inl], x2[inl])
    full = np.zeros(len(p1), dtype=bool)
    full[np.nonzero(inl)[0][cheir]] = True
    return RelativePose(R, t, full)


def points_at_infinity(R: np.ndarray, K1: np.ndarray, K2: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Where points of image 1 at infinite depth land in image 2: pi(K2 R K1^-1 p1)."""
    x = normalise(p1, K1) @ R.T @ K2.T
    return x[:, :2] / x[:, 2:3]


def pure_translation(p1: np.ndarray, p2: np.ndarray, intr1: Intrinsics, intr2: Intrinsics,
                     iterations: int = 3, R: np.ndarray | None = None) -> np.ndarray | None:
    """The unit translation t of cam2_from_cam1 = (R, t) that best fits p1 <-> p2 (N, 2) for a known
    rotation R (default: none), or None.

    With R known, x2^T [t]x R x1 = 0 is linear in t: t . (R x1 x x2) = 0. The algebraic least-squares
    t (the smallest right singular vector), reweighted by the Sampson denominators, starts a
    Levenberg-Marquardt minimisation of the Sampson error. The sign is fixed by cheirality.
    """
    if len(p1) < 3:
        return None
    R = np.eye(3) if R is None else np.asarray(R, float)
    x1, x2 = normalise(p1, intr1.K), normalise(p2, intr2.K)
    x1r = x1 @ R.T  # the rotation applied, so that (I, t) remains between x1r and x2
    A = np.cross(x1r, x2)
    w = np.ones(len(p1))
    t = None
    for _ in range(iterations):
        _, _, vt = np.linalg.svd(A * w[:, None], full_matrices=False)
        t = vt[-1]
        E = skew(t)
        Ex1, Etx2 = x1r @ E.T, x2 @ E
        w = 1.0 / np.sqrt(np.maximum(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2, 1e-300))
    if t is None or not np.all(np.isfinite(t)):
        return None
    # Then the Sampson error itself, minimised over t (scipy's Levenberg-Marquardt; the scale of t is free).
    from scipy.optimize import least_squares

    def residuals(v: np.ndarray) -> np.ndarray:
        E = skew(v / np.linalg.norm(v))
        Ex1, Etx2 = x1r @ E.T, x2 @ E
        den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
        return np.einsum("ij,ij->i", x2, Ex1) / np.sqrt(np.maximum(den, 1e-300))

    fit = least_squares(residuals, t, method="lm")
    if fit.success and np.all(np.isfinite(fit.x)) and np.linalg.norm(fit.x) > 0:
        t = fit.x / np.linalg.norm(fit.x)
    return t if cheirality_mask(R, t, x1, x2).sum() >= cheirality_mask(R, -t, x1, x2).sum() else -t


def relative_pose_with_inliers(R: np.ndarray, t: np.ndarray, p1: np.ndarray, p2: np.ndarray, intr: Intrinsics,
                               threshold_px: float) -> RelativePose:
    """cam2_from_cam1 = (R, t) with the points it explains as inliers: Sampson distance below ``threshold_px`` and in
    front of both cameras. t is made unit length."""
    R = np.asarray(R, float)
    t = np.asarray(t, float) / max(float(np.linalg.norm(t)), 1e-300)
    K = intr.K
    keep = sampson_distance(fundamental_from_essential(essential_from_pose(R, t), K, K), p1, p2) < threshold_px
    keep &= cheirality_mask(R, t, normalise(p1, K), normalise(p2, K))
    return RelativePose(R, t, keep)


def relative_pose_given_rotation(R: np.ndarray, p1: np.ndarray, p2: np.ndarray, intr: Intrinsics,
                                 threshold_px: float) -> RelativePose | None:
    """cam2_from_cam1 with a known rotation R and the translation fitted for it (``pure_translation``), with the
    points it explains as inliers (``relative_pose_with_inliers``)."""
    t = pure_translation(p1, p2, intr, intr, R=R)
    return None if t is None else relative_pose_with_inliers(R, t, p1, p2, intr, threshold_px)


def prefer_no_rotation(rel: RelativePose, p1: np.ndarray, p2: np.ndarray, intr: Intrinsics, threshold_px: float,
                       significance: float = 0.01) -> RelativePose:
    """``rel``, or the pure translation (R = I) when the rotation ``rel`` implies is not significant.

    Over a small baseline and a narrow field of view, a small rotation and a sideways translation move
    the image almost alike, so an essential matrix can trade one for the other. Here the rotation is
    kept only when it explains the inliers significantly better than no rotation: the drop in summed
    squared Sampson error, in units of the full model's residual variance, against the chi-square
    quantile with 3 degrees of freedom (the rotation's) at ``significance``.
    """
    from scipy.stats import chi2

    inl = rel.inliers
    n = int(inl.sum())
    if n < 8:
        return rel
    a, b = p1[inl], p2[inl]
    t0 = pure_translation(a, b, intr, intr)
    if t0 is None:
        return rel
    K, I = intr.K, np.eye(3)
    r_full = sampson_distance(fundamental_from_essential(rel.E, K, K), a, b)
    F0 = fundamental_from_essential(essential_from_pose(I, t0), K, K)
    r_pure = sampson_distance(F0, a, b)
    s2 = max(float(np.sum(r_full**2)) / (n - 5), 1e-12)
    if (float(np.sum(r_pure**2)) - float(np.sum(r_full**2))) / s2 > chi2.ppf(1.0 - significance, 3):
        return rel
    return relative_pose_with_inliers(I, t0, p1, p2, intr, threshold_px)
