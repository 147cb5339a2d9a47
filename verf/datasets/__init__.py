"""Posed image datasets, converted once into verf's conventions (OpenCV frames, pixel centres).

``load_dataset(path)`` picks the loader from the files it finds:

- a ``.json`` file, or a folder with ``transforms.json``: :func:`load_transforms_json`;
- a folder with ``poses_bounds.npy`` and ``images_{factor}/``: :func:`load_llff`;
- a folder with ``nex_poses_bounds_in_llff_frame.npy`` and ``images_nex/``: :func:`load_nex`;
- a COLMAP model folder, or a scene folder with ``sparse/0`` (images in ``images/``): :func:`load_colmap`;
- a TUM RGB-D folder with ``rgb.txt`` and ``depth.txt``: :func:`load_tum_rgbd` (depth in ``PosedImages.depths``).
"""

from verf.datasets.base import PosedImages, read_image
from verf.datasets.colmap import colmap_points, load_colmap
from verf.datasets.detect import detect_format, load_dataset
from verf.datasets.llff import load_llff, load_nex, nerf_scale, read_poses_bounds
from verf.datasets.transforms_json import load_transforms_json
from verf.datasets.tum_rgbd import load_tum_rgbd

__all__ = [
    "PosedImages",
    "colmap_points",
    "detect_format",
    "load_colmap",
    "load_dataset",
    "load_llff",
    "load_nex",
    "load_transforms_json",
    "load_tum_rgbd",
    "nerf_scale",
    "read_image",
    "read_poses_bounds",
]
