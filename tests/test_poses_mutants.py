"""Pose helpers pinned where benchmarks/mutation_check.py found the other tests blind: the nearest rotation of a
near-reflection, fy in project, and the sense of axis_angle."""

import numpy as np
import pytest

from verf.poses import axis_angle, nearest_rotation, project


def test_nearest_rotation_is_a_rotation_even_for_a_near_reflection():
    M = np.diag([1.0, 1.0, -1.0]) + 0.01 * np.random.default_rng(0).normal(size=(3, 3))
    R = nearest_rotation(M)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_project_uses_fx_for_u_and_fy_for_v():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]])
    uv, z = project(K, np.eye(4), np.array([[1.0, 1.0, 5.0]]))
    np.testing.assert_allclose(uv, [[70.0, 80.0]])
    assert z[0] == 5.0


def test_axis_angle_turns_counter_clockwise_about_its_axis():
    np.testing.assert_allclose(axis_angle([0.0, 0.0, 1.0], np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(axis_angle([1.0, 0.0, 0.0], np.pi / 2) @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
