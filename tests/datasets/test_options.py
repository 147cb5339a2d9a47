"""``--data.*``: one reading of a dataset for every command (stride, TUM RGB-D pairing, COLMAP's images folder)."""

from pathlib import Path

import pytest

from verf.cli import main
from verf.datasets.options import DatasetOptions, read_dataset
from verf.errors import InvalidInputError

from test_tum_rgbd import write_folder


def test_a_tum_folder_is_read_at_the_stride_and_its_options_reach_the_reader(tmp_path):
    info = write_folder(tmp_path / "run", n=20)
    ds = read_dataset(tmp_path / "run", DatasetOptions(stride=4))
    assert len(ds) == 5 and list(ds.timestamps) == pytest.approx(info["rgb_t"][::4])
    (tmp_path / "run" / "intrinsics.json").rename(tmp_path / "cam.json")
    ds = read_dataset(tmp_path / "run", DatasetOptions(intrinsics=tmp_path / "cam.json", depth_scale=2500.0))
    assert ds.depths[0][10, 10] == pytest.approx(2 * 5050 / 5000)  # 2500 per metre: twice the depth


def test_options_a_format_does_not_take_are_refused_not_ignored(tmp_path):
    from verf.scenes import build_scene
    from verf.scenes.export import export_colmap

    folder = export_colmap(build_scene("tiny"), tmp_path / "colmap", n_images=6, n_points=100)
    with pytest.raises(InvalidInputError, match="--data.trajectory only apply to a TUM RGB-D folder"):
        read_dataset(folder, DatasetOptions(trajectory=tmp_path / "gt.txt"))
    assert len(read_dataset(folder, DatasetOptions(stride=2))) == 3
    write_folder(tmp_path / "run", n=4)
    with pytest.raises(InvalidInputError, match="--data.images is for a COLMAP model"):
        read_dataset(tmp_path / "run", DatasetOptions(images=folder / "images"))
    with pytest.raises(InvalidInputError, match="stride"):
        DatasetOptions(stride=0)


def test_data_options_without_a_dataset_are_refused(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "out"), "--data.stride", "2"]) == 1
    assert "--data.* options say how --dataset is read" in capsys.readouterr().err


def test_the_command_line_prints_verf_warnings_as_one_plain_line():
    """The CLI's warning format: a dropped-frame count from verf's readers is one 'verf: warning:' line; another
    library's warning keeps Python's form."""
    from verf.cli import _format_warning

    line = _format_warning(UserWarning("run: dropped 3 of 20 colour frames"), UserWarning,
                           str(Path(__file__).resolve().parents[2] / "verf" / "datasets" / "options.py"), 70)
    assert line == "verf: warning: run: dropped 3 of 20 colour frames\n"
    other = _format_warning(UserWarning("x"), UserWarning, "/usr/lib/python3/site-packages/torch/nn.py", 3)
    assert other.startswith("/usr/lib/python3/site-packages/torch/nn.py:3: UserWarning")




def _strided_formats(tmp_path):
    """(folder, its image files in the reader's order) for a COLMAP model that verf wrote and a copy of LLFF fern."""
    import shutil

    from verf.scenes import build_scene
    from verf.scenes.export import export_colmap

    from helpers import shared_data_dir

    colmap = export_colmap(build_scene("tiny"), tmp_path / "colmap", n_images=7, n_points=100)
    out = [(colmap, sorted((colmap / "images").iterdir()))]
    shared = shared_data_dir()
    if shared is not None and (shared / "llff" / "fern").is_dir():
        fern = tmp_path / "fern"
        shutil.copytree(shared / "llff" / "fern", fern)
        out.append((fern, sorted((fern / "images_8").iterdir())))
    return out


def test_every_format_reads_only_the_frames_at_the_stride(tmp_path):
    """--data.stride picks the frames before any image is read, in every format, not only a TUM folder's: the
    strided read is the full read's every 3rd frame, and an unreadable photo between them is never opened."""
    import numpy as np

    from verf.errors import DatasetError

    for folder, files in _strided_formats(tmp_path):
        full = read_dataset(folder)
        ds = read_dataset(folder, DatasetOptions(stride=3))
        assert ds.image_names == full.image_names[::3] and len(ds) == len(files[::3])
        np.testing.assert_allclose(ds.world_from_cam, np.asarray(full.world_from_cam)[::3])
        np.testing.assert_array_equal(ds.images[1], full.images[3])
        if full.near_far is not None:
            np.testing.assert_allclose(ds.near_far, np.asarray(full.near_far)[::3])
        assert ds.intrinsics == full.intrinsics[::3] and getattr(ds, "scale", 1.0) == getattr(full, "scale", 1.0)
        files[1].write_bytes(b"not an image")  # skipped at stride 3
        assert read_dataset(folder, DatasetOptions(stride=3)).image_names == ds.image_names
        with pytest.raises(DatasetError, match=files[1].name):
            read_dataset(folder)
