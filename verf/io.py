"""Reading a check's inputs from files: images, poses, intrinsics, maps."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.errors import InvalidImageError, InvalidInputError, MapLoadError
from verf.maps.base import SceneMap
from verf.poses import check_pose


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image file -> float32 RGB (H, W, 3) in [0, 1]."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise InvalidImageError(f"image file not found: {p}")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise InvalidImageError(f"cannot decode image {p}: not an image file, or it is truncated")
    if raw.ndim == 2:
        raw = cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
    if raw.shape[2] == 4:
        raw = raw[:, :, :3]
    rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
    return (rgb.astype(np.float32) / scale).clip(0, 1)


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    import cv2

    u8 = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if not cv2.imwrite(str(path), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {path}")


def read_pose(path_or_text: str) -> np.ndarray:
    """A 4x4 world_from_cam from a .json ({"world_from_cam": [[...]]} or a nested list) or a text file of 16 numbers."""
    p = Path(path_or_text)
    if not p.is_file():
        raise InvalidInputError(f"pose file not found: {p}")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json":
            obj = json.loads(text)
            if isinstance(obj, dict):
                obj = obj.get("world_from_cam", obj.get("pose"))
            M = np.asarray(obj, dtype=np.float64)
        else:
            M = np.asarray([float(x) for x in text.replace(",", " ").split()], dtype=np.float64)
    except (ValueError, TypeError, json.JSONDecodeError) as e:
        raise InvalidInputError(f"cannot parse pose file {p}: {e}") from None
    if M.size == 12:
        M = np.vstack([M.reshape(3, 4), [0, 0, 0, 1]])
    if M.size != 16:
        raise InvalidInputError(f"pose file {p} must hold a 4x4 (or 3x4) matrix, found {M.size} numbers")
    return check_pose(M.reshape(4, 4), f"pose in {p}")


def read_intrinsics(spec: str) -> Intrinsics:
    """Intrinsics from a JSON file {fx, fy, cx, cy, width, height} or the string 'fx,fy,cx,cy,width,height'."""
    p = Path(spec)
    if p.is_file():
        try:
            return Intrinsics.from_dict(json.loads(p.read_text()))
        except json.JSONDecodeError as e:
            raise InvalidInputError(f"intrinsics file {p} is not valid JSON: {e}") from None
    parts = spec.split(",")
    if len(parts) != 6:
        raise InvalidInputError(
            f"intrinsics {spec!r}: give a JSON file or 'fx,fy,cx,cy,width,height' (6 comma-separated numbers)")
    try:
        fx, fy, cx, cy, w, h = (float(x) for x in parts)
    except ValueError:
        raise InvalidInputError(f"intrinsics {spec!r}: all six values must be numbers") from None
    return Intrinsics(fx, fy, cx, cy, int(w), int(h))


def load_map(spec: str) -> SceneMap:
    """A map from a file (.npz textured mesh, .pt learned MPI) or 'builtin:NAME' (a built-in scene's map)."""
    if spec.startswith("builtin:"):
        from verf.scenes import build_scene

        return build_scene(spec.split(":", 1)[1]).map
    p = Path(spec)
    if not p.is_file():
        raise MapLoadError(f"map file not found: {p} (give a .npz mesh map, a .pt learned map, or builtin:room)")
    if p.suffix == ".npz":
        from verf.maps.mesh import MeshMap, load_mesh

        return MeshMap(load_mesh(p))
    if p.suffix in (".pt", ".pth"):
        from verf.maps.mpi import load_mpi

        return load_mpi(p)
    raise MapLoadError(f"unknown map format {p.suffix!r} for {p}; expected .npz (mesh) or .pt (learned MPI)")
