"""verf-fused, pinned where benchmarks/mutation_check.py found the other tests blind: the features' units, sources and
clips, which verdict the counts come from, and the two operating points' cut-offs at their edges."""

import json

import numpy as np
import pytest

from verf.monitors import Verdict
from verf.monitors.fused import FusedConfig, FusionCalibration, VerfFused, feature_vector, features

EPS = 0.05


def _light(q=0.9, rot=0.7, n=(40, 30, 20)):
    return Verdict("verf-light", q, q >= 0.5, EPS, rotation_error_deg=rot, n_features=n[0], n_inliers=n[1],
                   n_final=n[2], direction_world=[1.0, 0.0, 0.0])


def _pnp(q=0.95, offset=0.3 * EPS, rot=0.2, n=(50, 45, 44)):
    return Verdict("verf-pnp", q, q >= 0.5, EPS, offset_norm=offset, rotation_error_deg=rot, n_features=n[0],
                   n_inliers=n[1], n_final=n[2], direction_world=[0.0, 1.0, 0.0], offset_world=[0.0, offset, 0.0])


def _calibration(tmp_path, weights=(0.0,) * 6, bias=0.0, threshold=0.5):
    path = tmp_path / "cal.json"
    cal = json.loads(FusionCalibration.load().to_json())
    path.write_text(json.dumps({**cal, "weights": list(weights), "bias": bias, "conformal_threshold": threshold}))
    return str(path)


def test_features_measure_the_offset_in_epsilon_and_take_pnps_rotation():
    x = features(_light(rot=0.7), _pnp(offset=1.5 * EPS, rot=0.2))
    assert x[4] == pytest.approx(1.5)  # epsilon, not map units
    assert x[5] == pytest.approx(0.2)  # VERF-PnP's rotation when it verified, not VERF-Light's 0.7
    light_only = features(_light(rot=0.7), Verdict("verf-pnp", 0.0, False, EPS, verified=False, reason="cannot verify"))
    assert light_only[5] == pytest.approx(0.7) and light_only[4] == 0.0


def test_offset_and_rotation_features_are_clipped_where_the_fit_stopped():
    far = feature_vector(0.1, True, 0.0, True, 25.0, 40.0)
    assert far[4] == 4.0 and far[5] == 5.0
    assert np.array_equal(far, feature_vector(0.1, True, 0.0, True, 4.0, 5.0))


def test_conformal_accepts_strictly_above_its_threshold(tmp_path):
    """With zero weights the probability is exactly 0.5: the conformal point with threshold 0.5 must refuse it (its
    bound counts the scores above the threshold), the calibrated point (p >= 0.5) accepts it."""
    cal = _calibration(tmp_path, threshold=0.5)
    light, pnp = _light(), _pnp()
    conformal = VerfFused(FusedConfig(operating_point="conformal", calibration=cal)).combine(light, pnp)
    assert conformal.confidence == 0.5 and not conformal.accepted
    calibrated = VerfFused(FusedConfig(calibration=cal)).combine(light, pnp)
    assert calibrated.confidence == 0.5 and calibrated.accepted


def test_calibrated_operating_point_cuts_at_one_half(tmp_path):
    cal = _calibration(tmp_path, bias=0.4, threshold=0.99)  # p = logistic(0.4) = 0.599
    fused = VerfFused(FusedConfig(calibration=cal))
    assert fused.cutoff == 0.5
    v = fused.combine(_light(), _pnp())
    assert 0.5 < v.confidence < 0.99 and v.accepted
    assert not VerfFused(FusedConfig(operating_point="conformal", calibration=cal)).combine(_light(), _pnp()).accepted


def test_fused_counts_come_from_pnp_when_it_verified():
    v = VerfFused().combine(_light(n=(40, 30, 20), rot=0.7), _pnp(n=(50, 45, 44), rot=0.2))
    assert (v.n_features, v.n_inliers, v.n_final) == (50, 45, 44)
    assert v.rotation_error_deg == pytest.approx(0.2) and v.direction_world == [0.0, 1.0, 0.0]
