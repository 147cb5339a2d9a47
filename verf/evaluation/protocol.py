"""Test generation of docs/protocol.md, reproducible from one seed.

A view is drawn uniformly with replacement; the low or the high error regime with
probability 1/2 (offset length uniform in [0, 1.2 eps] or [1.2 eps, 4 eps]); the
offset direction uniform on the sphere. The ``rotation`` variant also rotates the
estimate by an angle uniform in [0, 1 deg] about a uniform random axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from verf.errors import InvalidInputError
from verf.poses import axis_angle, make_pose

LOW_REGIME = (0.0, 1.2)
HIGH_REGIME = (1.2, 4.0)


@dataclass(frozen=True)
class TestCase:
    index: int
    view: int
    """Index of the sensor view in the dataset."""
    regime: str
    """'low' or 'high'."""
    world_from_gt: np.ndarray  # (4, 4)
    world_from_est: np.ndarray  # (4, 4)
    position_error: float
    """||x_est - x_gt||, scene units."""
    rotation_error_deg: float
    epsilon: float

    @property
    def label(self) -> bool:
        """Ground truth: the estimate is within epsilon."""
        return self.position_error < self.epsilon


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def generate_tests(
    views: Sequence[np.ndarray] | np.ndarray, epsilon: float, n_tests: int, seed: int, rotation: bool = False,
    view_indices: Sequence[int] | None = None, max_rotation_deg: float = 1.0,
) -> list[TestCase]:
    """The protocol's tests over ``views`` (world_from_cam of the sensor images)."""
    if n_tests < 1:
        raise InvalidInputError(f"n_tests must be >= 1, got {n_tests}")
    if not np.isfinite(epsilon) or epsilon <= 0:
        raise InvalidInputError(f"epsilon must be positive, got {epsilon}")
    pool = np.arange(len(views)) if view_indices is None else np.asarray(view_indices, dtype=int)
    if len(pool) == 0:
        raise InvalidInputError("no views to draw tests from")
    rng = np.random.default_rng(seed)
    tests = []
    for i in range(n_tests):
        view = int(pool[rng.integers(len(pool))])
        regime = "low" if rng.random() < 0.5 else "high"
        lo, hi = LOW_REGIME if regime == "low" else HIGH_REGIME
        length = rng.uniform(lo, hi) * epsilon
        direction = _unit(rng)
        T_gt = np.asarray(views[view], dtype=np.float64)
        R_err = np.eye(3)
        angle = 0.0
        if rotation:
            angle = rng.uniform(0.0, max_rotation_deg)
            R_err = axis_angle(_unit(rng), np.radians(angle))
        T_est = make_pose(T_gt[:3, :3] @ R_err, T_gt[:3, 3] + length * direction)
        tests.append(TestCase(i, view, regime, T_gt, T_est, float(length), float(angle), float(epsilon)))
    return tests
