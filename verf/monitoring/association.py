"""Pairing image time stamps with pose time stamps.

Each image takes the pose nearest in time, if it lies within ``tolerance`` seconds; otherwise the
image has no estimate and is reported as such (never dropped silently). No interpolation: a pose
is used as the estimator published it. A pose may serve two images only if both are within the
tolerance (a slower estimator); that is stated in the run's summary as reused poses.
"""

from __future__ import annotations

import math

import numpy as np

from verf.errors import InvalidInputError


def associate(image_times, pose_times, tolerance: float) -> np.ndarray:
    """-> (N_images,) index into pose_times of the nearest pose within tolerance, or -1.

    pose_times must be sorted (read_tum and the bag reader sort them).
    """
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
        raise InvalidInputError(f"association tolerance must be a finite number of seconds >= 0, got {tolerance!r}")
    it = np.asarray(image_times, dtype=np.float64).reshape(-1)
    pt = np.asarray(pose_times, dtype=np.float64).reshape(-1)
    if len(pt) and np.any(np.diff(pt) < 0):
        raise InvalidInputError("pose time stamps must be sorted")
    out = np.full(len(it), -1, dtype=np.int64)
    if len(pt) == 0 or len(it) == 0:
        return out
    j = np.searchsorted(pt, it)
    lo = np.clip(j - 1, 0, len(pt) - 1)
    hi = np.clip(j, 0, len(pt) - 1)
    d_lo, d_hi = np.abs(it - pt[lo]), np.abs(pt[hi] - it)
    best = np.where(d_hi < d_lo, hi, lo)
    d = np.minimum(d_lo, d_hi)
    ok = d <= tolerance + 1e-12
    out[ok] = best[ok]
    return out
