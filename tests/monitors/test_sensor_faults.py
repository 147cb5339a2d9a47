"""A monitor that cannot be fooled: dead cameras, other places and unresolvable epsilons are never accepted."""

import json
import math

import numpy as np
import pytest

from verf import DisparityCheck, VerfLight, VerfPnP
from verf.monitors import SensorGateConfig, Verdict, check_frame
from verf.monitors.common import sensor_gate

MONITORS = [VerfLight(), VerfPnP(), DisparityCheck()]
EPS = 0.05


@pytest.fixture(scope="module")
def tiny():
    from verf.scenes import build_scene

    return build_scene("tiny")


def _far_estimate(T: np.ndarray, distance: float) -> np.ndarray:
    E = T.copy()
    E[:3, 3] += distance * np.array([0.6, 0.0, 0.8])
    return E


@pytest.mark.parametrize("value", [0.0, 1.0, 0.5, 0.02])
def test_constant_frames_are_never_accepted(tiny, value):
    """A dead, capped or saturated camera: 20 epsilon off, yet zero flow would look like 'no offset'."""
    K = tiny.intrinsics
    img = np.full((K.height, K.width, 3), value, np.float32)
    for view in (0, 5):
        verdicts = check_frame(MONITORS, img, _far_estimate(tiny.views[view], 20 * EPS), K, EPS, tiny.map)
        for v in verdicts:
            assert not v.accepted and not v.verified, (v.method, v.reason)
            assert v.confidence == 0.0
            assert v.reason.startswith("cannot verify") and "sensor image" in v.reason


def test_gate_passes_real_sensor_images_and_fails_broken_ones(tiny):
    rng = np.random.default_rng(0)
    gate = SensorGateConfig()
    for T in tiny.views:
        assert sensor_gate(tiny.sensor_image(T, rng), gate) is None
    img = tiny.sensor_image(tiny.views[0], rng)
    assert "uniform" in sensor_gate(np.full_like(img, 0.3), gate)
    assert "uniform" in sensor_gate(np.clip(img * 0.02 + rng.normal(0, 0.02, img.shape), 0, 1), gate)
    dark = np.zeros_like(img)
    dark[:12] = img[:12]  # only a bright strip at the top, the rest black
    assert "under-exposed" in sensor_gate(dark, gate)
    assert "over-exposed" in sensor_gate(np.clip(img * 3, 0, 1), gate)
    assert "noisy" in sensor_gate(np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1).astype(np.float32), gate)
    import cv2

    assert "texture" in sensor_gate(cv2.GaussianBlur(img, (0, 0), 12), gate)


def test_a_photo_of_another_place_is_never_accepted(tiny):
    rng = np.random.default_rng(1)
    K = tiny.intrinsics
    centres = tiny.views[:, :3, 3]
    for view in (0, 3, 7):
        far = int(np.argmax(np.linalg.norm(centres - centres[view], axis=1)))
        other = tiny.sensor_image(tiny.views[far], rng)
        for v in check_frame(MONITORS[:2], other, tiny.views[view], K, EPS, tiny.map):
            assert not v.accepted, (view, v.method, v.confidence, v.reason)


def test_an_unresolvable_epsilon_is_cannot_verify_not_a_guess(tiny):
    """At epsilon 1e-5 an epsilon move shifts the image by far less than the flow's noise."""
    rng = np.random.default_rng(2)
    eps = 1e-5
    K = tiny.intrinsics
    for view in (1, 4, 9):
        T = tiny.views[view]
        img = tiny.sensor_image(T, rng)
        E = _far_estimate(T, 0.5 * eps)
        light, pnp = check_frame(MONITORS[:2], img, E, K, eps, tiny.map)
        assert not light.verified and "at this epsilon" in light.reason and "px" in light.reason, light.reason
        assert not pnp.verified and "at this epsilon" in pnp.reason, pnp.reason
        assert not light.accepted and not pnp.accepted


def test_a_good_frame_is_still_verified(tiny):
    """The gate is no fix if it rejects good frames: a near estimate is verified and accepted."""
    rng = np.random.default_rng(3)
    K = tiny.intrinsics
    ok = 0
    for view in range(0, 12, 2):
        T = tiny.views[view]
        for v in check_frame(MONITORS[:2], tiny.sensor_image(T, rng), _far_estimate(T, 0.3 * EPS), K, EPS, tiny.map):
            ok += v.verified and v.accepted
    assert ok >= 11, ok  # of 12


def test_verdicts_are_strict_json_and_unverified_never_accepts():
    v = Verdict("verf-light", confidence=float("nan"), accepted=True, epsilon=EPS,
                extras={"x": float("inf"), "y": np.float32(2.0), "z": [np.nan, 1]})
    assert not v.verified and not v.accepted and v.confidence == 0.0 and v.reason.startswith("cannot verify")
    text = json.dumps(v.to_dict(), allow_nan=False)  # raises on NaN or inf
    d = json.loads(text)
    assert d["extras"] == {"x": None, "y": 2.0, "z": [None, 1]}
    assert not Verdict("disparity", 0.9, True, EPS, verified=False, reason="r").accepted


def test_every_verdict_on_a_real_frame_is_finite_json(tiny):
    rng = np.random.default_rng(4)
    T = tiny.views[2]
    for v in check_frame(MONITORS, tiny.sensor_image(T, rng), _far_estimate(T, 2 * EPS), tiny.intrinsics, EPS, tiny.map):
        d = json.loads(json.dumps(v.to_dict(), allow_nan=False))
        assert math.isfinite(d["confidence"]) and 0.0 <= d["confidence"] <= 1.0


class _LaterRendersShifted:
    """A map whose renders after the first are shifted 3 px down: inconsistent with its own geometry."""

    def __init__(self, scene_map):
        self.map, self.calls = scene_map, 0

    def render(self, intrinsics, world_from_cam):
        self.calls += 1
        img = self.map.render(intrinsics, world_from_cam)
        return img if self.calls == 1 else np.ascontiguousarray(np.roll(img, 3, axis=0))


def test_epipolar_geometry_that_fits_the_image_but_not_the_map_is_cannot_verify(tiny):
    """The test image is an exact render: when most epipolar inliers fail it, E is not the map's geometry.

    Without this rule, view 10 below is verified and accepted (confidence 0.57) on the broken map,
    with only 25 of 103 inliers left.
    """
    from verf.monitors import LightConfig
    from verf.monitors.reliability import ReliabilityConfig

    rng = np.random.default_rng(5)
    K = tiny.intrinsics
    ungated = VerfLight(LightConfig(reliability=ReliabilityConfig(gate=False)))  # this rule alone, not the map gate
    for view in (1, 4, 7, 10):
        T = tiny.views[view]
        photo, est = tiny.sensor_image(T, rng), _far_estimate(T, 0.6 * EPS)
        v = ungated.check(photo, est, K, EPS, _LaterRendersShifted(tiny.map))
        if view in (1, 10):
            assert not v.verified and "fits the image but not the map" in v.reason, (view, v.reason)
        assert not (v.verified and v.n_final < 0.5 * v.n_inliers)
        gated = VerfLight().check(photo, est, K, EPS, _LaterRendersShifted(tiny.map))  # the default: never an accept
        assert not (gated.verified and gated.n_final < 0.5 * gated.n_inliers)
        if view in (1, 10):
            assert not gated.verified, (view, gated.reason)


def test_a_frame_much_blurrier_than_the_map_cannot_verify():
    """The detail gate: 40 px of motion blur leaves the built-in room's sensor image 0.47 of the render's fine detail
    (bound 0.5), though it still passes the sensor gate; the clean frame passes (1.03), and the gate can be switched
    off."""
    import cv2

    from verf.monitors import LightConfig
    from verf.monitors.common import detail_gate
    from verf.scenes import build_scene

    room = build_scene("room")

    K, T = room.intrinsics, room.views[0]
    img = room.sensor_image(T, np.random.default_rng(0))
    render = room.map.render(K, T)
    gate = SensorGateConfig()
    kernel = np.zeros((40, 40), np.float32)
    kernel[20, :] = 1.0 / 40.0  # horizontal motion blur
    blurred = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    assert sensor_gate(blurred, gate) is None  # the image alone looks usable
    assert detail_gate(img, render, gate) is None
    assert "blurrier than the map" in detail_gate(blurred, render, gate)
    for v in check_frame(MONITORS, blurred, T, K, EPS, room.map):
        assert not v.verified and "blurrier than the map" in v.reason, (v.method, v.reason)
    off = VerfLight(LightConfig(gate=SensorGateConfig(min_detail_ratio=None))).check(blurred, T, K, EPS, room.map)
    assert off.reason is None or "blurrier" not in off.reason
