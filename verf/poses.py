"""Rigid poses and the frame conventions, in one place.

A pose is ``world_from_cam``: a 4x4 matrix that maps camera coordinates to world
coordinates, with the camera frame of OpenCV (x right, y down, z forward).
Loaders convert LLFF's [down, right, back] and OpenGL's [right, up, back]
camera axes to this frame once, with the functions below.
"""

from __future__ import annotations

import numpy as np

from verf.errors import InvalidInputError, InvalidPoseError, real_array

ROTATION_TOLERANCE = 1e-4
"""Largest allowed deviation of R^T R from I (and of det R from 1)."""
MAX_TRANSLATION = 1e15
"""Largest |x|, |y|, |z| of a camera centre, map units (float32 renderers lose everything beyond)."""

# Camera-axis changes, as right-multiplications of a world_from_cam rotation.
# LLFF columns are [down, right, back]: OpenCV x (right) = LLFF column 1,
# y (down) = column 0, z (forward) = -column 2.
_OPENCV_FROM_LLFF_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# OpenGL columns are [right, up, back]: x = x, y = -y, z = -z.
_OPENCV_FROM_OPENGL_AXES = np.diag([1.0, -1.0, -1.0])


def check_pose(pose: object, name: str = "pose") -> np.ndarray:
    """Validate a rigid 4x4 transform and return it as float64.

    Raises InvalidPoseError for a wrong shape, non-finite entries, a bottom row
    other than [0, 0, 0, 1], or a rotation block that is not a rotation.
    """
    T = real_array(pose, f"{name} (a 4x4 world_from_cam matrix)", InvalidPoseError, shape=(4, 4))
    if np.abs(T[:3, 3]).max() > MAX_TRANSLATION:
        raise InvalidPoseError(
            f"{name} translation {T[:3, 3].tolist()} is beyond +-{MAX_TRANSLATION:g} map units; renderers work in "
            "float32 and would overflow: use map units that keep the scene's coordinates moderate"
        )
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InvalidPoseError(f"{name} bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    orth = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if orth > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise InvalidPoseError(
            f"{name} rotation block is not a rotation (max |R^T R - I| = {orth:.2e}, det = {det:.4f}); "
            "pass an orthonormal rotation with det +1 (re-orthonormalise with verf.poses.nearest_rotation)"
        )
    return T


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A 4x4 transform from a 3x3 rotation and a translation 3-vector."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (a_from_b -> b_from_a)."""
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation about a unit axis by an angle (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis)
    if n == 0 or angle_rad == 0:
        return np.eye(3)
    k = axis / n
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * Kx @ Kx


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_cam of an OpenCV camera at ``eye`` looking at ``target``; ``up`` is world up."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) == 0:
        raise InvalidInputError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down in the image
    return make_pose(np.stack([x, y, z], axis=1), eye)


def camera_centre(world_from_cam: np.ndarray) -> np.ndarray:
    return np.asarray(world_from_cam, dtype=np.float64)[:3, 3].copy()


def llff_to_opencv(c2w_llff: np.ndarray) -> np.ndarray:
    """A 3x4 or 4x4 LLFF camera-to-world ([down, right, back] axes) to an OpenCV world_from_cam."""
    M = np.asarray(c2w_llff, dtype=np.float64)
    T = make_pose(M[:3, :3] @ _OPENCV_FROM_LLFF_AXES, M[:3, 3])
    return T


def opencv_to_llff(world_from_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`llff_to_opencv` (returns 4x4)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    return make_pose(T[:3, :3] @ _OPENCV_FROM_LLFF_AXES.T, T[:3, 3])


def opengl_to_opencv(c2w_opengl: np.ndarray) -> np.ndarray:
    """A 3x4 or 4x4 OpenGL / nerfstudio / instant-ngp camera-to-world ([right, up, back]) to OpenCV."""
    M = np.asarray(c2w_opengl, dtype=np.float64)
    return make_pose(M[:3, :3] @ _OPENCV_FROM_OPENGL_AXES, M[:3, 3])


def opencv_to_opengl(world_from_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opengl_to_opencv` (returns 4x4)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    return make_pose(T[:3, :3] @ _OPENCV_FROM_OPENGL_AXES, T[:3, 3])


def project(K: np.ndarray, world_from_cam: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) with an OpenCV camera; returns pixels (N, 2) and depths (N,)."""
    cam_from_world = invert(world_from_cam)
    Xc = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = Xc[:, 2]
    uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def view_spread_deg(world_from_cam: np.ndarray) -> float:
    """How far a set of cameras' viewing directions spread: the largest angle, degrees, between a camera's optical axis
    (OpenCV +z) and their mean direction; 180 when the directions cancel (cameras all round)."""
    axes = np.asarray(world_from_cam, dtype=np.float64)[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    mean = axes.sum(0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(axes @ (mean / norm), -1.0, 1.0))).max())
