"""Typed exceptions raised at verf's API boundary.

Every check on user input raises one of these with a message that says what was
wrong and what to do; nothing from deep inside OpenCV or numpy reaches the user.
"""

from __future__ import annotations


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


class ImageFileError(InvalidImageError, DatasetError):
    """An image file is missing, cannot be decoded, or holds pixels verf cannot interpret (one class for the CLI and
    the dataset loaders, so it is both an InvalidImageError and a DatasetError)."""
