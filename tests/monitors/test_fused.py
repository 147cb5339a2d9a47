"""verf-fused: one calibrated probability from VERF-Light and VERF-PnP, with a conformal operating point."""

import json
from types import SimpleNamespace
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
    # built-in scenes and their bad maps only: never a photo dataset
    from verf.evaluation.bad_maps import BAD_MAPS
    from verf.scenes import SCENES

    built_in = set(SCENES) | {f"{scene}-{bad}" for scene in SCENES for bad in BAD_MAPS}
    assert set(cal.fitted_on) <= built_in, set(cal.fitted_on) - built_in
    assert set(cal.fitted_on) & {f"room-{bad}" for bad in BAD_MAPS}, cal.fitted_on  # over map quality (issue 19)
    assert 0.0 < cal.conformal_threshold <= 1.0 and cal.alpha == 0.01


def test_fusion_is_monotone_in_each_monitors_confidence():
    fused = VerfFused()
    lo = fused.combine(_verdict("verf-light", 0.1), _verdict("verf-pnp", 0.1, offset=1.5 * EPS))
    hi = fused.combine(_verdict("verf-light", 0.95), _verdict("verf-pnp", 0.99, offset=0.2 * EPS))
    assert hi.accepted and not lo.accepted and hi.confidence > 0.9 > 0.1 > lo.confidence
    mid = fused.combine(_verdict("verf-light", 0.95), _verdict("verf-pnp", 0.1, offset=1.5 * EPS))
    assert lo.confidence < mid.confidence < hi.confidence


def test_it_never_accepts_what_neither_monitor_accepted():
    """The frame of bad_maps (room-mesh-degraded, seed 0, test 32): VERF-Light verified and rejected (0.005), VERF-PnP
    could not verify, and the estimated rotation of 2.5 deg gave the shipped model a fused score of 0.87."""
    fused = VerfFused()
    light = Verdict("verf-light", 0.005, False, EPS, verified=True, rotation_error_deg=2.47)
    pnp = Verdict("verf-pnp", 0.0, False, EPS, verified=False, reason="cannot verify: PnP RANSAC found no pose")
    v = fused.combine(light, pnp)
    assert v.confidence > 0.5 and not v.accepted and v.extras["neither_monitor_accepted"]
    both = fused.combine(_verdict("verf-light", 0.95), _verdict("verf-pnp", 0.99, offset=0.2 * EPS))
    assert both.accepted and "neither_monitor_accepted" not in both.extras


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


def test_fused_times_count_the_shared_observation_once():
    """verf-fused does both monitors' work on one observation: the observation's time is counted once."""

    from verf.monitors.base import StageTimes

    light, pnp = _verdict("verf-light", 0.9), _verdict("verf-pnp", 0.8, offset=0.2 * EPS)
    light.times = StageTimes(render=0.3, flow=0.05, geometry=0.01, total=0.37)
    pnp.times = StageTimes(render=0.25, flow=0.04, geometry=0.02, total=0.32)
    shared = SimpleNamespace(times=StageTimes(render=0.2, flow=0.03, geometry=0.005, total=0.24), shared={})
    t = VerfFused().combine(light, pnp, shared=shared).times
    assert (t.render, t.flow, t.geometry, t.total) == pytest.approx((0.35, 0.06, 0.025, 0.45))
    reused = SimpleNamespace(times=StageTimes(render=0.05, flow=0.01, geometry=0.005, total=0.07), uses=2)
    shared.shared = {("map-depth-pose", ""): reused}  # and the stereo pose both used, once
    t = VerfFused().combine(light, pnp, shared=shared).times
    assert (t.render, t.flow, t.geometry, t.total) == pytest.approx((0.30, 0.05, 0.02, 0.38))
    shared.shared = {("essential", ""): SimpleNamespace(times=reused.times, uses=1)}  # only one monitor used it
    t = VerfFused().combine(light, pnp, shared=shared).times
    assert t.total == pytest.approx(0.45)  # counted once already: nothing to take off
    alone = VerfFused().combine(light, pnp).times  # nothing shared: both monitors' times
    assert alone.total == pytest.approx(0.69)


def test_fused_check_shares_one_observation(tiny_scene):
    """VerfFused.check renders the estimate and the stereo pair once for both monitors: three renders (estimate,
    stereo partner, VERF-Light's test image), not five."""
    scene = tiny_scene

    class Counting:
        renders = 0

        def render(self, intrinsics, world_from_cam):
            Counting.renders += 1
            return scene.map.render(intrinsics, world_from_cam)

    T = scene.views[0].copy()
    T_est = T.copy()
    T_est[:3, 3] += [0.3 * scene.epsilon, 0.0, 0.0]
    v = VerfFused().check(scene.sensor_image(T, np.random.default_rng(0)), T_est, scene.intrinsics, scene.epsilon,
                          Counting())
    assert v.verified and Counting.renders == 3, Counting.renders


def test_shared_work_is_done_once_and_charged_to_every_monitor():
    """shared_work computes a per-frame piece once; the first caller's clock ran while it did, a later caller is
    charged the same stage times as if it had done the work, and a caller that asks twice is charged once."""
    import time

    from verf.monitors.base import Stopwatch
    from verf.monitors.common import shared_work

    obs = SimpleNamespace(shared={})
    calls = []

    def compute(sw):
        calls.append(1)
        with sw.stage("geometry"):
            time.sleep(0.02)
        return "pose"

    first, second = Stopwatch(), Stopwatch()
    assert shared_work(obs, ("k",), compute, first) == "pose"
    assert shared_work(obs, ("k",), compute, second) == "pose"
    assert shared_work(obs, ("k",), compute, second) == "pose"  # asking again is not charged again
    assert len(calls) == 1
    assert obs.shared[("k",)].uses == 2
    a, b = first.finish(), second.finish()
    assert a.geometry == pytest.approx(b.geometry) and a.geometry >= 0.02
    assert b.total >= 0.02 and a.total >= 0.02  # the second was charged the elapsed time too
    assert shared_work(obs, ("other",), compute, Stopwatch()) == "pose" and len(calls) == 2
