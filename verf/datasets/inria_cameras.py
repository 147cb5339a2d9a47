"""INRIA 3D Gaussian Splatting's ``cameras.json`` plus an image folder, as a posed-image dataset.

So that a user who trained a 3DGS can run ``verf evaluate --dataset`` on their own capture
with their own ``.ply``. The reference trainer writes ``cameras.json`` into the model folder
(``utils/camera_utils.py::camera_to_JSON``); each entry is::

    {"id", "img_name", "width", "height", "position": [3], "rotation": [[3] x 3], "fx", "fy"}

Conventions (converted once, here):

- ``position`` is the camera centre in the world and ``rotation`` is the camera-to-world
  rotation, in the COLMAP / OpenCV camera frame (x right, y down, z forward); INRIA's
  code names that matrix ``W2C`` although it is ``inv(world_to_view)``. So
  ``world_from_cam = [[rotation, position], [0, 0, 0, 1]]`` with no axis flip.
- ``fx`` and ``fy`` are given in pixels at ``width`` x ``height``; the principal point is
  the image centre. In verf's OpenCV pixel convention (0 is the centre of the first
  pixel) that is ``cx = (width - 1) / 2``, ``cy = (height - 1) / 2`` (COLMAP's ``W / 2``
  with its pixel centres at +0.5).
- Images are found by ``img_name`` (no suffix) in the image folder (default: ``images/``
  beside ``cameras.json``, else the folder itself). An image stored at another size than
  ``width`` x ``height`` (INRIA's ``-r`` downscaling) gets its intrinsics scaled.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.datasets.base import IMAGE_SUFFIXES, PosedImages, every
from verf.errors import DatasetError, InvalidInputError
from verf.io import read_image
from verf.poses import check_pose


def inria_intrinsics(entry: dict, where: str) -> Intrinsics:
    try:
        w, h = int(entry["width"]), int(entry["height"])
        fx, fy = float(entry["fx"]), float(entry["fy"])
        return Intrinsics(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
    except KeyError as e:
        raise DatasetError(f"{where}: missing key {e} (an INRIA camera has width, height, fx, fy)") from None
    except (TypeError, ValueError, InvalidInputError) as e:
        raise DatasetError(f"{where}: bad camera values ({e})") from None


def inria_world_from_cam(entry: dict, where: str) -> np.ndarray:
    try:
        R = np.asarray(entry["rotation"], dtype=np.float64)
        c = np.asarray(entry["position"], dtype=np.float64)
    except KeyError as e:
        raise DatasetError(f"{where}: missing key {e} (an INRIA camera has position and rotation)") from None
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: position / rotation are not numbers") from None
    if R.shape != (3, 3) or c.shape != (3,):
        raise DatasetError(f"{where}: rotation must be 3x3 and position 3 numbers, got {R.shape} and {c.shape}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    try:
        return check_pose(T, where)
    except InvalidInputError as e:
        raise DatasetError(str(e)) from None


def _find_image(folder: Path, name: str) -> Path | None:
    p = folder / name
    if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
        return p
    for suf in IMAGE_SUFFIXES:
        for q in (folder / (name + suf), folder / (name + suf.upper())):
            if q.is_file():
                return q
    return None


def load_inria_cameras(path: str | Path, images_dir: str | Path | None = None, stride: int = 1) -> PosedImages:
    """A ``cameras.json`` (file or its folder) and its images -> :class:`PosedImages` (OpenCV frame); with ``stride``,
    only every stride-th camera that has its image is read."""
    p = Path(path)
    if p.is_dir():
        p = p / "cameras.json"
    if not p.is_file():
        raise DatasetError(f"INRIA cameras file not found: {p}")
    try:
        entries = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p} is not valid JSON: {e}") from None
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise DatasetError(f"{p}: expected a non-empty list of camera objects (INRIA's cameras.json)")
    if images_dir is None:
        images_dir = p.parent / "images" if (p.parent / "images").is_dir() else p.parent
    folder = Path(images_dir)
    present, missing = [], []
    for i, e in enumerate(sorted(entries, key=lambda e: (e.get("id", 0), str(e.get("img_name", ""))))):
        where = f"{p} camera {i} ({e.get('img_name', '?')})"
        name = e.get("img_name")
        if not isinstance(name, str):
            raise DatasetError(f"{where}: no 'img_name' string")
        K = inria_intrinsics(e, where)
        T = inria_world_from_cam(e, where)
        f = _find_image(folder, name)
        if f is None:
            missing.append(name)
            continue
        present.append((K, T, f))
    images, intrinsics, poses, names = [], [], [], []
    for K, T, f in (present[i] for i in every(len(present), stride)):
        img = read_image(f)
        if img.shape[:2] != K.shape:
            K = K.scaled(img.shape[1], img.shape[0])
        images.append(img)
        intrinsics.append(K)
        poses.append(T)
        names.append(f.name)
    if not images:
        raise DatasetError(f"{p}: none of the {len(missing)} cameras has its image in {folder} (e.g. {missing[:3]})")
    if missing:
        warnings.warn(f"{p}: {len(missing)} cameras have no image in {folder} and were skipped (e.g. {missing[:3]})")
    return PosedImages(name=p.parent.name, images=images, intrinsics=intrinsics, world_from_cam=np.stack(poses),
                       units="3DGS scene units", image_names=names)
