"""The map's depth in place of a rendered stereo pair and test image (FlowSettings.between_renders = map-depth)."""

import numpy as np
import pytest

from verf.errors import MapRenderError
from verf.maps.base import render_with_depth_checked
from verf.monitors import FlowSettings, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP, check_frame
from verf.monitors.common import Observation, points_in_3d, project_from_estimate
from verf.monitors.base import StageTimes
from verf.errors import InvalidInputError


@pytest.fixture(scope="module")
def tiny():
    from verf.scenes import build_scene

    return build_scene("tiny")


class Counting:
    """A map that counts its renders; with or without depth."""

    def __init__(self, inner, depth: bool):
        self.inner, self.renders = inner, 0
        if depth:
            self.render_with_depth = self._both

    def render(self, K, T):
        self.renders += 1
        return self.inner.render(K, T)

    def _both(self, K, T):
        self.renders += 1
        return self.inner.render_with_depth(K, T)


def _obs(sc, T, depth):
    return Observation(np.zeros((1, 1, 3)), T, sc.intrinsics, 0.05, render=np.zeros(0), points=np.zeros((0, 2)),
                       points_sensor=np.zeros((0, 2)), n_features=0, times=StageTimes(), depth=depth)


def test_projected_points_are_where_the_other_render_sees_them(tiny):
    """Back-project render points by the mesh's depth, project into a camera 5 cm away: the depth rendered there
    at the projection is the projected point's own depth (the same surface point)."""
    sc = tiny
    T = sc.views[0]
    _, depth = sc.map.render_with_depth(sc.intrinsics, T)
    rng = np.random.default_rng(0)
    pts = rng.uniform([10, 10], [sc.intrinsics.width - 10, sc.intrinsics.height - 10], size=(200, 2)).round()
    X, valid = points_in_3d(_obs(sc, T, depth), pts)
    assert valid.mean() > 0.9
    other = T.copy()
    other[:3, 3] += T[:3, :3] @ np.array([0.05, -0.02, 0.03])
    p, inside = project_from_estimate(_obs(sc, T, depth), X, valid, other)
    d_other = sc.map.render_depth(sc.intrinsics, other)
    z_other = (X - np.array([0.05, -0.02, 0.03]))[:, 2]  # no rotation between the two
    got = d_other[np.rint(p[inside, 1]).astype(int), np.rint(p[inside, 0]).astype(int)]
    assert np.median(np.abs(got - z_other[inside]) / z_other[inside]) < 0.01


def test_map_depth_renders_once_and_agrees_with_flow(tiny):
    """One render per check with map depth (three with flow), and the same verdicts on near and far estimates."""
    sc = tiny
    T = sc.views[3]
    photo = sc.sensor_image(T, np.random.default_rng(0))
    for offset, expect in ((0.2, True), (2.5, False)):
        est = T.copy()
        est[:3, 3] += offset * sc.epsilon * (T[:3, :3] @ np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2]))
        for mode, depth, renders in (("map-depth", True, 1), ("flow", False, 3), ("map-depth", False, 3)):
            fs = FlowSettings(between_renders=mode)
            m = Counting(sc.map, depth)
            lv, pv = check_frame([VerfLight(LightConfig(flow=fs)), VerfPnP(PnPMonitorConfig(flow=fs))], photo, est,
                                 sc.intrinsics, sc.epsilon, m)
            assert m.renders == renders, (mode, depth)
            assert lv.verified and pv.verified and lv.accepted == expect and pv.accepted == expect, (mode, offset)
            assert abs(pv.offset_norm / sc.epsilon - offset) < 0.15 * max(offset, 1.0)


def test_render_with_depth_checked_cleans_depth_and_keeps_the_render_contract(tiny):
    sc = tiny
    K, T = sc.intrinsics, sc.views[0]

    class Depth:
        def __init__(self, depth):
            self.depth = depth

        def render(self, K, T):
            return sc.map.render(K, T)

        def render_depth(self, K, T):
            return self.depth

    d = np.full(K.shape, 2.0, np.float32)
    d[0, 0], d[0, 1], d[0, 2] = np.nan, -1.0, 0.0
    rgb, got = render_with_depth_checked(Depth(d), K, T, "estimate")
    assert rgb.shape == (*K.shape, 3) and np.isinf(got[0, :3]).all() and (got[1:] == 2.0).all()
    assert render_with_depth_checked(Depth(np.ones((3, 3))), K, T, "estimate")[1] is None  # wrong shape: no depth
    assert render_with_depth_checked(Depth(None), K, T, "estimate")[1] is None

    class Raises(Depth):
        def render_depth(self, K, T):
            raise RuntimeError("no GPU")

    with pytest.raises(MapRenderError, match="RuntimeError: no GPU"):
        render_with_depth_checked(Raises(d), K, T, "estimate")

    class Bad:
        def render_with_depth(self, K, T):
            return np.full((*K.shape, 3), 255.0, np.float32), d

        render = None

    with pytest.raises(MapRenderError, match="not 0-255"):
        render_with_depth_checked(Bad(), K, T, "estimate")


def test_between_renders_is_checked():
    with pytest.raises(InvalidInputError, match="between_renders"):
        FlowSettings(between_renders="exact")


def test_a_point_behind_the_other_camera_is_not_inside_it(tiny):
    sc = tiny
    T = sc.views[0]
    X = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 2.0]])  # on the optical axis, 5 cm and 2 m ahead
    ahead = T.copy()
    ahead[:3, 3] += T[:3, :3] @ np.array([0.0, 0.0, 0.1])  # 10 cm forward: the first point is now behind it
    p, inside = project_from_estimate(_obs(sc, T, None), X, np.array([True, True]), ahead)
    assert inside.tolist() == [False, True]
    assert np.allclose(p[1], [sc.intrinsics.cx, sc.intrinsics.cy])
