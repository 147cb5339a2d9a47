"""End to end: each monitor on the protocol's tests on the built-in ``tiny`` scene.

The tests are drawn as the protocol draws them (docs/protocol.md): 120 of them, a view at random,
the low or the high error regime, a direction uniform on the sphere; the sensor image is a photo
of the scene's world (unmodelled clutter, a sharper texture, exposure, noise, JPEG), the map is
the scene's softened map. "Cannot verify" counts as a reject, as in the protocol's table.

The thresholds below come from measuring the unmodified monitors on these very tests and on
280 more (seed 11, 400 tests, 120-test chunks; see benchmarks/mutation_check.py for the bugs
they must catch):

| measured, 120 tests           | VERF-Light  | VERF-PnP    | Disparity   |
|-------------------------------|-------------|-------------|-------------|
| accuracy (these tests; range) | 0.94 (0.94-0.97) | 0.94 (0.94-0.975) | 0.85 (0.85-0.93) |
| mean conf., error < 0.5 eps   | 0.93 (0.90-0.95) | 1.00        | 0.82        |
| mean conf., error > 2 eps     | 0.006 (<0.013) | 0.000     | 0.05        |
| Brier                         | 0.048 (0.039-0.048) | 0.036 (0.017-0.036) | 0.098 (0.077-0.098) |
| direction error, median / share < 20 deg (error > 0.5 eps) | 4.2 deg / 0.97 | 2.5 deg / 1.00 | - |
| PnP |offset - true offset| / eps, median / p90 | - | 0.09 / 0.20 | - |
| PnP corrected / original position error, median (error > 0.5 eps) | - | 0.07 | - |

A second, smaller draw uses the protocol's rotation variant (60 tests, seed 12, up to 1 deg of rotation
error; VERF-Light and VERF-PnP): measured accuracy 0.95 / 1.00 (0.93-0.95 / 0.95-0.98 on seeds 13, 14),
mean confidence above 2 eps 0.004 / 0.000 (< 0.016), direction error median 3.4 / 2.6 deg.

A bug that inverts a confidence, flips the direction's sign, renders the test image at the
wrong distance or compares to the wrong epsilon moves at least one of these far past its bound.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from verf import DisparityCheck, VerfLight, VerfPnP
from verf.evaluation.protocol import generate_tests

N_TESTS = 120
SEED = 11
CUTOFF = 0.5  # the protocol's decision rule: accept when confidence >= 0.5

MIN_ACCURACY = {"verf-light": 0.88, "verf-pnp": 0.88, "disparity": 0.78}
MAX_BRIER = {"verf-light": 0.09, "verf-pnp": 0.07, "disparity": 0.15}
# Mean confidence on clear cases: error < 0.5 epsilon (should accept) and > 2 epsilon (should reject).
MIN_CONF_CLEAR_IN = {"verf-light": 0.80, "verf-pnp": 0.97, "disparity": 0.70}
MAX_CONF_CLEAR_OUT = {"verf-light": 0.05, "verf-pnp": 0.02, "disparity": 0.12}
MIN_COVERAGE = 0.85  # share of tests verified; room for a few honest "cannot verify" answers
ROTATION = dict(n_tests=60, seed=12, min_accuracy=0.85, max_conf_clear_out=0.08)


@pytest.fixture(scope="module")
def runs(tiny_scene):
    """Every monitor on every test: a list of (test, {method: verdict})."""
    scene = tiny_scene
    monitors = {m.name: m for m in (VerfLight(), VerfPnP(), DisparityCheck())}
    tests = generate_tests(scene.views, scene.epsilon, N_TESTS, seed=SEED)
    out = []
    for t in tests:
        image = scene.sensor_image(t.world_from_gt, np.random.default_rng([SEED, t.index]))
        out.append((t, {name: m.check(image, t.world_from_est, scene.intrinsics, t.epsilon, scene.map)
                        for name, m in monitors.items()}))
    return out


@pytest.fixture(scope="module")
def rotation_runs(tiny_scene):
    """VERF-Light and VERF-PnP on the rotation variant: (test, {method: verdict})."""
    scene, seed = tiny_scene, ROTATION["seed"]
    monitors = {m.name: m for m in (VerfLight(), VerfPnP())}
    out = []
    for t in generate_tests(scene.views, scene.epsilon, ROTATION["n_tests"], seed=seed, rotation=True):
        image = scene.sensor_image(t.world_from_gt, np.random.default_rng([seed, t.index]))
        out.append((t, {name: m.check(image, t.world_from_est, scene.intrinsics, t.epsilon, scene.map)
                        for name, m in monitors.items()}))
    return out


def true_offset(test) -> np.ndarray:
    """From the estimate's centre to the true centre, world frame."""
    return test.world_from_gt[:3, 3] - test.world_from_est[:3, 3]


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(float(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


METHODS = ["verf-light", "verf-pnp", "disparity"]


def test_the_draw_covers_both_regimes(runs):
    errors = np.array([t.position_error / t.epsilon for t, _ in runs])
    assert 35 <= np.sum(errors < 1.0) <= 65  # about 5/12 positives
    assert np.sum(errors < 0.5) >= 15 and np.sum(errors > 2.0) >= 30


@pytest.mark.parametrize("method", METHODS)
def test_verdicts_are_finite_and_follow_the_cutoff(runs, method):
    for t, vs in runs:
        v = vs[method]
        assert math.isfinite(v.confidence) and 0.0 <= v.confidence <= 1.0
        if v.verified:
            assert v.accepted == (v.confidence >= CUTOFF), (t.index, v.confidence, v.accepted)
        else:
            assert not v.accepted and v.confidence == 0.0 and v.reason


@pytest.mark.parametrize("method", METHODS)
def test_accuracy_on_the_protocol(runs, method):
    labels = np.array([t.label for t, _ in runs])
    decided = np.array([vs[method].verified and vs[method].accepted for _, vs in runs])
    coverage = np.mean([vs[method].verified for _, vs in runs])
    accuracy = np.mean(decided == labels)
    assert coverage >= MIN_COVERAGE, coverage
    assert accuracy >= MIN_ACCURACY[method], (accuracy, coverage)


@pytest.mark.parametrize("method", METHODS)
def test_confidence_is_calibrated_on_clear_cases(runs, method):
    err = np.array([t.position_error / t.epsilon for t, _ in runs])
    q = np.array([vs[method].confidence for _, vs in runs])
    labels = np.array([t.label for t, _ in runs], float)
    assert q[err < 0.5].mean() >= MIN_CONF_CLEAR_IN[method], q[err < 0.5]
    assert q[err > 2.0].mean() <= MAX_CONF_CLEAR_OUT[method], q[err > 2.0]
    assert np.mean((q - labels) ** 2) <= MAX_BRIER[method]


@pytest.mark.parametrize("method", ["verf-light", "verf-pnp"])
def test_direction_to_the_truth(runs, method):
    """direction_world points from the estimate to the true centre (where the offset is long enough to see)."""
    errs = []
    for t, vs in runs:
        v = vs[method]
        if t.position_error > 0.5 * t.epsilon and v.verified and v.direction_world is not None:
            errs.append(angle_deg(v.direction_world, true_offset(t)))
    errs = np.array(errs)
    n_eligible = sum(t.position_error > 0.5 * t.epsilon for t, _ in runs)
    assert len(errs) >= MIN_COVERAGE * n_eligible
    assert np.median(errs) < 8.0, np.sort(errs)
    assert np.mean(errs < 20.0) >= 0.9, np.sort(errs)


def test_pnp_offset_matches_the_true_offset(runs):
    rel = []
    for t, vs in runs:
        v = vs["verf-pnp"]
        if v.verified:
            assert v.offset_world is not None and v.offset_norm == pytest.approx(np.linalg.norm(v.offset_world))
            rel.append(np.linalg.norm(np.asarray(v.offset_world) - true_offset(t)) / t.epsilon)
    rel = np.array(rel)
    assert len(rel) >= MIN_COVERAGE * len(runs)
    assert np.median(rel) < 0.2 and np.percentile(rel, 90) < 0.4, np.sort(rel)


def test_pnp_correction_moves_towards_the_truth(runs):
    before, after = [], []
    for t, vs in runs:
        v = vs["verf-pnp"]
        if v.verified and v.corrected_world_from_cam is not None and t.position_error > 0.5 * t.epsilon:
            before.append(t.position_error)
            after.append(np.linalg.norm(np.asarray(v.corrected_world_from_cam)[:3, 3] - t.world_from_gt[:3, 3]))
    ratio = np.array(after) / np.array(before)
    assert len(ratio) >= 40
    assert np.median(ratio) < 0.25, np.sort(ratio)


@pytest.mark.parametrize("method", ["verf-light", "verf-pnp"])
def test_rotation_error_in_the_estimate(rotation_runs, method):
    """Up to 1 deg of rotation error: the decision, the clear rejects and the direction still hold."""
    assert max(t.rotation_error_deg for t, _ in rotation_runs) > 0.5
    labels = np.array([t.label for t, _ in rotation_runs])
    decided = np.array([vs[method].verified and vs[method].accepted for _, vs in rotation_runs])
    assert np.mean(decided == labels) >= ROTATION["min_accuracy"]
    err = np.array([t.position_error / t.epsilon for t, _ in rotation_runs])
    q = np.array([vs[method].confidence for _, vs in rotation_runs])
    assert q[err > 2.0].mean() <= ROTATION["max_conf_clear_out"], q[err > 2.0]
    angles = [angle_deg(vs[method].direction_world, true_offset(t)) for t, vs in rotation_runs
              if t.position_error > 0.5 * t.epsilon and vs[method].verified and vs[method].direction_world is not None]
    assert len(angles) >= MIN_COVERAGE * np.sum(err > 0.5)
    assert np.median(angles) < 8.0 and np.mean(np.array(angles) < 20.0) >= 0.9, np.sort(angles)
