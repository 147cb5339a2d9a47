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
    with pytest.raises(DatasetError, match="was fitted on views"):
        photo_source(folder, leaky, "held-out")
    photo_source(folder, leaky, "train")  # the train protocol is what such a map is for

    clean = tmp_path / "train_views.pt"
    _quick_fit(ds, clean, ds.train_indices())
    src, views = photo_source(folder, clean, "held-out")
    assert views == list(ds.held_out_indices()) and "sha256" in src.notes
