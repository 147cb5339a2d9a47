"""`--executor ray` runs the same per-test tasks on Ray actors and gives the process pool's results exactly."""

import math
from dataclasses import fields

import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'verf[ray]')")

from verf.evaluation import SceneSource  # noqa: E402
from verf.evaluation.protocol import generate_tests  # noqa: E402
from verf.evaluation.runner import ALL_METHODS, MethodResult, MonitorSet, run_tests  # noqa: E402

TIMES = {"t_render", "t_flow", "t_geometry", "t_total"}  # wall-clock times: the only fields that may differ


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b and type(a) is type(b)


def test_ray_equals_process_pool_for_the_same_seed(local_ray, tiny_scene):
    source = SceneSource(tiny_scene)
    monitors = MonitorSet(methods=ALL_METHODS)  # every method, the per-test true-E study and verf-fused included
    tests = generate_tests(source.views, source.epsilon, 6, seed=7, rotation=True)
    pool = run_tests(source, tests, monitors, seed=7, workers=2, progress=False, executor="process")
    on_ray = run_tests(source, tests, monitors, seed=7, workers=2, progress=False, executor="ray")
    assert [r.test for r in on_ray] == [r.test for r in pool] == list(range(6))
    compared = 0
    for a, b in zip(pool, on_ray):
        for f in ("test", "view", "regime", "position_error", "error_over_epsilon", "rotation_error_deg", "label",
                  "altitude"):
            assert _same(getattr(a, f), getattr(b, f)), (a.test, f)
        assert list(a.methods) == list(b.methods) == list(ALL_METHODS)
        for m in ALL_METHODS:
            for f in fields(MethodResult):
                if f.name not in TIMES:
                    assert _same(getattr(a.methods[m], f.name), getattr(b.methods[m], f.name)), (a.test, m, f.name)
                    compared += 1
    assert compared == 6 * len(ALL_METHODS) * (len(fields(MethodResult)) - len(TIMES))
    assert any(r.methods["verf-light"].verified for r in pool)  # the tests decide something, not only "cannot verify"
