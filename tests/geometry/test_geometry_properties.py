"""Property tests of verf.geometry: exact synthetic two-view and absolute-pose data, drawn by hypothesis.

Every property holds for any rigid motion and any points in front of both cameras, so a
sign, transpose or frame bug breaks it for almost every draw. hypothesis draws the motion's
parameters and a seed for the points; the data are exact, so tolerances are numerical.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from verf.camera import Intrinsics
from verf.geometry import (
    EssentialConfig, PnPConfig, RelativePose, cheirality_mask, essential_from_pose, estimate_relative_pose,
    fundamental_from_essential, normalise, points_at_infinity, pose_from_essential, project_onto_epipolar_lines,
    sampson_distance, solve_pnp, triangulate_depths, triangulate_rendered_pair,
)
from verf.poses import axis_angle

# A principal point off centre and fx != fy, so that a swapped or dropped intrinsic shows.
CAM = Intrinsics(fx=300.0, fy=320.0, cx=130.7, cy=97.2, width=260, height=200)
K = CAM.K

PROPS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

seeds = st.integers(0, 2**32 - 1)
angles_deg = st.floats(0.0, 20.0)
baselines = st.floats(0.05, 1.0)


def unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def two_view(seed: int, angle_deg: float, baseline: float, n: int = 60):
    """cam2_from_cam1 (R, t), camera 2's centre c in camera 1, and points X1 (camera 1) in front of both cameras."""
    rng = np.random.default_rng(seed)
    R = axis_angle(unit(rng), np.radians(angle_deg))
    c = baseline * unit(rng)
    t = -R @ c
    X = np.column_stack([rng.uniform(-1.5, 1.5, 4 * n), rng.uniform(-1.2, 1.2, 4 * n), rng.uniform(2.0, 10.0, 4 * n)])
    X2 = X @ R.T + t
    X = X[X2[:, 2] > 0.5][:n]
    assert len(X) >= 20  # baseline <= 1 and depth >= 2: most points stay in front of camera 2
    return R, t, c, X


def pixels(X_cam: np.ndarray) -> np.ndarray:
    return X_cam[:, :2] / X_cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


@PROPS
@given(seeds, angles_deg, baselines)
def test_essential_from_pose_satisfies_the_epipolar_constraint(seed, angle, baseline):
    R, t, c, X = two_view(seed, angle, baseline)
    X2 = X @ R.T + t
    x1, x2 = X / X[:, 2:3], X2 / X2[:, 2:3]
    E = essential_from_pose(R, t / np.linalg.norm(t))
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", x2, E, x1), 0.0, atol=1e-12)
    # The same in pixels through F, and the Sampson distance of exact correspondences is zero.
    p1, p2 = pixels(X), pixels(X2)
    F = fundamental_from_essential(E, K, K)
    assert np.max(sampson_distance(F, p1, p2)) < 1e-8
    # normalise() undoes the intrinsics.
    np.testing.assert_allclose(normalise(p1, K), x1, atol=1e-12)
    # A correspondence moved off its epipolar line by d pixels has a Sampson distance in (0, d].
    rng = np.random.default_rng(seed + 1)
    lines = np.column_stack([p1, np.ones(len(p1))]) @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    d = rng.uniform(0.5, 5.0, len(p1))
    q2 = p2 + d[:, None] * normal
    s = sampson_distance(F, p1, q2)
    assert np.all(s > 0.05 * d) and np.all(s <= d * (1 + 1e-6))
    # It is symmetric in the two images (F^T maps image 2 to lines in image 1), and strictly below d: the
    # first-order error is shared between both images, unlike the distance to the epipolar line in image 2.
    np.testing.assert_allclose(sampson_distance(F.T, q2, p1), s, rtol=1e-9)
    assert np.all(s < d * (1 - 1e-6))


@PROPS
@given(seeds, angles_deg, baselines)
def test_cheirality_sign(seed, angle, baseline):
    R, t, c, X = two_view(seed, angle, baseline)
    x1, x2 = normalise(pixels(X), K), normalise(pixels(X @ R.T + t), K)
    assert cheirality_mask(R, t, x1, x2).all()
    # The mirrored translation puts the same rays' intersections behind the cameras.
    assert cheirality_mask(R, -t, x1, x2).mean() < 0.05
    # Of E's four decompositions the vote picks the true one; RelativePose's direction is camera 2's centre.
    R_hat, t_hat, mask = pose_from_essential(essential_from_pose(R, t), x1, x2)
    np.testing.assert_allclose(R_hat, R, atol=1e-7)
    np.testing.assert_allclose(t_hat, t / np.linalg.norm(t), atol=1e-7)
    assert mask.all()
    np.testing.assert_allclose(RelativePose(R, t / np.linalg.norm(t), mask).centre2_in_cam1, c / baseline, atol=1e-9)


@PROPS
@given(seeds, angles_deg, st.floats(0.2, 1.0), st.sampled_from(["poselib", "opencv"]))
def test_estimated_relative_pose_on_exact_data_points_to_the_true_centre(seed, angle, baseline, backend):
    R, t, c, X = two_view(seed, angle, baseline, n=80)
    rel = estimate_relative_pose(pixels(X), pixels(X @ R.T + t), CAM, CAM, EssentialConfig(backend=backend))
    assert rel is not None
    assert rel.inliers.mean() > 0.95
    assert np.degrees(np.arccos(np.clip(rel.centre2_in_cam1 @ (c / baseline), -1, 1))) < 1.0
    np.testing.assert_allclose(rel.R, R, atol=1e-3)


@PROPS
@given(seeds, angles_deg, baselines, st.floats(0.5, 20.0))
def test_projection_onto_epipolar_lines_lands_on_the_line_and_is_idempotent(seed, angle, baseline, noise_px):
    R, t, c, X = two_view(seed, angle, baseline)
    p1, p2 = pixels(X), pixels(X @ R.T + t)
    F = fundamental_from_essential(essential_from_pose(R, t / np.linalg.norm(t)), K, K)
    rng = np.random.default_rng(seed + 2)
    q2 = p2 + rng.normal(0.0, noise_px, p2.shape)
    proj = project_onto_epipolar_lines(F, p1, q2)
    lines = np.column_stack([p1, np.ones(len(p1))]) @ F.T
    dist = np.abs(np.einsum("ij,ij->i", np.column_stack([proj, np.ones(len(proj))]), lines)) / np.linalg.norm(lines[:, :2], axis=1)
    assert np.max(dist) < 1e-6
    np.testing.assert_allclose(project_onto_epipolar_lines(F, p1, proj), proj, atol=1e-6)
    # The closest point: the correction is along the line's normal, and exact points do not move.
    along = np.stack([-lines[:, 1], lines[:, 0]], axis=1) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("ij,ij->i", q2 - proj, along), 0.0, atol=1e-6)
    np.testing.assert_allclose(project_onto_epipolar_lines(F, p1, p2), p2, atol=1e-6)


@PROPS
@given(seeds, angles_deg, baselines)
def test_triangulation_of_exact_projections_recovers_the_points(seed, angle, baseline):
    R, t, c, X = two_view(seed, angle, baseline)
    X2 = X @ R.T + t
    p1, p2 = pixels(X), pixels(X2)
    l1, l2 = triangulate_depths(R, t, normalise(p1, K), normalise(p2, K))
    np.testing.assert_allclose(l1, X[:, 2], rtol=1e-6)
    np.testing.assert_allclose(l2, X2[:, 2], rtol=1e-6)
    X_hat, valid = triangulate_rendered_pair(p1, p2, K, R, t, max_reproj_px=0.01)
    assert valid.all()
    np.testing.assert_allclose(X_hat, X, rtol=1e-6, atol=1e-9)
    # Points behind camera 1 are not valid.
    _, valid_behind = triangulate_rendered_pair(p1, p2, K, R, -t, max_reproj_px=1.0)
    assert valid_behind.mean() < 0.05


@PROPS
@given(seeds, angles_deg, baselines)
def test_points_at_infinity(seed, angle, baseline):
    R, t, c, X = two_view(seed, angle, baseline)
    p1 = pixels(X)
    far = X * 1e7  # the same rays, pushed to (numerically) infinite depth
    np.testing.assert_allclose(points_at_infinity(R, K, K, p1), pixels(far @ R.T + t), atol=1e-4)
    np.testing.assert_allclose(points_at_infinity(np.eye(3), K, K, p1), p1, atol=1e-9)


@PROPS
@given(seeds, st.floats(0.0, 30.0), st.floats(0.0, 2.0), st.sampled_from(["poselib", "opencv"]))
def test_pnp_on_exact_data_recovers_the_pose(seed, angle, distance, backend):
    rng = np.random.default_rng(seed)
    R = axis_angle(unit(rng), np.radians(angle))
    t = distance * unit(rng)
    X = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(3, 10, 400)])
    Xc = X @ R.T + t
    X = X[Xc[:, 2] > 0.5][:100]
    p = pixels(X @ R.T + t)
    sol = solve_pnp(X, p, CAM, PnPConfig(backend=backend))
    assert sol is not None and sol.inliers.all()
    np.testing.assert_allclose(sol.R, R, atol=1e-6)
    np.testing.assert_allclose(sol.t, t, atol=1e-5)
