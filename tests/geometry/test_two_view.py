import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.geometry import (
    EssentialConfig, PnPConfig, cheirality_mask, essential_from_pose, estimate_relative_pose,
    fundamental_from_essential, normalise, points_at_infinity, pose_from_essential, project_onto_epipolar_lines,
    sampson_distance, solve_pnp, triangulate_rendered_pair,
)
from verf.poses import axis_angle

CAM = Intrinsics(400.0, 410.0, 250.3, 190.1, 504, 378)
K = CAM.K


def project(X, R=np.eye(3), t=np.zeros(3)):
    Xc = X @ R.T + t
    return (Xc[:, :2] / Xc[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def scene(rng, n=300):
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)])


def relative(rng, angle_deg=0.5, baseline=0.1):
    R = axis_angle(rng.normal(size=3), np.radians(angle_deg))
    c = rng.normal(size=3)
    c = baseline * c / np.linalg.norm(c)  # camera 2 centre in camera 1
    return R, -R @ c, c


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_relative_pose_direction_with_noise_and_outliers(backend):
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(10):
        X = scene(rng)
        R, t, c = relative(rng)
        p1, p2 = project(X), project(X, R, t)
        p2 = p2 + rng.normal(0, 0.3, p2.shape)
        out = rng.random(len(p2)) < 0.25
        p2[out] += rng.uniform(-30, 30, (out.sum(), 2))
        rel = estimate_relative_pose(p1, p2, CAM, CAM, EssentialConfig(backend=backend))
        assert rel is not None
        d = rel.centre2_in_cam1
        errs.append(np.degrees(np.arccos(np.clip(d @ c / np.linalg.norm(c), -1, 1))))
        # Most outliers rejected, most inliers kept.
        assert rel.inliers[~out].mean() > 0.9 and rel.inliers[out].mean() < 0.1
    assert np.median(errs) < 6.0  # baseline 0.1 at 3-8 m with 0.3 px noise: a few degrees is the noise floor


def test_cheirality_picks_the_right_decomposition():
    rng = np.random.default_rng(4)
    X = scene(rng)
    R, t, c = relative(rng, 2.0, 0.3)
    x1, x2 = normalise(project(X), K), normalise(project(X, R, t), K)
    R_hat, t_hat, mask = pose_from_essential(essential_from_pose(R, t), x1, x2)
    np.testing.assert_allclose(R_hat, R, atol=1e-8)
    np.testing.assert_allclose(t_hat, t / np.linalg.norm(t), atol=1e-8)
    assert mask.all()
    assert not cheirality_mask(R, -t, x1, x2).any()  # the flipped sign puts points behind


def test_sampson_epipolar_projection_and_infinity():
    rng = np.random.default_rng(5)
    X = scene(rng, 50)
    R, t, _ = relative(rng, 1.0, 0.2)
    p1, p2 = project(X), project(X, R, t)
    F = fundamental_from_essential(essential_from_pose(R, t), K, K)
    assert sampson_distance(F, p1, p2).max() < 1e-6
    noisy = p2 + rng.normal(0, 2.0, p2.shape)
    on_line = project_onto_epipolar_lines(F, p1, noisy)
    assert sampson_distance(F, p1, on_line).max() < 1e-6
    # The projection is orthogonal: it moves a point no farther than any point of the line, e.g. the true one.
    assert np.all(np.linalg.norm(on_line - noisy, axis=1) <= np.linalg.norm(p2 - noisy, axis=1) + 1e-9)
    # Points at infinity: a very distant point moves only by the rotation.
    far = np.array([[0.3, -0.2, 1e9]])
    np.testing.assert_allclose(points_at_infinity(R, K, K, project(far)), project(far, R, t), atol=1e-4)


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_triangulate_then_pnp_recovers_the_pose(backend):
    rng = np.random.default_rng(6)
    X = scene(rng)
    b = 0.1
    p1, pr = project(X), project(X, np.eye(3), np.array([-b, 0, 0]))
    X_hat, valid = triangulate_rendered_pair(p1, pr, K, np.eye(3), np.array([-b, 0, 0]))
    assert valid.all()
    np.testing.assert_allclose(X_hat, X, rtol=1e-8)
    R, t, c = relative(rng, 0.8, 0.12)
    pg = project(X, R, t) + rng.normal(0, 0.3, (len(X), 2))
    sol = solve_pnp(X_hat, pg, CAM, PnPConfig(backend=backend))
    assert sol is not None
    c_hat = -sol.R.T @ sol.t
    assert np.linalg.norm(c_hat - c) / np.linalg.norm(c) < 0.05


def test_too_few_points_is_none_not_an_exception():
    p = np.zeros((3, 2))
    assert estimate_relative_pose(p, p, CAM, CAM) is None
    assert solve_pnp(np.zeros((3, 3)), p, CAM) is None
    # Degenerate: every point identical.
    same = np.tile([[100.0, 100.0]], (40, 1))
    for backend in ("poselib", "opencv"):
        rel = estimate_relative_pose(same, same, CAM, CAM, EssentialConfig(backend=backend))
        assert rel is None or np.all(np.isfinite(rel.R))


def _synthetic_pair(rotation_deg: float, noise_px: float, seed: int = 0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(3, 8, 400)]
    R = Rotation.from_rotvec([0.0, np.radians(rotation_deg), 0.0]).as_matrix()
    t = np.array([0.05, 0.01, 0.02])

    def project(R_, t_):
        Y = X @ R_.T + t_
        return Y[:, :2] / Y[:, 2:3] * [CAM.fx, CAM.fy] + [CAM.cx, CAM.cy]

    return project(np.eye(3), np.zeros(3)), project(R, t) + rng.normal(0, noise_px, (len(X), 2)), t / np.linalg.norm(t)


def test_pure_translation_recovers_the_direction_and_its_sign():
    from verf.geometry import pure_translation

    p1, p2, t = _synthetic_pair(0.0, 0.05)
    est = pure_translation(p1, p2, CAM, CAM)
    assert np.degrees(np.arccos(np.clip(est @ t, -1, 1))) < 0.5  # the sign too: a flipped t is 180 deg off


def test_translation_given_a_known_rotation():
    from verf.geometry import pure_translation
    from verf.poses import rotation_angle_deg

    p1, p2, t = _synthetic_pair(0.5, 0.05)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.0, np.radians(0.5), 0.0]).as_matrix()  # _synthetic_pair's rotation
    est = pure_translation(p1, p2, CAM, CAM, R=R)
    assert np.degrees(np.arccos(np.clip(est @ t, -1, 1))) < 0.5
    # ignoring the 0.5 deg rotation, the best pure translation is far off: the rotation is used
    assert rotation_angle_deg(R) > 0.4
    assert np.degrees(np.arccos(np.clip(pure_translation(p1, p2, CAM, CAM) @ t, -1, 1))) > 2.0


def test_prefer_no_rotation_drops_an_insignificant_rotation_and_keeps_a_real_one():
    from verf.geometry import EssentialConfig, estimate_relative_pose, prefer_no_rotation

    p1, p2, _ = _synthetic_pair(0.0, 0.3)
    rel = estimate_relative_pose(p1, p2, CAM, CAM, EssentialConfig())
    assert not np.allclose(rel.R, np.eye(3))  # noise alone gives the 5-point solution some rotation
    assert np.allclose(prefer_no_rotation(rel, p1, p2, CAM, 1.0).R, np.eye(3))
    p1, p2, _ = _synthetic_pair(0.5, 0.3)
    rel = estimate_relative_pose(p1, p2, CAM, CAM, EssentialConfig())
    kept = prefer_no_rotation(rel, p1, p2, CAM, 1.0)
    assert np.allclose(kept.R, rel.R) and not np.allclose(kept.R, np.eye(3))


def test_poselib_options_are_checked_at_construction():
    from verf.errors import InvalidInputError
    from verf.geometry import EssentialConfig, PnPConfig

    for bad in ({"max_iter": 3}, {"max_iterations": "many"}):
        with pytest.raises(InvalidInputError):
            EssentialConfig(ransac=bad)
    with pytest.raises(InvalidInputError, match="loss_type"):
        PnPConfig(bundle={"loss_type": "BOGUS"})  # poselib itself would silently fall back to its default
    assert EssentialConfig(bundle={"loss_type": "HUBER", "loss_scale": 0.5}).bundle["loss_type"] == "HUBER"
