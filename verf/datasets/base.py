"""Posed image sets in verf's conventions, and the image reading the loaders share.

Every loader converts its source format once into :class:`PosedImages`:

- ``world_from_cam``: (N, 4, 4) float64, camera frame of OpenCV (x right, y down,
  z forward), translations in the units named by ``units``;
- ``intrinsics``: one pinhole :class:`~verf.camera.Intrinsics` per image, with
  OpenCV pixel coordinates ((0, 0) is the centre of the top-left pixel);
- ``images``: float32 RGB (H, W, 3) in [0, 1], all the same size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from verf.camera import Intrinsics
from verf.errors import DatasetError, InvalidInputError
from verf.io import read_image  # the one image reader: alpha over white; its ImageFileError is a DatasetError
from verf.poses import check_pose

HOLD_OUT_EVERY = 8
"""docs/protocol.md: every 8th view (index % 8 == 0) is held out of map building."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr")
"""File name endings taken as images when a folder is listed (case-insensitive)."""


@dataclass
class PosedImages:
    """Images with one pinhole camera and one ``world_from_cam`` pose each (OpenCV frame)."""

    name: str
    """Short scene name, e.g. ``"fern"``."""
    images: list[np.ndarray]
    """N float32 RGB images (H, W, 3) in [0, 1], all the same size."""
    intrinsics: list[Intrinsics]
    """N pinhole cameras, one per image, matching the image size."""
    world_from_cam: np.ndarray
    """(N, 4, 4) float64 camera-to-world transforms, OpenCV camera axes."""
    units: str
    """What one unit of translation is, e.g. LLFF units after NeRF's scale."""
    near_far: np.ndarray | None = None
    """(N, 2) float64 near and far scene depth bounds per view, same units; or None."""
    image_names: list[str] = field(default_factory=list)
    """N file names (no folder), in the order of ``images``."""
    scale: float = 1.0
    """Factor applied to the source translations and bounds to get ``units``."""
    depths: list[np.ndarray] | None = None
    """N float32 depth images (H, W) in ``units`` along the optical axis (z), 0 where missing, registered to and
    undistorted like ``images`` (RGB-D datasets); or None."""
    points: np.ndarray | None = None
    """(M, 3) float64 world points of the capture, same frame and units (e.g. COLMAP's sparse points); or None."""
    point_colors: np.ndarray | None = None
    """(M, 3) float32 RGB in [0, 1] of ``points``; or None."""
    timestamps: np.ndarray | None = None
    """(N,) float64 capture times in seconds (recordings); or None."""

    def __post_init__(self) -> None:
        n = len(self.images)
        if n == 0:
            raise DatasetError(f"{self.name}: a posed image set needs at least one image")
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64)
        if self.world_from_cam.shape != (n, 4, 4):
            raise DatasetError(f"{self.name}: {n} images but world_from_cam has shape {self.world_from_cam.shape}")
        if len(self.intrinsics) != n:
            raise DatasetError(f"{self.name}: {n} images but {len(self.intrinsics)} intrinsics")
        if self.near_far is not None:
            self.near_far = np.asarray(self.near_far, dtype=np.float64)
            if self.near_far.shape != (n, 2):
                raise DatasetError(f"{self.name}: near_far must have shape ({n}, 2), got {self.near_far.shape}")
        if not self.image_names:
            self.image_names = [f"{i:04d}" for i in range(n)]
        if len(self.image_names) != n:
            raise DatasetError(f"{self.name}: {n} images but {len(self.image_names)} image names")
        size = self.images[0].shape
        for i, (image, K) in enumerate(zip(self.images, self.intrinsics)):
            if image.dtype != np.float32 or image.ndim != 3 or image.shape[2] != 3:
                raise DatasetError(f"{self.name}: image {i} must be float32 (H, W, 3), got {image.dtype} {image.shape}")
            if image.shape != size:
                raise DatasetError(
                    f"{self.name}: image {i} ({self.image_names[i]}) is {image.shape[1]}x{image.shape[0]}, "
                    f"image 0 is {size[1]}x{size[0]}; all images of a set must have one size"
                )
            if image.shape[:2] != K.shape:
                raise DatasetError(
                    f"{self.name}: image {i} is {image.shape[1]}x{image.shape[0]} but its intrinsics say "
                    f"{K.width}x{K.height}; scale them with Intrinsics.scaled()"
                )
            try:
                check_pose(self.world_from_cam[i], name=f"{self.name} pose {i}")
            except InvalidInputError as e:
                raise DatasetError(str(e)) from None

        self._check_extras()

    def _check_extras(self) -> None:
        """Shapes of the optional depths, points and timestamps."""
        n = len(self.images)
        if self.depths is not None:
            if len(self.depths) != n:
                raise DatasetError(f"{self.name}: {n} images but {len(self.depths)} depth images")
            for i, d in enumerate(self.depths):
                if d.dtype != np.float32 or d.shape != self.images[i].shape[:2]:
                    raise DatasetError(f"{self.name}: depth {i} must be float32 {self.images[i].shape[:2]}, "
                                       f"got {d.dtype} {d.shape}")
        if self.points is not None:
            self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
            if self.point_colors is not None:
                self.point_colors = np.asarray(self.point_colors, dtype=np.float32).reshape(-1, 3)
                if len(self.point_colors) != len(self.points):
                    raise DatasetError(f"{self.name}: {len(self.points)} points but {len(self.point_colors)} colours")
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
            if self.timestamps.shape != (n,):
                raise DatasetError(f"{self.name}: {n} images but timestamps have shape {self.timestamps.shape}")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) shared by all images."""
        h, w = self.images[0].shape[:2]
        return int(h), int(w)

    def held_out_indices(self) -> np.ndarray:
        """Indices of the held-out views (index % 8 == 0), int64 array."""
        return np.arange(0, len(self), HOLD_OUT_EVERY, dtype=np.int64)

    def validation_indices(self) -> np.ndarray:
        """Indices of the validation views (index % 8 == 4): a map's settings are chosen on these, with the map
        fitted on the other training views (benchmarks/studies/mpi_settings.py); neither train nor held-out."""
        idx = np.arange(len(self), dtype=np.int64)
        return idx[idx % HOLD_OUT_EVERY == HOLD_OUT_EVERY // 2]

    def train_indices(self) -> np.ndarray:
        """Indices of the views a map may be built from (all but the held-out ones)."""
        idx = np.arange(len(self), dtype=np.int64)
        return idx[idx % HOLD_OUT_EVERY != 0]


def every(n: int, stride: int) -> list[int]:
    """The indices of every ``stride``-th of ``n`` frames, from the first: the frames a dataset is read with
    (``--data.stride``). A reader picks them before it reads any image, so a long capture need not fit in memory."""
    if isinstance(stride, bool) or int(stride) != stride or stride < 1:
        raise InvalidInputError(f"stride must be a whole number >= 1, got {stride!r}")
    return list(range(0, n, int(stride)))


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, sorted by name. Raises DatasetError if there are none."""
    if not folder.is_dir():
        raise DatasetError(f"image folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return files


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize float32 (H, W, 3) to (height, width, 3); area filter when shrinking.

    Matches :meth:`Intrinsics.scaled`: pixel centres map as (u + 0.5) * s - 0.5.
    """
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrink = width < image.shape[1] or height < image.shape[0]
    out = cv2.resize(image, (int(width), int(height)), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else DatasetError naming what it should hold."""
    if not path.is_file():
        raise DatasetError(f"missing {what}: {path} does not exist")
    return path


def load_npy(path: Path, what: str, columns: int) -> np.ndarray:
    """A 2-D float64 array with ``columns`` columns from an .npy file (no pickles)."""
    require_file(path, what)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read {what} {path}: {e}") from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != columns:
        raise DatasetError(f"{what} {path} must have shape (N, {columns}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{what} {path} contains NaN or infinite values")
    return arr
