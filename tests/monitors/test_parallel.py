"""Two pieces of a check at once (verf.parallel): the same verdicts, bit for bit, as one after the other."""

import pickle
import threading

import numpy as np
import pytest

from verf.errors import MapRenderError
from verf.flow import DISConfig
from verf.monitors import LightConfig, PnPMonitorConfig, VerfLight, VerfPnP, check_frame
from verf import parallel
from verf.monitors.fused import VerfFused


@pytest.fixture(scope="module")
def tiny():
    from verf.scenes import build_scene

    return build_scene("tiny")


@pytest.fixture
def serial():
    parallel.ENABLED = False
    yield
    parallel.ENABLED = True


def test_both_runs_the_two_at_once():
    """Each piece waits for the other at a barrier: only two threads at once get through it."""
    barrier = threading.Barrier(2, timeout=10)
    a, b = parallel.both(lambda: barrier.wait() + 10, lambda: barrier.wait() + 10)
    assert {a.get(), b.get()} == {10, 11}


def test_both_one_after_the_other_when_off(serial):
    order = []
    a, b = parallel.both(lambda: order.append("here") or 1, lambda: order.append("beside") or 2)
    assert (a.get(), b.get(), order) == (1, 2, ["here", "beside"])


def test_a_failing_piece_is_handed_back_not_raised():
    def boom():
        raise ValueError("beside failed")

    a, b = parallel.both(lambda: 3, boom)
    assert a.get() == 3 and b.seconds >= 0.0
    with pytest.raises(ValueError, match="beside failed"):
        b.get()
    a, _ = parallel.both(boom, lambda: 4)
    with pytest.raises(ValueError):
        a.get()


def test_an_interrupt_beside_is_raised():
    def interrupt():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        parallel.both(lambda: 1, interrupt)


def test_dis_flow_gives_each_thread_its_own_object_and_the_same_flow(tiny):
    flow = DISConfig().setup()
    a = tiny.map.render(tiny.intrinsics, tiny.views[0])
    b = tiny.map.render(tiny.intrinsics, tiny.views[1])
    alone = flow.flow(a, b)
    objects = []
    got = parallel.both(lambda: (flow.flow(a, b), objects.append(flow._dis()))[0],
                        lambda: (flow.flow(b, a), objects.append(flow._dis()))[0])
    assert np.array_equal(got[0].get(), alone)
    assert np.array_equal(got[1].get(), flow.flow(b, a))
    assert objects[0] is not objects[1]
    assert np.array_equal(pickle.loads(pickle.dumps(flow)).flow(a, b), alone)


def _estimates(sc, n=6):
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        v = int(rng.integers(len(sc.views)))
        T_gt = sc.views[v]
        d = rng.normal(size=3)
        T_est = T_gt.copy()
        T_est[:3, 3] += (0.4 + 0.5 * k) * sc.epsilon * d / np.linalg.norm(d)
        out.append((sc.sensor_image(T_gt, np.random.default_rng(k)), T_est))
    return out


def _summary(verdicts):
    return [(v.method, v.confidence, v.accepted, v.verified, v.reason, v.n_inliers, v.n_final, v.offset_norm)
            for v in verdicts]


def test_verdicts_are_identical_with_the_lever_on_and_off(tiny):
    monitors = [VerfLight(LightConfig()), VerfPnP(PnPMonitorConfig())]
    fused = VerfFused()
    frames = _estimates(tiny)

    def run():
        out = []
        for image, T in frames:
            out += _summary(check_frame(monitors, image, T, tiny.intrinsics, tiny.epsilon, tiny.map))
            out += _summary([fused.check(image, T, tiny.intrinsics, tiny.epsilon, tiny.map)])
        return out

    on = run()
    parallel.ENABLED = False
    try:
        off = run()
    finally:
        parallel.ENABLED = True
    assert on == off
    assert any(v[3] for v in on) and any(v[2] for v in on) and not all(v[2] for v in on)


class _Broken:
    """A map whose render always fails."""

    def render(self, intrinsics, world_from_cam):
        raise MapRenderError("this map cannot render")


@pytest.mark.parametrize("lever", [True, False])
def test_a_refused_photo_is_refused_even_when_the_render_fails(tiny, lever):
    """The gate ran first and nothing was rendered; now both run at once, and the answer is the same."""
    parallel.ENABLED = lever
    try:
        black = np.zeros((*tiny.intrinsics.shape, 3), np.float32)
        v = VerfLight(LightConfig()).check(black, tiny.views[0], tiny.intrinsics, tiny.epsilon, _Broken())
        assert not v.verified and not v.accepted and v.reason.startswith("cannot verify")
        good = tiny.sensor_image(tiny.views[0], np.random.default_rng(0))
        with pytest.raises(MapRenderError):
            VerfLight(LightConfig()).check(good, tiny.views[0], tiny.intrinsics, tiny.epsilon, _Broken())
    finally:
        parallel.ENABLED = True
