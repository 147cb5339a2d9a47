"""COLMAP reconstructions (``sparse/0`` and ``images/``), read with ``pycolmap``.

A model folder holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``) and, from
COLMAP 3.12 on, ``rigs`` and ``frames``; pycolmap reads all of these, including the older models
without rigs and frames. Only registered images (those with a pose) are loaded, sorted by name.

Frames. COLMAP stores ``cam_from_world`` with OpenCV's camera axes (x right, y down, z forward);
verf keeps it and inverts it to ``world_from_cam``. Units are the model's own (arbitrary scale,
``scale`` = 1); nothing is recentred.

Pixels. COLMAP's pixel (0, 0) is the top-left *corner* of the image, so a COLMAP principal point
``c`` is ``c - 0.5`` in verf's OpenCV pixel centres (:data:`~verf.datasets.llff.COLMAP_TO_OPENCV_PIXEL`).
The principal point is taken as COLMAP has it, never assumed centred.

Camera models. PINHOLE and SIMPLE_PINHOLE are used as they are. SIMPLE_RADIAL (k), RADIAL (k1, k2)
and OPENCV (k1, k2, p1, p2) are COLMAP's versions of OpenCV's radial-tangential model, so each
image is undistorted with OpenCV onto the pinhole camera with the same K (out-of-image samples
replicate the border). Other models are a DatasetError naming the file and the model.

Images may be stored at another size than the model's cameras (e.g. LLFF's ``images_8`` beside a
full-resolution model) if the aspect ratio is the same: the camera is scaled to the images.

``near_far`` per view are the 0.1 and 99.9 percentiles of the depths of the 3D points the view
observes (as LLFF's ``imgs2poses`` computes them); ``points`` and ``point_colors`` are the model's
3D points, for maps that start from them (see also :func:`colmap_points`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages, every, read_image
from verf.datasets.llff import COLMAP_TO_OPENCV_PIXEL
from verf.errors import DatasetError, InvalidInputError

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
"""COLMAP camera models verf reads (distortion is removed onto a pinhole camera with the same K)."""

MODEL_FILES = ("cameras", "images", "points3D")
"""The files every COLMAP model folder has, as ``.bin`` or ``.txt``."""

MIN_POINTS_FOR_BOUNDS = 10
"""A view that observes fewer 3D points takes its near/far bounds from all points in front of it."""


@dataclass(frozen=True)
class ColmapCamera:
    """A COLMAP camera in verf's terms: OpenCV pinhole intrinsics and OpenCV distortion (k1, k2, p1, p2, k3)."""

    intrinsics: Intrinsics
    dist: np.ndarray
    model: str


def is_model_dir(path: str | Path) -> bool:
    """True if ``path`` is a folder holding a COLMAP model (cameras, images and points3D as .bin or as .txt)."""
    p = Path(path)
    return p.is_dir() and any(all((p / f"{name}{ext}").is_file() for name in MODEL_FILES) for ext in (".bin", ".txt"))


def find_model_dir(path: str | Path) -> Path:
    """The model folder for ``path``: the folder itself, or its ``sparse/0`` or ``sparse``; else DatasetError."""
    p = Path(path)
    if not p.is_dir():
        raise DatasetError(f"COLMAP model folder {p} does not exist")
    for candidate in (p, p / "sparse" / "0", p / "sparse"):
        if is_model_dir(candidate):
            return candidate
    found = sorted(q.name for q in p.iterdir())[:10]
    raise DatasetError(
        f"{p} is not a COLMAP model (found {found}): a model folder holds cameras, images and points3D "
        "(.bin or .txt), or a scene folder has them under sparse/0"
    )


def _model_file(model_dir: Path, name: str) -> Path:
    """The file COLMAP reads for ``name`` (binary preferred, as pycolmap does)."""
    b = model_dir / f"{name}.bin"
    return b if b.is_file() else model_dir / f"{name}.txt"


def read_model(path: str | Path):
    """The ``pycolmap.Reconstruction`` of a model folder (or a scene folder with ``sparse/0``)."""
    import pycolmap

    model_dir = find_model_dir(path)
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(model_dir))
    except (ValueError, RuntimeError, OSError, IndexError) as e:  # pycolmap raises ValueError for a bad model
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise DatasetError(
            f"cannot read the COLMAP model in {model_dir}: {msg}; it must hold cameras, images and points3D "
            "(and rigs, frames from COLMAP 3.12 on) as COLMAP writes them"
        ) from None
    return rec, model_dir


def colmap_camera(camera, where: str) -> ColmapCamera:
    """A pycolmap camera as OpenCV intrinsics and distortion; DatasetError for a model verf does not read."""
    model = camera.model.name
    p = [float(v) for v in camera.params]
    if model not in SUPPORTED_MODELS:
        raise DatasetError(
            f"{where}: camera {camera.camera_id} has the COLMAP model {model}, which verf does not read; "
            f"supported: {', '.join(SUPPORTED_MODELS)} (undistort the model with `colmap image_undistorter` first)"
        )
    dist = np.zeros(5)
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_RADIAL":
        f, cx, cy, dist[0] = p
        fx = fy = f
    elif model == "RADIAL":
        f, cx, cy, dist[0], dist[1] = p
        fx = fy = f
    else:  # OPENCV: COLMAP's formula is OpenCV's with k3 = 0
        fx, fy, cx, cy, dist[0], dist[1], dist[2], dist[3] = p
    try:
        K = Intrinsics(fx, fy, cx + COLMAP_TO_OPENCV_PIXEL, cy + COLMAP_TO_OPENCV_PIXEL, camera.width, camera.height)
    except InvalidInputError as e:
        raise DatasetError(f"{where}: camera {camera.camera_id} ({model}): {e}") from None
    if not np.all(np.isfinite(dist)):
        raise DatasetError(f"{where}: camera {camera.camera_id} ({model}) has non-finite distortion parameters")
    return ColmapCamera(K, dist, model)


def colmap_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The 3D points of a COLMAP model: (M, 3) float64 xyz in the model's world frame and units, (M, 3) float32
    RGB in [0, 1]."""
    rec, _ = read_model(path)
    return _points(rec)


def _points(rec) -> tuple[np.ndarray, np.ndarray]:
    pts = [rec.points3D[pid] for pid in rec.points3D]
    xyz = np.array([q.xyz for q in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([q.color for q in pts], dtype=np.float32).reshape(-1, 3) / 255.0
    return xyz, rgb


def colmap_poses(path: str | Path) -> tuple[list[str], np.ndarray, list[ColmapCamera]]:
    """Registered image names (sorted), their (N, 4, 4) OpenCV world_from_cam and cameras, without reading images."""
    rec, model_dir = read_model(path)
    names, poses, cams = _registered(rec, model_dir)
    return names, poses, cams


def _registered(rec, model_dir: Path) -> tuple[list[str], np.ndarray, list[ColmapCamera]]:
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise DatasetError(f"the COLMAP model in {model_dir} has no registered images (no image has a pose)")
    where = str(_model_file(model_dir, "cameras"))
    cams: dict[int, ColmapCamera] = {}
    poses = []
    for im in images:
        if im.camera_id not in cams:
            cams[im.camera_id] = colmap_camera(rec.cameras[im.camera_id], where)
        T = np.eye(4)
        T[:3, :] = im.cam_from_world().matrix()
        poses.append(np.linalg.inv(T))
    return [im.name for im in images], np.stack(poses), [cams[im.camera_id] for im in images]


def _near_far(rec, images: list, poses: np.ndarray, xyz_all: np.ndarray) -> np.ndarray | None:
    """Per view 0.1 / 99.9 percentile depth of its observed points (all points in front when it sees few)."""
    row = {pid: k for k, pid in enumerate(rec.points3D)}  # the order of _points(rec)
    out = []
    for im, T in zip(images, poses):
        rows = [row[p.point3D_id] for p in im.points2D if p.has_point3D()]
        xyz = xyz_all[rows] if rows else xyz_all
        z = (xyz - T[:3, 3]) @ T[:3, 2]
        z = z[z > 0]
        if len(z) < MIN_POINTS_FOR_BOUNDS:
            z = (xyz_all - T[:3, 3]) @ T[:3, 2]
            z = z[z > 0]
        if len(z) < MIN_POINTS_FOR_BOUNDS:
            return None
        out.append(np.percentile(z, [0.1, 99.9]))
    return np.array(out)


def default_images_dir(model_dir: Path) -> Path:
    """``images/`` beside the model: for ``scene/sparse/0`` that is ``scene/images``, for ``scene/sparse``
    ``scene/images``, for a bare model folder ``model/images`` or ``model/../images``."""
    for parent in (model_dir, model_dir.parent, model_dir.parent.parent):
        if (parent / "images").is_dir():
            return parent / "images"
    return model_dir.parent.parent / "images"


def _scene_name(model_dir: Path) -> str:
    """``scene`` for ``scene/sparse/0`` or ``scene/sparse``, else the model folder's name."""
    if model_dir.parent.name == "sparse":
        return model_dir.parent.parent.name or model_dir.name
    if model_dir.name == "sparse":
        return model_dir.parent.name or model_dir.name
    return model_dir.name


def load_colmap(path: str | Path, images_dir: str | Path | None = None, stride: int = 1) -> PosedImages:
    """Load a COLMAP model with its images (see the module docstring for frames, pixels and camera models).

    ``path`` is a model folder (``sparse/0``, binary or text) or a scene folder with ``sparse/0``;
    ``images_dir`` is where the image names of the model are found (default: ``images/`` beside the
    model, :func:`default_images_dir`); with ``stride``, only every stride-th registered image (by name) is read.
    """
    from verf.datasets.transforms_json import undistort

    rec, model_dir = read_model(path)
    names, poses, cams = _registered(rec, model_dir)
    xyz, rgb = _points(rec)
    by_name = {im.name: im for im in rec.images.values()}
    near_far = _near_far(rec, [by_name[n] for n in names], poses, xyz)  # of every image: the same under any stride
    keep = every(len(names), stride)
    names, poses, cams = [names[i] for i in keep], poses[keep], [cams[i] for i in keep]
    near_far = None if near_far is None else near_far[keep]
    img_dir = Path(images_dir) if images_dir is not None else default_images_dir(model_dir)
    if not img_dir.is_dir():
        raise DatasetError(
            f"image folder {img_dir} for the COLMAP model in {model_dir} does not exist; put the images in "
            "images/ beside the model's sparse/ folder or pass the folder (images_dir)"
        )
    images, intrinsics = [], []
    for name, cam in zip(names, cams):
        f = img_dir / name
        if not f.is_file():
            raise DatasetError(
                f"image {name} of the COLMAP model in {model_dir} is not in {img_dir} ({f} does not exist)"
            )
        img = read_image(f)
        h, w = img.shape[:2]
        K = cam.intrinsics
        if (w, h) != (K.width, K.height):
            if abs(w / K.width - h / K.height) > 0.01 * (w / K.width):
                raise DatasetError(
                    f"{f} is {w}x{h} but its COLMAP camera ({cam.model}) is {K.width}x{K.height}, another aspect "
                    "ratio: the images do not belong to this model"
                )
            K = K.scaled(w, h)  # distortion coefficients act on normalised coordinates: unchanged by a resize
        images.append(undistort(img, K, cam.dist))
        intrinsics.append(K)
    return PosedImages(
        name=_scene_name(model_dir),
        images=images,
        intrinsics=intrinsics,
        world_from_cam=poses,
        units="COLMAP model units (arbitrary scale)",
        near_far=near_far,
        image_names=list(names),
        points=xyz,
        point_colors=rgb,
    )


def write_colmap(
    model_dir: str | Path,
    image_names: list[str],
    world_from_cam: np.ndarray,
    intrinsics: list[Intrinsics],
    points: np.ndarray | None = None,
    point_colors: np.ndarray | None = None,
    observations: list[list[tuple[int, float, float]]] | None = None,
    text: bool = False,
) -> Path:
    """Write a COLMAP model with pycolmap (binary, or text with ``text``): one PINHOLE camera per distinct
    intrinsics, a trivial rig and frame per image, and optional 3D points.

    ``intrinsics`` are verf's (OpenCV pixel centres) and become COLMAP's with +0.5; ``observations[j]`` lists
    (image index, u, v) in OpenCV pixels where point j is seen (its track); ``point_colors`` are RGB in [0, 1].
    """
    import pycolmap

    out = Path(model_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = np.asarray(world_from_cam, dtype=np.float64)
    n = len(image_names)
    if poses.shape != (n, 4, 4) or len(intrinsics) != n:
        raise InvalidInputError(f"write_colmap needs one pose and one camera per image: {n} names, poses "
                                f"{poses.shape}, {len(intrinsics)} intrinsics")
    rec = pycolmap.Reconstruction()
    cam_ids: dict[Intrinsics, int] = {}
    for K in intrinsics:
        if K not in cam_ids:
            cam_ids[K] = len(cam_ids) + 1
            params = [K.fx, K.fy, K.cx - COLMAP_TO_OPENCV_PIXEL, K.cy - COLMAP_TO_OPENCV_PIXEL]
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=K.width, height=K.height,
                                                            params=params, camera_id=cam_ids[K]))
    keypoints: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    tracks: list[list[tuple[int, int]]] = []
    if points is not None and observations is not None:
        for obs in observations:
            track = []
            for i, u, v in obs:
                track.append((int(i) + 1, len(keypoints[i])))
                keypoints[i].append((u - COLMAP_TO_OPENCV_PIXEL, v - COLMAP_TO_OPENCV_PIXEL))
            tracks.append(track)
    for i, (name, T, K) in enumerate(zip(image_names, poses, intrinsics)):
        kp = np.array(keypoints[i], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=kp, camera_id=cam_ids[K], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.linalg.inv(T)[:3, :]))
    if points is not None:
        xyz = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rgb = np.zeros_like(xyz) if point_colors is None else np.asarray(point_colors, dtype=np.float64).reshape(-1, 3)
        rgb8 = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
        for j, x in enumerate(xyz):
            track = pycolmap.Track()
            for image_id, idx in (tracks[j] if tracks else []):
                track.add_element(image_id, idx)
            rec.add_point3D(x, track, rgb8[j])
    if text:
        rec.write_text(str(out))
    else:
        rec.write_binary(str(out))
    return out
