"""verf map-check: image quality, reliability around the views, the capture's geometry, and its sentence."""

import json

import numpy as np
import pytest

from verf.errors import InvalidInputError
from helpers import shared_data_dir

from verf.evaluation.map_check import capture_geometry


def _circle(n: int, spread_deg: float) -> np.ndarray:
    """Cameras on a circle looking at its centre, over ``spread_deg`` degrees of arc."""
    out = []
    for a in np.radians(np.linspace(0, spread_deg, n)):
        c = np.array([np.sin(a), 0.0, -np.cos(a)]) * 3.0
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = c
        out.append(T)
    return np.stack(out)


def test_capture_geometry_tells_forward_facing_from_all_round():
    narrow = capture_geometry(_circle(10, 20.0))
    assert narrow.forward_facing and narrow.sentence() is None and narrow.max_view_angle_deg == pytest.approx(10, abs=0.5)
    around = capture_geometry(_circle(36, 350.0))
    assert not around.forward_facing and "not forward-facing" in around.sentence()


def test_capture_geometry_of_the_real_captures():
    root = shared_data_dir()
    if root is None:
        pytest.skip("shared data not present")
    from verf.datasets import load_dataset

    assert capture_geometry(load_dataset(root / "llff" / "fern").world_from_cam).forward_facing


def test_the_built_in_room_is_not_forward_facing():
    from verf.scenes.room import room_trajectory

    assert not capture_geometry(room_trajectory(120, np.random.default_rng(0))).forward_facing  # it circles a table


@pytest.mark.slow
def test_map_check_on_a_quick_fern_map(tmp_path):
    root = shared_data_dir()
    if root is None:
        pytest.skip("shared data not present")
    from verf.datasets import load_dataset
    from verf.evaluation.map_check import check_map
    from verf.maps.mpi import load_mpi
    from verf.maps.mpi_fit import MPIFitConfig, fit_mpi

    fern = root / "llff" / "fern"
    ds = load_dataset(fern)
    path = tmp_path / "fern.pt"
    fit_mpi(ds, MPIFitConfig(steps=40, minutes=None, batch_rays=4096), path, progress=False)
    mpi = load_mpi(path)
    rel = mpi.reliability(ds.intrinsics[0], ds.world_from_cam[1])  # a training camera: 0 baselines from it
    assert rel["train_distance_baselines"] == pytest.approx(0.0, abs=1e-9) and rel["ref_distance_baselines"] > 0
    result = check_map(path, fern, tmp_path / "check", epsilon=0.05, distances=(0.0, 2.0), per_view=1)
    saved = json.loads((tmp_path / "check" / "map_check.json").read_text())
    assert (tmp_path / "check" / "map_check.png").stat().st_size > 0
    assert saved["views"] == [0, 8, 16] and len(saved["per_view"]) == 3
    assert all(5 < q["psnr"] < 40 and -1 <= q["ssim"] <= 1 for q in saved["per_view"])
    assert set(saved["reliability_pass_fraction"]) == {"0", "2"}
    assert result["sentence"].startswith("this map")
    assert all("train_distance_baselines" in c for c in saved["checks"] if c["why"] is None)
    small = check_map(path, fern, tmp_path / "small", epsilon=0.05, distances=(0.0,), per_view=1, max_side=252)
    assert small["image_size"] == [252, 189] and small["views"] == [0, 8, 16] and small["max_side"] == 252
    assert abs(small["heldout_psnr"] - result["heldout_psnr"]) < 3.0  # the same map, seen smaller
    few = check_map(path, fern, tmp_path / "few", epsilon=0.05, distances=(0.0,), per_view=1, max_side=252, max_views=2)
    assert few["views"] == [0, 8, 16] and len(few["per_view"]) == 3  # PSNR at every held-out view
    assert few["reliability_views"] == [0, 16] and sorted({c["view"] for c in few["checks"]}) == [0, 16]
    with pytest.raises(InvalidInputError):
        check_map(path, fern, tmp_path / "none", max_views=0)
