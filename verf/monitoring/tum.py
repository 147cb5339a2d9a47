"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, world_from_cam.

The format of the TUM RGB-D benchmark: the translation is the camera centre in the world frame,
the quaternion (Hamilton, scalar last) the camera's orientation in the world; together they are
world_from_cam. verf reads the camera frame as OpenCV's (x right, y down, z forward), which is
also the ROS optical frame; an estimator that reports a body frame needs ``cam_from_body``.

Rules: ``#`` starts a comment, blank lines are skipped, commas count as spaces, lines are sorted
by time (a file need not be), two poses with the same time stamp are an error, q and -q are the
same rotation, and a quaternion whose norm is off 1 by more than ``quat_tolerance`` is an error
(within it, it is normalised).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from verf.errors import DatasetError, InvalidPoseError

QUAT_TOLERANCE = 1e-2


@dataclass
class Trajectory:
    """Time-stamped poses, sorted by time."""

    timestamps: np.ndarray  # (N,) seconds, strictly increasing
    world_from_cam: np.ndarray  # (N, 4, 4)

    def __len__(self) -> int:
        return len(self.timestamps)


def quat_to_rotation(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (Hamilton, scalar last) -> 3x3 rotation."""
    x, y, z, w = qx, qy, qz, qw
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> (qx, qy, qz, qw) with qw >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return -q if q[3] < 0 else q


def pose_from_tum(values, where: str = "", quat_tolerance: float = QUAT_TOLERANCE) -> np.ndarray:
    """(tx, ty, tz, qx, qy, qz, qw) -> world_from_cam 4x4; raises InvalidPoseError on a bad quaternion."""
    tx, ty, tz, qx, qy, qz, qw = (float(v) for v in values)
    if not all(math.isfinite(v) for v in (tx, ty, tz, qx, qy, qz, qw)):
        raise InvalidPoseError(f"{where}non-finite pose values")
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(n - 1.0) > quat_tolerance:
        raise InvalidPoseError(
            f"{where}quaternion (qx qy qz qw) = ({qx:g} {qy:g} {qz:g} {qw:g}) has norm {n:.4g}, more than "
            f"{quat_tolerance:g} from 1: is the column order 'timestamp tx ty tz qx qy qz qw'?")
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(qx / n, qy / n, qz / n, qw / n)
    T[:3, 3] = (tx, ty, tz)
    return T


def read_tum(path: str | os.PathLike, quat_tolerance: float = QUAT_TOLERANCE) -> Trajectory:
    """Read a TUM trajectory file (see the module docstring for the rules)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"trajectory file not found: {p}")
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise DatasetError(f"trajectory file {p} is not text (expected 'timestamp tx ty tz qx qy qz qw' lines)") from None
    stamps, poses = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        parts = line.split()
        where = f"{p}:{lineno}: "
        if len(parts) != 8:
            raise DatasetError(f"{where}expected 8 numbers 'timestamp tx ty tz qx qy qz qw', found {len(parts)}")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise DatasetError(f"{where}not a number in {line!r}") from None
        if not math.isfinite(vals[0]):
            raise DatasetError(f"{where}non-finite timestamp")
        stamps.append(vals[0])
        poses.append(pose_from_tum(vals[1:], where, quat_tolerance))
    if not stamps:
        raise DatasetError(f"trajectory file {p} holds no poses")
    order = np.argsort(stamps, kind="stable")
    ts = np.asarray(stamps)[order]
    dup = np.nonzero(np.diff(ts) == 0)[0]
    if len(dup):
        raise DatasetError(f"trajectory file {p}: two poses share the time stamp {float(ts[dup[0]])!r}")
    return Trajectory(ts, np.stack(poses)[order])


def write_tum(path: str | os.PathLike, timestamps, world_from_cam) -> None:
    """Write a TUM trajectory file (full precision)."""
    lines = ["# timestamp tx ty tz qx qy qz qw (world_from_cam, OpenCV camera frame)"]
    for t, T in zip(timestamps, world_from_cam):
        q = rotation_to_quat(np.asarray(T)[:3, :3])
        x = np.asarray(T)[:3, 3]
        lines.append(" ".join(f"{v:.9f}" for v in (t, *x, *q)))
    Path(path).write_text("\n".join(lines) + "\n")
