"""Typed exceptions raised at verf's API boundary.

Every check on user input raises one of these with a message that says what was
wrong and what to do; nothing from deep inside OpenCV or numpy reaches the user.
"""

from __future__ import annotations

import numpy as np


class VerfError(Exception):
    """Base class of every error verf raises on purpose."""


class InvalidInputError(VerfError, ValueError):
    """An argument has the wrong shape, type, range or is not finite."""


class InvalidPoseError(InvalidInputError):
    """A pose is not a finite rigid transform (4x4, orthonormal rotation, det +1)."""


class InvalidImageError(InvalidInputError):
    """An image is empty, has the wrong shape or dtype, or holds non-finite values."""


class MapLoadError(VerfError, OSError):
    """A map file is missing, truncated, corrupt or of an unknown format."""


class DatasetError(VerfError, OSError):
    """A dataset folder is missing, incomplete or inconsistent."""


class BackendUnavailableError(VerfError, RuntimeError):
    """An optional backend (RAFT weights, torch, ...) is not installed or not configured."""


class MapRenderError(VerfError, RuntimeError):
    """A map's ``render`` raised or broke its contract (wrong type, shape, dtype, range, NaN); names the map and pose."""


def real_array(value: object, what: str, error: type[VerfError] | None = None, shape: tuple[int, ...] | None = None,
               finite: bool = True) -> np.ndarray:
    """``value`` as a float64 array of real numbers, or ``error`` (default InvalidInputError) naming ``what``: the one
    check that every array from a user (poses, K, map contents) goes through. Refuses what numpy cannot make an
    array of, bool, text, object and complex arrays, another ``shape`` and, with ``finite``, NaN and infinity."""
    error = error or InvalidInputError
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, RecursionError, OverflowError):
        raise error(f"{what} must be an array of real numbers, got {type(value).__name__}") from None
    if arr.dtype.kind not in "iuf":
        raise error(f"{what} must hold real numbers, got {type(value).__name__} of dtype {arr.dtype}")
    if shape is not None and arr.shape != shape:
        raise error(f"{what} must have shape {shape}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if finite and not np.all(np.isfinite(arr)):
        raise error(f"{what} contains NaN or infinite values")
    return arr


class ImageFileError(InvalidImageError, DatasetError):
    """An image file is missing, cannot be decoded, or holds pixels verf cannot interpret (one class for the CLI and
    the dataset loaders, so it is both an InvalidImageError and a DatasetError)."""
