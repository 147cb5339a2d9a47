"""Property-based fuzzing of the three monitors, Intrinsics and the map contract (issue 7), small enough for CI.

benchmarks/fuzz.py runs the same strategies 10^4 times and records the counts.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_strategies as fz
from verf import VerfPnP
from verf.errors import InvalidInputError, MapLoadError, MapRenderError

def fast(n: int):
    """CI settings: n examples, reproducible (derandomised), no example database, no deadline on a shared CPU."""
    return settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck),
                    derandomize=True)


@fast(60)
@given(case=fz.monitor_cases())
def test_monitors_on_anything(case):
    assert fz.examine_monitors(case) == []


@fast(15)
@given(case=fz.monitor_cases(image_kinds=["sensor", "render", "black", "white", "grey", "noise"],
                             pose_kinds=["near", "near_rot", "random"], intrinsics_kinds=["tiny", "half"],
                             map_kinds=["mesh", "mpi"]))
def test_monitors_on_valid_inputs(case):
    """Valid inputs only: every verdict finite, strict JSON, consistent; constant frames never accepted."""
    assert fz.examine_monitors(case) == []


@fast(300)
@given(values=st.tuples(*[fz.intrinsics_fields() for _ in range(6)]))
def test_intrinsics_construction(values):
    assert fz.examine_intrinsics(values) == []


@fast(40)
@given(values=st.tuples(st.floats(1, 1e4), st.floats(1, 1e4), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3),
                        st.integers(8, 3000), st.integers(8, 3000)))
def test_intrinsics_valid_values_are_kept_exactly(values):
    from verf.camera import Intrinsics

    K = Intrinsics(*values)
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == values
    assert fz.examine_intrinsics(values) == []


# --------------------------------------------------------------------------- regressions, one per root cause


def _args(scene_map, **kw):
    sc = fz.tiny()
    return dict(sensor_image=sc.map.render(sc.intrinsics, sc.views[0]), world_from_est=sc.views[0],
                intrinsics=sc.intrinsics, epsilon=0.05, scene_map=scene_map) | kw


@pytest.mark.parametrize("kind, match", [
    ("class", "pass an instance"),
    ("no_render", "render"),
    ("render_not_callable", "render"),
    ("wrong_signature", r"cannot be called as render\(intrinsics, world_from_cam\)"),
    ("kwonly_signature", "cannot be called"),
    ("property_raises", "raised RuntimeError"),
])
def test_map_contract_broken_before_rendering_is_an_input_error(kind, match):  # fuzz root cause 10
    for m in fz.monitors():
        with pytest.raises(InvalidInputError, match=match):
            m.check(**_args(fz.make_map(kind)))


@pytest.mark.parametrize("kind, match", [
    ("returns_object", "dtype object"),
    ("returns_str", "dtype <U"),
    ("returns_list", "returned list"),
    ("returns_none", "returned NoneType"),
    ("wrong_shape", r"shape \(189, 251, 3\)"),
    ("nan", "NaN"),
    ("uint8", "dtype uint8"),
    ("scale_255", "not 0-255"),
    ("raises", "raised ValueError: the renderer fell over"),
    ("bool_array", "dtype bool"),
    ("complex", "dtype complex64"),
])
def test_map_contract_broken_by_the_render_is_a_map_render_error(kind, match):
    for m in fz.monitors():
        with pytest.raises(MapRenderError, match=match) as info:
            m.check(**_args(fz.make_map(kind)))
        msg = str(info.value)
        assert "ArrayMap" in msg or "Raises" in msg  # names the map
        assert "for the estimate render at world_from_cam with centre [" in msg  # and the pose


@pytest.mark.parametrize("kind", ["slightly_over", "float64", "float16", "mpi"])
def test_maps_within_the_contract_are_accepted(kind):
    for m in fz.monitors():
        v = m.check(**_args(fz.make_map(kind)))
        assert fz.judge_verdict(v) == []


def test_a_typed_error_from_the_map_passes_through():
    for m in fz.monitors():
        with pytest.raises(MapLoadError, match="went missing"):
            m.check(**_args(fz.make_map("raises_verf")))


@pytest.mark.parametrize("eps", [True, False, np.bool_(True), "0.05", b"0.05", None, 0.05 + 0j, [0.05],
                                 np.array([0.05]), object()])
def test_epsilon_must_be_a_number_not_bool_or_text(eps):
    sc = fz.tiny()
    for m in fz.monitors():
        with pytest.raises(InvalidInputError, match="epsilon must be a number"):
            m.check(**_args(sc.map, epsilon=eps))


@pytest.mark.parametrize("eps", [np.float32(0.05), np.array(0.05), np.int64(1)])
def test_numpy_numbers_are_fine_as_epsilon(eps):
    v = fz.monitors()[2].check(**_args(fz.tiny().map, epsilon=eps))
    assert v.epsilon == float(eps) and fz.judge_verdict(v) == []


def test_pnp_with_a_huge_epsilon_is_an_honest_typed_error():
    with pytest.raises(InvalidInputError, match="epsilon 1e[+]308 is too large") as info:
        VerfPnP().check(**_args(fz.tiny().map, epsilon=1e308))
    assert "NaN" not in str(info.value)


def test_a_derived_camera_out_of_range_blames_the_inputs_not_the_map():
    from verf.monitors.base import render_checked

    sc = fz.tiny()
    T = sc.views[0].copy()
    T[:3, 3] = [1e16, 0, 0]
    with pytest.raises(InvalidInputError, match="derived from world_from_est and epsilon"):
        render_checked(sc.map, sc.intrinsics, T, "stereo right")
