"""The first step's checks, pinned where benchmarks/mutation_check.py found the other tests blind: the corner count of
the sensor gate, the forward-backward test on known flows, the image bounds of tracking, the consistent fraction,
and the map-agnostic reliability signals on patches built to agree or not."""

import cv2
import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.flow.classical import to_gray_u8
from verf.monitors import FlowSettings, SensorGateConfig
from verf.monitors.base import StageTimes
from verf.monitors.common import Observation, _track_consistent, observe, sensor_gate, track
from verf.monitors.reliability import ReliabilityConfig, appearance_signals, map_failure

K = Intrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)


class FakeFlow:
    """Dense flow given as two constant-or-banded fields: forward (from ``render``) and backward (to it)."""

    name = "fake"

    def __init__(self, render, forward, backward):
        self.render, self.forward, self.backward = render, forward, backward

    def flow(self, image0, image1):
        field = self.forward if image0 is self.render else self.backward
        return np.ascontiguousarray(field, dtype=np.float32)


def _field(value, shape=(80, 100)):
    return np.broadcast_to(np.asarray(value, np.float32), (*shape, 2)).copy()


def _consistent(forward, backward, pts, fb=0.7):
    render = np.zeros((K.height, K.width, 3), np.float32)
    sensor = np.zeros_like(render)
    obs = Observation(sensor, np.eye(4), K, 0.05, render=render, points=np.zeros((0, 2)),
                      points_sensor=np.zeros((0, 2)), n_features=len(pts), times=StageTimes())
    flow = FakeFlow(render, forward, backward)
    _track_consistent(obs, np.asarray(pts, float), flow, FlowSettings(forward_backward_px=fb))
    return obs


PTS = [[20.0, 20.0], [40.0, 30.0], [60.0, 50.0]]


def test_small_motion_round_trip_over_0_7_px_is_dropped_and_under_it_kept():
    # forward 0.2 px right, backward back by 0.2 - r: the round trip is r (and 0.5 px down for the noise)
    kept = _consistent(_field([0.2, 0.0]), _field([-0.2 + 0.5, 0.0]), PTS)
    assert len(kept.points) == 3
    dropped = _consistent(_field([0.2, 0.0]), _field([-0.2 + 0.8, 0.0]), PTS)  # 0.64 > 0.49 + 0.004
    assert len(dropped.points) == 0 and dropped.extras["n_flow_consistent"] == 0


def test_large_motion_gets_its_one_percent_allowance():
    # 30 px each way, 1.5 px apart: 2.25 < 0.49 + 0.01 (900 + 812)
    obs = _consistent(_field([30.0, 0.0]), _field([-28.5, 0.0]), [[10.0, 20.0], [20.0, 40.0]])
    assert len(obs.points) == 2
    np.testing.assert_allclose(obs.points_sensor, [[40.0, 20.0], [50.0, 40.0]])


def test_backward_flow_is_read_at_the_point_it_arrived_at():
    backward = _field([20.0, 0.0])  # nonsense where the points start ...
    backward[:, 40:] = [-20.0, 0.0]  # ... and the exact way back where they arrive
    obs = _consistent(_field([20.0, 0.0]), backward, [[22.0, 20.0], [25.0, 40.0], [28.0, 60.0]])
    assert len(obs.points) == 3


def test_flow_noise_is_the_round_trips_robust_sigma_over_root_two():
    obs = _consistent(_field([0.2, 0.0]), _field([0.3, 0.5]), PTS)  # round trip (0.5, 0.5) at every point
    assert obs.extras["flow_noise_px"] == pytest.approx(1.4826 * 0.5 / np.sqrt(2.0))


def test_a_point_tracked_past_the_last_pixel_centre_is_outside():
    img = np.zeros((K.height, K.width, 3), np.float32)
    flow = FakeFlow(img, _field([0.5, 0.5]), None)
    pts = np.array([[98.0, 10.0], [99.0, 10.0], [10.0, 78.0], [10.0, 79.0]])
    p1, inside = track(flow, img, img, pts, K)
    np.testing.assert_allclose(p1, pts + 0.5)
    assert inside.tolist() == [True, False, True, False]


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur((rng.random((K.height, K.width)) * 255).astype(np.float32), (0, 0), 1.5)
    g = cv2.normalize(g, None, 10, 245, cv2.NORM_MINMAX)
    return np.repeat((g / 255.0).astype(np.float32)[..., None], 3, axis=2)


class _Map:
    def __init__(self, image):
        self.image = image

    def render(self, intrinsics, world_from_cam):
        return self.image


def test_too_few_consistent_points_for_the_fraction_cannot_verify(texture):
    """Half the points are consistent: enough for min_features, too few for min_consistent_fraction = 0.9."""
    backward = _field([0.0, 0.0])
    backward[:, K.width // 2:] = [5.0, 0.0]  # the right half comes back 5 px off
    flow = FakeFlow(texture, _field([0.0, 0.0]), backward)
    gate = SensorGateConfig(min_detail_ratio=None)
    settings = FlowSettings(min_consistent_fraction=0.9)
    photo = texture.copy()  # the same picture, another array: the fake flow tells the directions apart by identity
    obs = observe(_Map(texture), photo, np.eye(4), K, 0.05, flow, settings, gate, min_features=5)
    k = len(obs.points)
    assert 5 <= k < 0.9 * obs.n_features, (k, obs.n_features)
    assert obs.failure is not None and "consistent flow" in obs.failure
    ok = observe(_Map(texture), photo, np.eye(4), K, 0.05, flow, FlowSettings(min_consistent_fraction=0.2), gate, 5)
    assert ok.failure is None


def test_an_image_of_straight_edges_has_no_corners_and_is_refused():
    """Three vertical steps between two grey levels: contrast, texture and noise are fine, FAST finds no corner."""
    img = np.full((120, 160, 3), 60 / 255.0, np.float32)
    for x0 in (20, 70, 120):
        img[:, x0:x0 + 20] = 190 / 255.0
    why = sensor_gate(img, SensorGateConfig())
    assert why is not None and "corners" in why, why


def test_reliability_signals_count_agreement_over_the_features_and_the_grid():
    """16 matches, one per cell of the 4x4 grid, 32 features (two per cell); the photo is the render inverted except
    in the bottom row of cells. Only the 4 bottom matches agree: support 4 / 32, spread 4 / 16."""
    w, h = 160, 120
    rng = np.random.default_rng(1)
    g = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.float32), (0, 0), 1.5)
    render = np.repeat((cv2.normalize(g, None, 10, 245, cv2.NORM_MINMAX) / 255.0).astype(np.float32)[..., None], 3, 2)
    gray = to_gray_u8(render)
    photo = gray.copy()
    photo[:90] = 255 - photo[:90]
    centres = np.array([[(i + 0.5) * w / 4, (j + 0.5) * h / 4] for j in range(4) for i in range(4)])
    features = np.concatenate([centres - [0, 3], centres + [0, 3]])
    signals, ncc = appearance_signals(render, photo, features, centres, centres, w, h)
    assert np.allclose(ncc[12:], 1.0, atol=1e-6) and np.all(ncc[:12] < -0.99)
    assert signals["support"] == pytest.approx(4 / 32)
    assert signals["spread"] == pytest.approx(4 / 16)


def test_a_nan_signal_refuses():
    nan = float("nan")
    why = map_failure({"ncc_median": 0.9, "support": 0.9, "spread": 1.0, "pnp_support": nan}, ReliabilityConfig())
    assert why is not None and "unreliable" in why
    assert map_failure({"ncc_median": nan}, ReliabilityConfig(min_median_ncc=0.35)) is not None
