"""Format detection for :func:`load_dataset`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from verf.datasets.base import PosedImages
from verf.datasets.llff import load_llff, load_nex
from verf.datasets.transforms_json import load_transforms_json
from verf.errors import DatasetError


def detect_format(path: str | Path, factor: int = 8) -> str:
    """``"transforms_json"``, ``"inria_cameras"``, ``"llff"``, ``"nex"``, ``"colmap"`` or ``"tum_rgbd"`` for a
    dataset path; DatasetError if none fits.

    A scene with both the LLFF ``images_{factor}`` and ``images_nex`` is read as LLFF; an LLFF scene that keeps
    its ``sparse/0`` is read as LLFF too. COLMAP: a model folder (cameras, images, points3D as .bin or .txt)
    or a folder with one under ``sparse/0`` or ``sparse``. TUM RGB-D: a folder with rgb.txt and depth.txt.
    """
    p = Path(path)
    if p.is_file() and p.name == "cameras.json":
        return "inria_cameras"
    if p.is_file() and p.suffix.lower() == ".json":
        return "transforms_json"
    if not p.is_dir():
        raise DatasetError(f"dataset path {p} does not exist")
    if (p / "transforms.json").is_file():
        return "transforms_json"
    if (p / "cameras.json").is_file():
        return "inria_cameras"
    llff_images = p / ("images" if factor in (None, 1) else f"images_{factor}")
    if (p / "poses_bounds.npy").is_file() and llff_images.is_dir():
        return "llff"
    if (p / "nex_poses_bounds_in_llff_frame.npy").is_file() and (p / "images_nex").is_dir():
        return "nex"
    from verf.datasets.colmap import is_model_dir
    from verf.datasets.tum_rgbd import is_tum_rgbd_dir

    if any(is_model_dir(q) for q in (p, p / "sparse" / "0", p / "sparse")):
        return "colmap"
    if is_tum_rgbd_dir(p):
        return "tum_rgbd"
    found = sorted(q.name for q in p.iterdir())[:10]
    raise DatasetError(
        f"cannot tell the dataset format of {p} (found {found}); expected transforms.json, "
        f"poses_bounds.npy with {llff_images.name}/, nex_poses_bounds_in_llff_frame.npy with images_nex/, "
        "a COLMAP model (cameras, images, points3D .bin/.txt, or sparse/0/), or rgb.txt with depth.txt (TUM RGB-D)"
    )


def load_dataset(path: str | Path, **kwargs: Any) -> PosedImages:
    """Load any supported dataset; keyword arguments go to the chosen loader."""
    fmt = detect_format(path, factor=kwargs.get("factor", 8))
    if fmt == "transforms_json":
        return load_transforms_json(path, **kwargs)
    if fmt == "inria_cameras":
        from verf.datasets.inria_cameras import load_inria_cameras

        return load_inria_cameras(path, **{k: v for k, v in kwargs.items() if k in ("images_dir", "stride")})
    if fmt == "llff":
        return load_llff(path, **kwargs)
    if fmt == "colmap":
        from verf.datasets.colmap import load_colmap

        return load_colmap(path, **{k: v for k, v in kwargs.items() if k in ("images_dir", "stride")})
    if fmt == "tum_rgbd":
        from verf.datasets.tum_rgbd import load_tum_rgbd

        return load_tum_rgbd(path, **{k: v for k, v in kwargs.items() if k in _TUM_RGBD_OPTIONS})
    return load_nex(path, **kwargs)


_TUM_RGBD_OPTIONS = ("trajectory", "intrinsics", "depth_scale", "stride", "max_time_diff", "skip_unmatched")
