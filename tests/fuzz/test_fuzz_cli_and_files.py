"""Property-based fuzzing of `verf check` (in-process and as real processes) and of map files (issue 7)."""

import pytest
from hypothesis import HealthCheck, given, settings

import fuzz_strategies as fz


def fast(n: int):
    return settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck),
                    derandomize=True)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@fast(30)
@given(data=fz.st.data())
def test_verf_check_in_process(folder, data):
    argv = data.draw(fz.cli_argvs(folder))
    assert fz.examine_cli(argv) == []


@fast(30)
@given(data=fz.st.data())
def test_map_files(folder, data):
    path, seed = data.draw(fz.map_file_cases(folder))
    assert fz.examine_map_file(path, seed) == []


@pytest.mark.parametrize("image, pose, intr, eps, map_kind", [
    ("int32_tiff", "json", "file", "0.05", "mesh"),            # root cause 7
    ("png", "non_utf8", "file", "0.05", "mesh"),               # root cause 5
    ("png", "json", "inline_1e400", "0.05", "mesh"),           # root cause 4
    ("png", "nested", "file_nested", "0.05", "mutated_mpi"),   # root causes 6, 9
    ("float_tiff", "json", "inline", "1e308", "mesh"),         # silent corruption; epsilon 1e308
])
def test_verf_check_as_a_real_process_prints_no_traceback(folder, image, pose, intr, eps, map_kind):
    sub = folder / f"proc_{image}_{pose}_{intr}"
    sub.mkdir()
    argv = ["check", fz.write_image_file(image, sub, 3), fz.write_pose_file(pose, sub, 3),
            fz.write_intrinsics_spec(intr, sub, 3), eps, fz.write_map_file(map_kind, sub, 0), "--method", "verf-pnp"]
    assert fz.examine_cli_process(argv) == []


def test_float_tiff_reaches_the_monitor_unchanged(folder):
    """The CLI reads a [0, 1] float TIFF as it is (it used to divide by 255: an almost black frame)."""
    import numpy as np

    from verf.io import read_image

    sc = fz.tiny()
    path = fz.write_image_file("float_tiff", folder, 5)
    img = read_image(path)
    expected = sc.sensor_model.apply(sc.world.render(sc.intrinsics, sc.views[5]), np.random.default_rng(5))
    np.testing.assert_allclose(img, expected, atol=1e-6)
    assert img.mean() > 0.1
