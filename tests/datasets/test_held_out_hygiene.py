"""A map records the views it was fitted on, and a held-out evaluation refuses one that saw them."""

import pytest

from verf.errors import DatasetError
from verf.maps.mpi_fit import MPIFitConfig, fit_mpi

from helpers import shared_data_dir


@pytest.fixture(scope="module")
def fern():
    data = shared_data_dir()
    if data is None or not (data / "llff" / "fern").is_dir():
        pytest.skip("shared LLFF data not available")
    from verf.datasets import load_dataset

    return data / "llff" / "fern", load_dataset(data / "llff" / "fern")


def _quick_fit(ds, path, train):
    cfg = MPIFitConfig(planes=4, color_groups=2, steps=2, minutes=None, batch_rays=256, upsample_at=(), device="cpu",
                       texture_scale=0.1, max_texture_factor=1.0,
                       checkpoint_every_s=1e9)
    fit_mpi(ds, cfg, path, train_indices=train, progress=False)


def test_held_out_evaluation_refuses_a_map_fitted_on_held_out_views(fern, tmp_path):
    from verf.datasets.evaluation import photo_source
    from verf.maps.mpi import load_mpi

    folder, ds = fern
    leaky = tmp_path / "all_views.pt"
    _quick_fit(ds, leaky, list(range(len(ds))))
    assert load_mpi(leaky, device="cpu").meta["train_indices"] == list(range(len(ds)))
    with pytest.raises(DatasetError, match=r"was fitted on \d+ of the held-out views \(0 \(image000\.png\)"):
        photo_source(folder, leaky, "held-out")
    photo_source(folder, leaky, "train")  # the train protocol is what such a map is for

    clean = tmp_path / "train_views.pt"
    _quick_fit(ds, clean, ds.train_indices())
    src, views = photo_source(folder, clean, "held-out")
    assert views == list(ds.held_out_indices()) and "sha256" in src.notes


def test_a_gaussian_map_is_checked_against_the_views_its_fit_json_records(tmp_path, capsys):
    """``verf map-fit`` writes a Gaussian map's training views to MAP.fit.json, not into the .ply: the held-out
    evaluation reads them there, refuses a map fitted on its held-out views, and warns when there is no record."""
    import json

    import numpy as np

    from verf.datasets import load_dataset
    from verf.datasets.evaluation import photo_source
    from verf.maps.gaussians import GaussianSplats, save_ply
    from verf.scenes import build_scene
    from verf.scenes.export import export_colmap

    folder = export_colmap(build_scene("tiny"), tmp_path / "tiny_colmap", n_images=9, n_points=300)
    ds = load_dataset(folder)
    rng = np.random.default_rng(0)
    n = 50
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    splats = GaussianSplats(rng.normal(size=(n, 3)), q, np.full((n, 3), 0.05), np.full(n, 0.5), rng.normal(size=(n, 1, 3)))
    map_path = tmp_path / "map.ply"
    save_ply(splats, map_path)
    info = tmp_path / "map.ply.fit.json"

    photo_source(folder, map_path, "held-out")
    assert "does not record the views" in capsys.readouterr().err
    info.write_text(json.dumps({"train_indices": list(range(len(ds)))}))
    with pytest.raises(DatasetError, match=r"was fitted on 2 of the held-out views \(0 \(.*\), 8 \("):
        photo_source(folder, map_path, "held-out")
    info.write_text(json.dumps({"train_indices": [int(i) for i in ds.train_indices()]}))
    _, views = photo_source(folder, map_path, "held-out")
    assert views == [0, 8] and "does not record" not in capsys.readouterr().err


def test_held_out_views_are_matched_by_name_across_strides(tmp_path):
    """A map fitted on every 2nd frame (``--data.stride 2``) of 11 holds out frame 0 only; read at stride 1 the
    held-out views are 0 and 8, and frame 8 was a training frame (index 4 at stride 2). Indices cannot tell (index 4
    is not held out at either stride); the names map-fit records can."""
    import json

    import numpy as np

    from verf.datasets.evaluation import photo_source, record_fitted_names
    from verf.datasets.options import DatasetOptions, read_dataset
    from verf.maps.gaussians import GaussianSplats, save_ply
    from verf.scenes import build_scene
    from verf.scenes.export import export_colmap

    folder = export_colmap(build_scene("tiny"), tmp_path / "tiny_colmap", n_images=11, n_points=300)
    strided = read_dataset(folder, DatasetOptions(stride=2))
    assert len(strided) == 6 and list(strided.held_out_indices()) == [0]
    n = 50
    rng = np.random.default_rng(0)
    splats = GaussianSplats(rng.normal(size=(n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.full((n, 3), 0.05),
                            np.full(n, 0.5), rng.normal(size=(n, 1, 3)))
    map_path = tmp_path / "map.ply"
    save_ply(splats, map_path)
    train = strided.train_indices()
    (tmp_path / "map.ply.fit.json").write_text(json.dumps({"train_indices": [int(i) for i in train]}))
    record_fitted_names(map_path, [strided.image_names[i] for i in train])
    assert json.loads((tmp_path / "map.ply.fit.json").read_text())["train_names"][0] == strided.image_names[1]

    _, views = photo_source(folder, map_path, "held-out", options=DatasetOptions(stride=2))
    assert views == [0]
    whole = read_dataset(folder)
    with pytest.raises(DatasetError, match=rf"fitted on 1 of the held-out views \(8 \({whole.image_names[8]}\)\)"):
        photo_source(folder, map_path, "held-out")
