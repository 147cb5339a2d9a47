"""The Gaussian-splat bad maps (gaussians-jitter, gaussians-holes) as pure functions on a small hand-made splat set."""

import numpy as np
import pytest

from verf.errors import InvalidInputError
from verf.evaluation.bad_maps import BAD_MAPS, bad_map, hole_cells, hole_keep_mask, jitter_means, punch_holes
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats, load_ply, save_ply


@pytest.fixture(scope="module")
def plane() -> GaussianSplats:
    """600 flat Gaussians scattered on the plane z = 1 over a 1 x 1 square, random colours, SH degree 1."""
    rng = np.random.default_rng(3)
    n = 600
    means = np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.ones(n)])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    scales = np.tile([0.03, 0.03, 0.002], (n, 1))
    sh = rng.normal(0, 0.5, (n, 4, 3))
    return GaussianSplats(means, quats, scales, np.full(n, 0.9), sh, name="plane")


def _same(a: GaussianSplats, b: GaussianSplats) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("means", "quats", "scales", "opacities", "sh"))


def test_jitter_is_seeded_and_its_spread_is_the_setting(plane):
    sigma = 0.015
    a, b = jitter_means(plane, sigma, seed=0), jitter_means(plane, sigma, seed=0)
    assert _same(a, b)
    assert not np.array_equal(a.means, jitter_means(plane, sigma, seed=1).means)
    d = a.means.astype(np.float64) - plane.means
    assert np.allclose(d.std(axis=0), sigma, rtol=0.12)  # 600 samples an axis: about 3 % standard error
    assert np.all(np.abs(d.mean(axis=0)) < 4 * sigma / np.sqrt(len(plane)))
    for f in ("quats", "scales", "opacities", "sh"):  # only the means move
        assert np.array_equal(getattr(a, f), getattr(plane, f))


def test_holes_empty_the_stated_fraction_of_occupied_cells_and_leave_the_rest_untouched(plane):
    cell, fraction = 0.1, 0.3
    out = punch_holes(plane, cell, fraction, seed=0)
    assert _same(out, punch_holes(plane, cell, fraction, seed=0))
    assert not np.array_equal(hole_keep_mask(plane.means, cell, fraction, seed=0),
                              hole_keep_mask(plane.means, cell, fraction, seed=1))
    keep = hole_keep_mask(plane.means, cell, fraction, seed=0)
    ijk = hole_cells(plane.means, cell)
    occupied = {tuple(c) for c in ijk}
    emptied = occupied - {tuple(c) for c in ijk[keep]}
    assert len(occupied) == 100  # the 1 x 1 plane in 0.1 cells
    assert len(emptied) == round(fraction * len(occupied))
    # a cell is either emptied whole or kept whole
    assert all(tuple(c) in emptied for c in ijk[~keep]) and not any(tuple(c) in emptied for c in ijk[keep])
    # every Gaussian outside the emptied cells is kept, untouched and in order
    kept = plane.subset(np.flatnonzero(keep))
    assert len(out) == int(keep.sum()) and _same(out, kept)
    assert 0.2 < 1 - len(out) / len(plane) < 0.4
    assert len(punch_holes(plane, cell, 0.0)) == len(plane)
    with pytest.raises(InvalidInputError):
        punch_holes(plane, cell, 1.0)  # nothing left
    with pytest.raises(InvalidInputError):
        hole_keep_mask(plane.means, 0.0, fraction)


def test_the_holes_show_the_background_in_a_render(plane):
    K_side = 64
    from verf.camera import Intrinsics

    K = Intrinsics(fx=60.0, fy=60.0, cx=32.0, cy=32.0, width=K_side, height=K_side)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.5, 0.0]  # looking down +z at the plane z = 1 from 1 away
    rc = GaussianRenderConfig(background=(0.0, 0.0, 0.0), near=1e-3, threads=1)
    full = GaussianMap(plane, rc).render_full(K, T).alpha
    holed = GaussianMap(punch_holes(plane, 0.25, 0.3, seed=0), rc).render_full(K, T).alpha
    assert np.mean(holed < 0.5) > np.mean(full < 0.5) + 0.1


def test_a_ply_round_trip_of_the_bad_splats_is_equal(plane, tmp_path):
    for s in (jitter_means(plane, 0.015, seed=0), punch_holes(plane, 0.1, 0.3, seed=0)):
        save_ply(s, tmp_path / "bad.ply")
        back = load_ply(tmp_path / "bad.ply")
        assert len(back) == len(s) and back.sh.shape == s.sh.shape
        assert np.array_equal(back.means, s.means) and np.array_equal(back.sh, s.sh)
        np.testing.assert_allclose(back.quats, s.quats, atol=1e-6)
        np.testing.assert_allclose(back.scales, s.scales, rtol=1e-6)
        np.testing.assert_allclose(back.opacities, s.opacities, atol=1e-6)


def test_the_gaussian_bad_maps_are_registered_and_an_unknown_name_is_refused(tiny_scene):
    assert {"gaussians-jitter", "gaussians-holes"} <= set(BAD_MAPS)
    with pytest.raises(InvalidInputError, match="unknown bad map"):
        bad_map(tiny_scene, "gaussians-nope")
    with pytest.raises(InvalidInputError):
        jitter_means(GaussianSplats(np.zeros((1, 3)), [[1, 0, 0, 0]], [[1, 1, 1]], [0.5], np.zeros((1, 1, 3))), -1.0)
