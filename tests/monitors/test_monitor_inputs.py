"""Bad input gets a typed error with an actionable message; degenerate scenes get 'cannot verify'."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from verf import (
    DisparityCheck, InvalidImageError, InvalidInputError, InvalidPoseError, Intrinsics, VerfError, VerfLight, VerfPnP,
)
from verf.poses import axis_angle, make_pose

CAM = Intrinsics(120.0, 120.0, 63.5, 47.5, 128, 96)
MONITORS = [VerfLight(), VerfPnP(), DisparityCheck()]


class FlatMap:
    """A map of a scene with no texture at all."""

    def render(self, intrinsics, world_from_cam):
        return np.full((intrinsics.height, intrinsics.width, 3), 0.5, np.float32)


@pytest.fixture(scope="module")
def tiny_room():
    from verf.scenes import build_scene

    return build_scene("tiny")


@pytest.mark.parametrize("monitor", MONITORS, ids=lambda m: m.name)
def test_bad_inputs_raise_typed_errors(monitor, tiny_room):
    sc = tiny_room
    K, T = sc.intrinsics, sc.views[0]
    img = sc.map.render(K, T)
    bad_cases = [
        (dict(sensor_image=img[:10]), InvalidImageError, "intrinsics say"),
        (dict(sensor_image=np.zeros((0, 0, 3), np.float32)), InvalidImageError, "at least 8x8"),
        (dict(sensor_image=img[..., 0]), InvalidImageError, r"\(H, W, 3\)"),
        (dict(sensor_image=np.where(img > 0.5, np.nan, img)), InvalidImageError, "NaN"),
        (dict(world_from_est=np.full((4, 4), np.inf)), InvalidPoseError, "NaN or infinite"),
        (dict(world_from_est=np.eye(3)), InvalidPoseError, "4x4"),
        (dict(world_from_est=make_pose(2 * np.eye(3), T[:3, 3])), InvalidPoseError, "not a rotation"),
        (dict(epsilon=0.0), InvalidInputError, "positive"),
        (dict(epsilon=-1.0), InvalidInputError, "positive"),
        (dict(epsilon=float("nan")), InvalidInputError, "positive"),
        (dict(epsilon="five"), InvalidInputError, "number"),
        (dict(intrinsics=K.K), InvalidInputError, "Intrinsics"),
        (dict(scene_map=object()), InvalidInputError, "render"),
    ]
    for override, exc, match in bad_cases:
        args = dict(sensor_image=img, world_from_est=T, intrinsics=K, epsilon=0.05, scene_map=sc.map) | override
        with pytest.raises(exc, match=match):
            monitor.check(**args)


@pytest.mark.parametrize("monitor", MONITORS, ids=lambda m: m.name)
def test_textureless_scene_cannot_verify_with_a_reason(monitor):
    import cv2

    blobs = cv2.GaussianBlur(np.random.default_rng(0).uniform(0, 1, (96, 128)).astype(np.float32), (0, 0), 2.0)
    blobs = (blobs - blobs.min()) / (blobs.max() - blobs.min())
    img = np.repeat(blobs[..., None], 3, axis=2)  # the camera sees texture; the map shows none
    v = monitor.check(img, np.eye(4), CAM, 0.05, FlatMap())
    assert not v.verified and not v.accepted
    assert v.confidence == 0.0
    assert "too few features" in v.reason


@pytest.mark.parametrize("monitor", MONITORS, ids=lambda m: m.name)
def test_unrelated_sensor_image_is_an_answer_not_a_crash(monitor, tiny_room):
    sc = tiny_room
    rng = np.random.default_rng(0)
    for img in (np.zeros((*sc.intrinsics.shape, 3), np.float32), rng.random((*sc.intrinsics.shape, 3)).astype(np.float32)):
        v = monitor.check(img, sc.views[1], sc.intrinsics, 0.05, sc.map)
        assert 0.0 <= v.confidence <= 1.0 and not math.isnan(v.confidence)
        assert v.verified or v.reason


def test_a_broken_map_is_reported_clearly(tiny_room):
    class BadMap:
        def render(self, intrinsics, world_from_cam):
            return np.zeros((3, 3, 3), np.float32)

    sc = tiny_room
    with pytest.raises(VerfError, match="map returned"):
        VerfLight().check(sc.map.render(sc.intrinsics, sc.views[0]), sc.views[0], sc.intrinsics, 0.05, BadMap())


poses = st.builds(
    lambda axis, angle, t: make_pose(axis_angle(np.asarray(axis), angle), np.asarray(t)),
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda a: np.linalg.norm(a) > 1e-3),
    st.floats(-np.pi, np.pi),
    st.lists(st.floats(-3.5, 3.5), min_size=3, max_size=3),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pose=poses, seed=st.integers(0, 2**31 - 1), eps=st.floats(1e-3, 10.0), kind=st.sampled_from(["noise", "render", "flat"]))
def test_property_never_crashes_and_confidence_in_unit_interval(tiny_room, pose, seed, eps, kind):
    sc = tiny_room
    rng = np.random.default_rng(seed)
    if kind == "noise":
        img = rng.random((*sc.intrinsics.shape, 3)).astype(np.float32)
    elif kind == "render":
        img = sc.map.render(sc.intrinsics, sc.views[seed % len(sc.views)])
    else:
        img = np.full((*sc.intrinsics.shape, 3), rng.random(), np.float32)
    for m in MONITORS:
        v = m.check(img, pose, sc.intrinsics, eps, sc.map)
        assert 0.0 <= v.confidence <= 1.0
        assert v.accepted == (v.confidence >= 0.5)
        assert v.verified or isinstance(v.reason, str)


def _config(name: str):
    from verf import monitors
    from verf.monitors import stereo

    return getattr(monitors, name, None) or getattr(stereo, name)


@pytest.mark.parametrize("config, kwargs, field", [
    ("LightConfig", {"sigma_px": -1.0}, "sigma_px"),
    ("LightConfig", {"cutoff": 1.5}, "cutoff"),
    ("LightConfig", {"rotation_from": "pnp"}, "rotation_from"),
    ("PnPMonitorConfig", {"sigma_rel": float("nan")}, "sigma_rel"),
    ("StereoPnPConfig", {"min_points": 2.5}, "min_points"),
    ("StereoPnPConfig", {"baseline_factor": 0.0}, "baseline_factor"),
    ("StereoPnPConfig", {"partner": "left"}, "partner"),
    ("DisparityConfig", {"sigma_px": True}, "sigma_px"),
])
def test_monitor_settings_out_of_range_are_refused_by_name(config, kwargs, field):
    """A careless setting (a negative sigma, a cut-off above 1, a zero stereo baseline) is an error naming the field,
    not a monitor that runs and answers nonsense."""
    from verf.errors import InvalidInputError

    _config(config)()  # the defaults are valid
    with pytest.raises(InvalidInputError, match=field):
        _config(config)(**kwargs)
