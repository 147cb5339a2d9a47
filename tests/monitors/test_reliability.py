"""Map reliability: the signals, the gate, and what it does to the monitors on a good and a bad map."""

import cv2
import numpy as np
import pytest

from verf.errors import InvalidInputError
from verf.evaluation.bad_maps import degraded_mesh_map
from verf.monitors import PnPMonitorConfig, VerfLight, VerfPnP, check_frame
from verf.monitors.reliability import ReliabilityConfig, assess, map_failure, map_hook_signals, patch_ncc


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.float32), (0, 0), 1.5)
    return np.clip(g, 0, 255).astype(np.uint8)


def test_patch_ncc_is_one_for_the_same_patch_and_ignores_gain_and_offset(texture):
    pts = np.array([[40.3, 50.7], [80.0, 60.0], [120.5, 30.25]])
    assert np.allclose(patch_ncc(texture, pts, texture, pts), 1.0)
    brighter = np.clip(0.6 * texture.astype(np.float32) + 60, 0, 255).astype(np.uint8)
    assert np.all(patch_ncc(texture, pts, brighter, pts) > 0.99)  # exposure and white balance do not lower it
    assert np.allclose(patch_ncc(texture, pts, 255 - texture, pts), -1.0, atol=1e-6)
    many = np.random.default_rng(2).uniform(10, 100, (200, 2))
    assert np.median(np.abs(patch_ncc(texture, many, texture, many + [12.0, 0.0]))) < 0.3  # a 12 px mismatch does


def test_patch_ncc_of_a_flat_patch_is_zero_and_it_takes_many_points(texture):
    flat = np.full_like(texture, 128)
    pts = np.random.default_rng(1).uniform(5, 110, (5000, 2))  # more points than an OpenCV map row can hold
    assert np.all(patch_ncc(texture, pts, flat, pts) == 0.0)
    assert patch_ncc(texture, pts, texture, pts).shape == (5000,)
    assert patch_ncc(texture, np.zeros((0, 2)), texture, np.zeros((0, 2))).shape == (0,)


@pytest.mark.parametrize("key,value,bound", [("ncc_median", 0.2, "min_median_ncc"), ("support", 0.05, "min_support"),
                                             ("spread", 0.1, "min_spread"), ("pnp_support", 0.1, "min_pnp_support"),
                                             ("pnp_inliers", 0.2, "min_pnp_inliers"), ("map_score", 0.1, "min_map_score")])
def test_each_bound_refuses_with_its_figure(key, value, bound):
    good = {"ncc_median": 0.9, "support": 0.9, "spread": 1.0, "pnp_support": 0.9, "pnp_inliers": 0.9, "map_score": 1.0}
    cfg = ReliabilityConfig(**{"min_pnp_support": None, "min_pnp_inliers": None, bound: 0.3})
    assert map_failure(good, cfg) is None
    why = map_failure({**good, key: value}, cfg)
    assert why.startswith("cannot verify: the map is unreliable here (")
    assert (f"{value:.2f}" in why) or (f"{100 * value:.0f} %" in why)
    assert map_failure({**good, key: value}, ReliabilityConfig(**{bound: None})) is None


def test_the_gate_off_reports_but_never_refuses():
    class Obs:
        n_features = 100
        extras = {"reliability": {"ncc_median": 0.0, "support": 0.0, "spread": 0.0}}

    signals, why = assess(Obs(), None, ReliabilityConfig(gate=False))
    assert signals["support"] == 0.0 and why is None
    assert assess(Obs(), None, ReliabilityConfig(min_support=0.1))[1] is not None


def test_config_checks_its_bounds():
    with pytest.raises(InvalidInputError):
        ReliabilityConfig(min_support=1.5)
    with pytest.raises(InvalidInputError):
        ReliabilityConfig(min_median_ncc=2.0)


def test_a_broken_or_odd_map_hook_gives_no_signal():
    class Broken:
        def reliability(self, K, T):
            raise RuntimeError("boom")

    class Odd:
        def reliability(self, K, T):
            return {"score": float("nan"), "holes": 0.25, "name": "x"}

    assert map_hook_signals(Broken(), None, np.eye(4)) == {}
    assert map_hook_signals(Odd(), None, np.eye(4)) == {"map_holes": 0.25}
    assert map_hook_signals(object(), None, np.eye(4)) == {}


def _near(scene, view, offset):
    T = scene.views[view].copy()
    T[:3, 3] += np.asarray(offset) * scene.epsilon
    return T


def test_good_map_passes_and_a_bad_map_cannot_verify(tiny_scene):
    scene = tiny_scene
    rng = np.random.default_rng(0)
    bad = degraded_mesh_map(scene, jitter=2 * scene.epsilon, blur_texels=6.0)
    refused = 0
    for view in (0, 4, 8):
        photo = scene.sensor_image(scene.views[view], rng)
        T = _near(scene, view, [0.4, 0.0, 0.3])
        for v in check_frame([VerfLight(), VerfPnP()], photo, T, scene.intrinsics, scene.epsilon, scene.map):
            assert "map is unreliable" not in (v.reason or "")
            assert set(v.extras["reliability"]) >= {"ncc_median", "support", "spread"}
        for v in check_frame([VerfLight(), VerfPnP()], photo, T, scene.intrinsics, scene.epsilon, bad):
            assert not v.accepted or "reliability" in v.extras
            refused += "map is unreliable" in (v.reason or "")
    assert refused >= 4  # of 6 verdicts on the bad map


def test_pnp_support_is_measured_on_the_map_depth_pose(tiny_scene):
    scene = tiny_scene
    photo = scene.sensor_image(scene.views[2], np.random.default_rng(3))
    v = VerfPnP(PnPMonitorConfig(reliability=ReliabilityConfig(gate=False))).check(
        photo, _near(scene, 2, [0.3, 0.1, 0.0]), scene.intrinsics, scene.epsilon, scene.map)
    rel = v.extras["reliability"]
    assert 0.0 < rel["pnp_support"] <= 1.0
    assert rel["pnp_support"] == pytest.approx(v.n_final / v.n_features)


def test_the_map_depth_pose_gives_both_pnp_signals():
    """pnp_support counts the inliers over the good features, pnp_inliers over the points placed on the map's depth:
    noisy geometry keeps the first (the points match) and lowers the second (they do not fit one pose)."""
    class Solution:
        inliers = np.array([True] * 30 + [False] * 30)

    class Depth:
        solution = Solution()
        n_valid = 60

    class Obs:
        n_features = 100
        extras = {"reliability": {"ncc_median": 0.9, "support": 0.8, "spread": 1.0}}

    signals, why = assess(Obs(), Depth(), ReliabilityConfig())
    assert signals["pnp_support"] == pytest.approx(0.30) and signals["pnp_inliers"] == pytest.approx(0.50)
    assert why is not None and "50 % of the points placed on the map's depth" in why  # 0.30 passes 0.25; 0.50 fails
    Depth.solution = None
    signals, why = assess(Obs(), Depth(), ReliabilityConfig())
    assert "pnp_inliers" not in signals and why is None  # no pose: the monitors say so in their own words


def test_the_default_bounds_are_the_ones_the_selection_chose():
    """The gate's defaults are what benchmarks/map_reliability.py choose wrote (seed 1), not figures set by hand."""
    import json
    from pathlib import Path

    chosen = json.loads((Path(__file__).parents[2] / "benchmarks" / "results" / "map_reliability.json").read_text())
    names = {"ncc": "min_median_ncc", "support": "min_support", "spread": "min_spread",
             "pnp_support": "min_pnp_support", "pnp_inliers": "min_pnp_inliers"}
    assert set(chosen["chosen_bounds"]) == set(names)
    assert {names[k]: v for k, v in chosen["chosen_bounds"].items()} == \
        {v: getattr(ReliabilityConfig(), v) for v in names.values()}
