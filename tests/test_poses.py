import numpy as np
import pytest

from verf.errors import InvalidPoseError
from verf.poses import (
    axis_angle, check_pose, invert, llff_to_opencv, look_at, make_pose, nearest_rotation, opencv_to_llff,
    opencv_to_opengl, opengl_to_opencv, project, rotation_angle_deg,
)


def random_pose(rng):
    R = nearest_rotation(rng.normal(size=(3, 3)))
    if np.linalg.det(R) < 0:
        R[:, 0] *= -1
    return make_pose(R, rng.normal(size=3))


def test_llff_and_opengl_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = random_pose(rng)
        np.testing.assert_allclose(llff_to_opencv(opencv_to_llff(T)), T, atol=1e-12)
        np.testing.assert_allclose(opengl_to_opencv(opencv_to_opengl(T)), T, atol=1e-12)
        check_pose(llff_to_opencv(opencv_to_llff(T)))


def test_conventions_mean_what_they_say():
    # An OpenGL camera at the origin looking down -z, y up. A point at (1, 2, -5) in front of it,
    # right and up, must project right of and above the principal point in the OpenCV frame.
    T = opengl_to_opencv(np.eye(4))
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    uv, z = project(K, T, np.array([[1.0, 2.0, -5.0]]))
    assert z[0] == pytest.approx(5.0)
    assert uv[0, 0] > 50 and uv[0, 1] < 40
    # LLFF columns [down, right, back]: identity LLFF rotation looks along -z with x = down.
    T = llff_to_opencv(np.eye(4)[:3])
    uv, z = project(K, T, np.array([[1.0, 2.0, -5.0]]))  # x world = down, y world = right
    assert z[0] == pytest.approx(5.0)
    assert uv[0, 0] > 50 and uv[0, 1] > 40


def test_look_at_points_the_optical_axis():
    T = look_at([1.0, 2.0, 3.0], [4.0, 2.0, 3.0])
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0  # image down is world down
    check_pose(T)


def test_invert_and_angles():
    rng = np.random.default_rng(1)
    T = random_pose(rng)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    assert rotation_angle_deg(axis_angle(rng.normal(size=3), np.radians(0.7))) == pytest.approx(0.7, abs=1e-9)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "not a rotation"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "det"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1.0, 1.0]]), "bottom row"),
        ("not a pose", "4x4"),
    ],
)
def test_check_pose_rejects(bad, match):
    with pytest.raises(InvalidPoseError, match=match):
        check_pose(bad)
