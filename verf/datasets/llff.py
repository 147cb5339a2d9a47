"""LLFF captures: the original ``poses_bounds.npy`` and the NeX re-calibration.

Both formats store camera-to-world 3x4 matrices with LLFF's camera axes
[down, right, back]; they are turned into OpenCV ``world_from_cam`` with
:func:`verf.poses.llff_to_opencv`. Units follow NeRF's LLFF normalisation
(docs/protocol.md): translations and bounds are multiplied by
``s = 1 / (0.75 * min(near bounds of the original poses_bounds.npy))``.
No recentring or rotation is applied, only this scale.

Pixel convention. The calibrations come from COLMAP, whose pixel (0, 0) is the
top-left *corner* of the image (the centre of the top-left pixel is (0.5, 0.5)).
verf uses OpenCV's convention (pixel centres at integers), so a COLMAP principal
point ``c`` becomes ``c - 0.5``. LLFF keeps only ``[H, W, f]`` because COLMAP
held the principal point at the image centre, ``W / 2`` in COLMAP's convention,
which is ``(W - 1) / 2`` here. (NeRF's own ray code uses ``W / 2`` on integer
pixel indices, half a pixel off; a map trained from this loader is consistent
with these intrinsics, not with NeRF's.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages, every, list_images, load_npy, read_image, resize_image
from verf.errors import DatasetError, InvalidInputError
from verf.poses import llff_to_opencv

COLMAP_TO_OPENCV_PIXEL = -0.5
"""Add to a COLMAP / instant-ngp / nerfstudio principal point to get OpenCV's."""

NERF_BOUND_FACTOR = 0.75
"""NeRF's LLFF normalisation: s = 1 / (0.75 * min near)."""


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read an LLFF ``poses_bounds.npy`` (N, 17).

    Returns (c2w_llff (N, 3, 4) with [down, right, back] columns in source units,
    hwf (N, 3) = [H, W, f] at the full capture resolution, bounds (N, 2) near/far).
    """
    arr = load_npy(Path(path), "LLFF poses_bounds.npy (3x5 [R|t|hwf] + near, far per view)", 17)
    mats = arr[:, :15].reshape(-1, 3, 5)
    bounds = arr[:, 15:17]
    if np.any(bounds <= 0):
        raise DatasetError(f"{path}: near/far bounds must be positive, got min {bounds.min():.4g}")
    return mats[:, :, :4].copy(), mats[:, :, 4].copy(), bounds.copy()


def nerf_scale(bounds: np.ndarray) -> float:
    """NeRF's LLFF scale ``1 / (0.75 * min near)`` for (N, 2) near/far bounds."""
    return float(1.0 / (NERF_BOUND_FACTOR * np.min(bounds[:, 0])))


def _poses_to_opencv(c2w_llff: np.ndarray, scale: float) -> np.ndarray:
    """(N, 3, 4) LLFF camera-to-world -> (N, 4, 4) OpenCV world_from_cam with scaled translations."""
    out = np.stack([llff_to_opencv(m) for m in c2w_llff])
    out[:, :3, 3] *= scale
    return out


def _load_images(
    files: list[Path], size: tuple[int, int] | None = None, expected_hw: tuple[int, int] | None = None
) -> list[np.ndarray]:
    """Read images, check their (height, width) against ``expected_hw`` if given, resize to size = (w, h)."""
    images = []
    for f in files:
        img = read_image(f)
        if expected_hw is not None and img.shape[:2] != expected_hw:
            raise DatasetError(
                f"{f} is {img.shape[1]}x{img.shape[0]} but its calibration is for "
                f"{expected_hw[1]}x{expected_hw[0]}; the intrinsics belong to the images at that size"
            )
        if size is not None:
            img = resize_image(img, *size)
        if images and img.shape != images[0].shape:
            raise DatasetError(
                f"{f} is {img.shape[1]}x{img.shape[0]} but {files[0].name} is "
                f"{images[0].shape[1]}x{images[0].shape[0]}; the images of a scene must share one size"
            )
        images.append(img)
    return images


def _check_count(n_images: int, n_poses: int, image_dir: Path, poses_file: Path) -> None:
    if n_images != n_poses:
        raise DatasetError(
            f"{image_dir} holds {n_images} images but {poses_file.name} has {n_poses} poses; "
            "image i (sorted by name) must match row i, so the folder and the poses file must have the same count"
        )


def _check_scene_dir(scene_dir: Path) -> Path:
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise DatasetError(f"scene folder {scene_dir} does not exist")
    return scene_dir


def load_llff(scene_dir: str | Path, factor: int = 8, stride: int = 1) -> PosedImages:
    """Load an LLFF scene: ``poses_bounds.npy`` with ``images_{factor}/`` (``images/`` when factor is 1); with
    ``stride``, only every stride-th photo is read (the scale still comes from every photo's bounds).

    Intrinsics are LLFF's full-resolution ``f`` with the principal point at the
    image centre, scaled to the size of the images found. Frames: OpenCV
    world_from_cam; units: NeRF's LLFF normalisation (see the module docstring).
    """
    scene_dir = _check_scene_dir(scene_dir)
    poses_file = scene_dir / "poses_bounds.npy"
    c2w, hwf, bounds = read_poses_bounds(poses_file)
    image_dir = scene_dir / ("images" if factor in (None, 1) else f"images_{factor}")
    if not image_dir.is_dir():
        have = sorted(p.name for p in scene_dir.iterdir() if p.is_dir() and p.name.startswith("images"))
        raise DatasetError(
            f"LLFF image folder {image_dir} does not exist (found: {have or 'none'}); "
            "pass the factor of a folder that exists, or use load_nex for images_nex"
        )
    files = list_images(image_dir)
    _check_count(len(files), len(c2w), image_dir, poses_file)
    s = nerf_scale(bounds)
    keep = every(len(files), stride)
    files, c2w, hwf, bounds = [files[i] for i in keep], c2w[keep], hwf[keep], bounds[keep]
    images = _load_images(files)
    h, w = images[0].shape[:2]
    intrinsics = []
    for i, (H, W, f) in enumerate(hwf):
        if abs(w / W - h / H) > 0.01 * (w / W):
            raise DatasetError(
                f"{files[i].name} is {w}x{h} but poses_bounds.npy says the capture was {W:.0f}x{H:.0f}: "
                "the aspect ratios differ, so the images do not belong to these poses"
            )
        cx, cy = float(W) / 2 + COLMAP_TO_OPENCV_PIXEL, float(H) / 2 + COLMAP_TO_OPENCV_PIXEL
        full = Intrinsics(float(f), float(f), cx, cy, int(W), int(H))
        intrinsics.append(full.scaled(w, h))
    return PosedImages(
        name=scene_dir.name,
        images=images,
        intrinsics=intrinsics,
        world_from_cam=_poses_to_opencv(c2w, s),
        units=f"LLFF/NeRF-normalised units (source translations x {s:.6g} = 1/(0.75 min near))",
        near_far=bounds * s,
        image_names=[f.name for f in files],
        scale=s,
    )


def load_nex(scene_dir: str | Path, target_width: int | None = 504, stride: int = 1) -> PosedImages:
    """Load an LLFF scene with the NeX re-calibration.

    Needs ``images_nex/``, ``nex_poses_bounds_in_llff_frame.npy`` (N, 14: 3x4
    camera-to-world in LLFF axes and world frame, then near, far),
    ``nex_hwf_cxcy.npy`` ([H, W, fx, fy, cx, cy] in COLMAP pixels at the
    ``images_nex`` size) and the original ``poses_bounds.npy``, whose near bounds
    fix the NeRF scale so that units match :func:`load_llff` (data README).
    Images are resized to ``target_width`` (height keeps the aspect ratio;
    None keeps the NeX size) and the intrinsics are scaled with them. With ``stride``, only every stride-th photo
    is read.

    ``near_far`` are the original LLFF bounds of the same photos (row i is the
    same photo in both files), in the same units. The NeX file's own bounds come
    from its own sparse points without LLFF's percentile clipping and can be far
    too close (horns: 0.30 instead of 1.33 units), which would waste the planes
    of a map placed between them.
    """
    scene_dir = _check_scene_dir(scene_dir)
    poses_file = scene_dir / "nex_poses_bounds_in_llff_frame.npy"
    arr = load_npy(poses_file, "NeX poses in the LLFF frame (3x4 c2w + near, far per view)", 14)
    hwf_file = scene_dir / "nex_hwf_cxcy.npy"
    try:
        hwf = np.load(hwf_file, allow_pickle=False).astype(np.float64).reshape(-1) if hwf_file.is_file() else None
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read NeX intrinsics {hwf_file}: {e}") from None
    if hwf is None:
        raise DatasetError(f"missing NeX intrinsics: {hwf_file} ([H, W, fx, fy, cx, cy]) does not exist")
    if hwf.shape != (6,):
        raise DatasetError(f"{hwf_file} must hold 6 numbers [H, W, fx, fy, cx, cy], got {hwf.size}")
    _, _, llff_bounds = read_poses_bounds(scene_dir / "poses_bounds.npy")
    image_dir = scene_dir / "images_nex"
    files = list_images(image_dir)
    _check_count(len(files), len(arr), image_dir, poses_file)
    if len(llff_bounds) != len(arr):
        raise DatasetError(
            f"{scene_dir / 'poses_bounds.npy'} has {len(llff_bounds)} rows but {poses_file.name} has {len(arr)}; "
            "both must list the same photos in the same order"
        )
    H, W, fx, fy, cx, cy = (float(v) for v in hwf)
    try:
        nex_cam = Intrinsics(fx, fy, cx + COLMAP_TO_OPENCV_PIXEL, cy + COLMAP_TO_OPENCV_PIXEL, int(W), int(H))
    except InvalidInputError as e:
        raise DatasetError(f"{hwf_file}: {e}") from None
    size = None
    if target_width is not None:
        size = (int(target_width), int(round(H * target_width / W)))
    s = nerf_scale(llff_bounds)
    keep = every(len(files), stride)
    files, arr, llff_bounds = [files[i] for i in keep], arr[keep], llff_bounds[keep]
    images = _load_images(files, size, expected_hw=(int(H), int(W)))
    h, w = images[0].shape[:2]
    return PosedImages(
        name=scene_dir.name,
        images=images,
        intrinsics=[nex_cam.scaled(w, h)] * len(images),
        world_from_cam=_poses_to_opencv(arr[:, :12].reshape(-1, 3, 4), s),
        units=f"LLFF/NeRF-normalised units (x {s:.6g} = 1/(0.75 min near of poses_bounds.npy))",
        near_far=llff_bounds * s,
        image_names=[f.name for f in files],
        scale=s,
    )
