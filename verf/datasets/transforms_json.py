"""instant-ngp / nerfstudio ``transforms.json`` captures.

Poses (``transform_matrix``) are camera-to-world with OpenGL camera axes
[right, up, back]; they become OpenCV ``world_from_cam`` with
:func:`verf.poses.opengl_to_opencv`. Units are the file's own (no scale, no
recentring; instant-ngp's ``scale``/``offset``/``aabb_scale`` are viewer
settings and are ignored).

Intrinsics come from the top level, overridden per frame: ``fl_x``/``fl_y``
(or ``camera_angle_x``/``camera_angle_y``), ``cx``/``cy`` (default: image
centre), ``w``/``h`` (default: the image size). Both programs put pixel centres
at half-integers (the top-left pixel centre is (0.5, 0.5)), so the principal
point moves by -0.5 into OpenCV's convention. OpenCV distortion
(``k1, k2, k3, k4, p1, p2``, ``camera_model`` OPENCV or OPENCV_FISHEYE) is
removed by undistorting each image onto a pinhole camera with the same K.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import cv2
import numpy as np

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages, every, read_image, resize_image
from verf.datasets.llff import COLMAP_TO_OPENCV_PIXEL
from verf.errors import DatasetError, InvalidInputError
from verf.poses import check_pose, nearest_rotation, opengl_to_opencv

_CAMERA_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                "k1", "k2", "k3", "k4", "p1", "p2", "camera_model")
_TRY_SUFFIXES = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".exr")


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"missing transforms file: {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot parse {path} as JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise DatasetError(f"{path} has no 'frames' list; expected an instant-ngp / nerfstudio transforms.json")
    return data


def _resolve_image(root: Path, file_path: str) -> Path | None:
    """The image file of a frame, trying common endings when the path has none (Blender scenes)."""
    p = (root / file_path).resolve()
    if p.is_file():
        return p
    for suffix in _TRY_SUFFIXES:
        q = p.with_name(p.name + suffix)
        if q.is_file():
            return q
    return None


def _camera(params: dict, width: int, height: int) -> tuple[Intrinsics, np.ndarray, bool]:
    """OpenCV intrinsics (at the image size), distortion coefficients and whether the model is fisheye."""
    w = float(params.get("w", width))
    h = float(params.get("h", height))
    fl_x = params.get("fl_x")
    if fl_x is None and "camera_angle_x" in params:
        fl_x = 0.5 * w / math.tan(0.5 * float(params["camera_angle_x"]))
    fl_y = params.get("fl_y")
    if fl_y is None and "camera_angle_y" in params and "fl_x" not in params:
        fl_y = 0.5 * h / math.tan(0.5 * float(params["camera_angle_y"]))
    if fl_x is None:
        raise DatasetError("transforms.json gives no focal length: set fl_x (and fl_y) or camera_angle_x")
    fl_y = fl_x if fl_y is None else fl_y
    cx = float(params.get("cx", w / 2.0)) + COLMAP_TO_OPENCV_PIXEL
    cy = float(params.get("cy", h / 2.0)) + COLMAP_TO_OPENCV_PIXEL
    K = Intrinsics(float(fl_x), float(fl_y), cx, cy, int(round(w)), int(round(h)))
    if (K.width, K.height) != (width, height):
        if abs(width / K.width - height / K.height) > 0.01 * width / K.width:
            raise DatasetError(f"image is {width}x{height} but the camera is {K.width}x{K.height} (other aspect ratio)")
        K = K.scaled(width, height)
    fisheye = str(params.get("camera_model", "OPENCV")).upper() == "OPENCV_FISHEYE"
    if fisheye:
        dist = np.array([params.get(k, 0.0) for k in ("k1", "k2", "k3", "k4")], dtype=np.float64)
    else:
        dist = np.array([params.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], dtype=np.float64)
    return K, dist, fisheye


def undistort(image: np.ndarray, K: Intrinsics, dist: np.ndarray, fisheye: bool = False) -> np.ndarray:
    """Resample a distorted float32 (H, W, 3) image onto the pinhole camera with the same K.

    ``dist`` is OpenCV's (k1, k2, p1, p2, k3), or (k1, k2, k3, k4) when ``fisheye``.
    OpenCV pixel centres; out-of-image samples replicate the border.
    """
    if not np.any(dist):
        return image
    size = (K.width, K.height)
    if fisheye:
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K.K, dist, np.eye(3), K.K, size, cv2.CV_32FC1)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(K.K, dist, None, K.K, size, cv2.CV_32FC1)
    out = cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


def _pose(frame: dict, index: int, path: Path) -> np.ndarray:
    """OpenCV world_from_cam of one frame; a slightly non-orthonormal rotation is re-orthonormalised."""
    try:
        M = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{path}: frame {index} has no numeric 4x4 'transform_matrix'") from None
    if M.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(M)):
        raise DatasetError(f"{path}: frame {index} transform_matrix must be finite 4x4, got shape {M.shape}")
    T = opengl_to_opencv(M)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() < 1e-3 and np.linalg.det(R) > 0:
        T[:3, :3] = nearest_rotation(R)
    try:
        return check_pose(T, name=f"{path.name} frame {index}")
    except InvalidInputError as e:
        raise DatasetError(f"{e} (scaled or mirrored transform_matrix is not supported)") from None


def load_transforms_json(path_or_dir: str | Path, downscale: float = 1.0, stride: int = 1) -> PosedImages:
    """Load a ``transforms.json`` capture (file, or a folder holding one).

    Frames whose image file is missing are skipped with a warning that says how
    many. Images are undistorted at their stored size, then shrunk by
    ``downscale`` (2 halves width and height); intrinsics are scaled with them. With ``stride``, only every
    stride-th frame that has its image is read.
    """
    path = Path(path_or_dir)
    if path.is_dir():
        path = path / "transforms.json"
    data = _read_json(path)
    root = path.parent
    shared = {k: data[k] for k in _CAMERA_KEYS if k in data}
    if downscale <= 0:
        raise DatasetError(f"downscale must be positive, got {downscale}")
    present, missing = [], []
    for i, frame in enumerate(data["frames"]):
        file_path = frame.get("file_path") if isinstance(frame, dict) else None
        if not isinstance(file_path, str):
            raise DatasetError(f"{path}: frame {i} has no 'file_path' string")
        image_file = _resolve_image(root, file_path)
        if image_file is None:
            missing.append(file_path)
            continue
        present.append((frame, image_file, _pose(frame, i, path)))
    images, intrinsics, poses, names = [], [], [], []
    for frame, image_file, T in (present[i] for i in every(len(present), stride)):
        img = read_image(image_file)
        params = {**shared, **{k: frame[k] for k in _CAMERA_KEYS if k in frame}}
        K, dist, fisheye = _camera(params, img.shape[1], img.shape[0])
        img = undistort(img, K, dist, fisheye)
        if downscale != 1.0:
            w, h = max(8, round(K.width / downscale)), max(8, round(K.height / downscale))
            img, K = resize_image(img, w, h), K.scaled(w, h)
        images.append(img)
        intrinsics.append(K)
        poses.append(T)
        names.append(image_file.name)
    if missing:
        shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
        if not images:
            raise DatasetError(f"{path}: none of the {len(missing)} frames has its image file (e.g. {shown})")
        warnings.warn(
            f"{path}: {len(missing)} of {len(data['frames'])} frames skipped because their image file is missing "
            f"({shown})",
            stacklevel=2,
        )
    return PosedImages(
        name=root.name,
        images=images,
        intrinsics=intrinsics,
        world_from_cam=np.stack(poses),
        units="transforms.json world units (as stored, unscaled)",
        near_far=None,
        image_names=names,
        scale=1.0,
    )
