"""verf-fused: one calibrated probability from VERF-Light and VERF-PnP, with a conformal operating point."""

import json
import math

import numpy as np
import pytest

from verf.errors import InvalidInputError
from verf.monitors import Verdict
from verf.monitors.fused import FEATURES, FusedConfig, FusionCalibration, VerfFused, features

EPS = 0.05


def _verdict(method, q, verified=True, offset=None):
    return Verdict(method, q, q >= 0.5, EPS, verified=verified, reason=None if verified else "cannot verify: x",
                   offset_norm=offset, rotation_error_deg=0.2)


def test_shipped_calibration_is_fitted_on_built_in_scenes_only():
    cal = FusionCalibration.load()
    assert len(cal.weights) == len(FEATURES) and all(math.isfinite(w) for w in cal.weights)
    assert set(cal.fitted_on) <= {"room", "room-far", "terrain", "tiny"}, cal.fitted_on  # never a photo dataset
    assert 0.0 < cal.conformal_threshold <= 1.0 and cal.alpha == 0.01


def test_fusion_is_monotone_in_each_monitors_confidence():
    fused = VerfFused()
    lo = fused.combine(_verdict("verf-light", 0.1), _verdict("verf-pnp", 0.1, offset=1.5 * EPS))
    hi = fused.combine(_verdict("verf-light", 0.95), _verdict("verf-pnp", 0.99, offset=0.2 * EPS))
    assert hi.accepted and not lo.accepted and hi.confidence > 0.9 > 0.1 > lo.confidence
    mid = fused.combine(_verdict("verf-light", 0.95), _verdict("verf-pnp", 0.1, offset=1.5 * EPS))
    assert lo.confidence < mid.confidence < hi.confidence


def test_nothing_verified_is_cannot_verify():
    v = VerfFused().combine(_verdict("verf-light", 0.0, False), _verdict("verf-pnp", 0.0, False))
    assert not v.verified and not v.accepted and "neither monitor" in v.reason


def test_conformal_operating_point_is_stricter_or_equal_at_its_threshold(tmp_path):
    cal = FusionCalibration.load()
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({**json.loads(cal.to_json()), "conformal_threshold": 0.97}))
    conformal = VerfFused(FusedConfig(operating_point="conformal", calibration=str(path)))
    light, pnp = _verdict("verf-light", 0.8), _verdict("verf-pnp", 0.8, offset=0.7 * EPS)
    p = FusionCalibration.load(path).probability(features(light, pnp))
    v = conformal.combine(light, pnp)
    assert v.accepted == (p > 0.97)
    with pytest.raises(InvalidInputError):
        VerfFused(FusedConfig(operating_point="sometimes"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"weights": [1, 2], "bias": 0, "conformal_threshold": 0.5, "alpha": 0.01}')
    with pytest.raises(InvalidInputError, match="weights"):
        FusionCalibration.load(bad)


def test_conformal_threshold_bounds_exchangeable_false_accepts():
    from verf.evaluation.fit_fusion import conformal_threshold

    rng = np.random.default_rng(0)
    misses = []
    for _ in range(200):
        cal, new = rng.uniform(size=300), rng.uniform(size=300)
        t = conformal_threshold(cal, 0.05)
        misses.append(np.mean(new > t))
    assert np.mean(misses) <= 0.05 + 0.01
    assert conformal_threshold(rng.uniform(size=10), 0.01) == 1.0  # too few to promise 1 %: accept nothing
