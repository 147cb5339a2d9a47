"""The map interface: anything that renders an RGB image of a camera at a pose.

The monitors depend on this protocol only. A map follows the pixel convention of
docs/conventions.md: the ray of pixel (u, v) passes through K^-1 [u, v, 1], with (0, 0)
the centre of the top-left pixel. :func:`check_map` and :func:`render_checked`
enforce the contract at run time, so that a broken map is a typed
``InvalidInputError`` or ``MapRenderError`` naming the map and the pose.
"""

from __future__ import annotations

import inspect
from typing import Protocol, runtime_checkable

import numpy as np

from verf.camera import Intrinsics
from verf.errors import InvalidInputError, MapRenderError, VerfError


@runtime_checkable
class SceneMap(Protocol):
    """Renders the scene. Implementations: ``MeshMap`` (textured mesh), ``MPIMap`` (learned), ``GaussianMap`` (3DGS).

    Maps that also give depth along the camera z axis have ``render_depth(intrinsics, world_from_cam)`` (the mesh and
    Gaussian maps), and may give both at once with ``render_with_depth(intrinsics, world_from_cam) -> (rgb, depth or
    None)`` (the mesh and the MPI: one ray cast, one pass over the planes). The monitors then place the render's
    points in 3-D from that depth instead of from a rendered stereo pair (``render_with_depth_checked``). Maps may
    also say how far to trust themselves at a pose with ``reliability(intrinsics, world_from_cam) -> dict`` of finite
    figures (``"score"`` in [0, 1]: the fraction of the render the map vouches for), which ``verf map-check`` reports (verf.monitors.reliability)."""

    def render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """RGB float32 image of shape (intrinsics.height, intrinsics.width, 3), values in [0, 1]."""
        ...


RENDER_RANGE_TOLERANCE = 0.05
"""How far a render may stray outside [0, 1] and still be clipped; beyond it the map broke its contract."""


def map_name(scene_map: object) -> str:
    """A short name of a map for messages: its class, and its scene name when it has one (``MeshMap 'room'``)."""
    cls = type(scene_map).__name__
    try:
        inner = getattr(getattr(scene_map, "mesh", None), "name", None) or getattr(scene_map, "name", None)
    except Exception:  # a property that raises is the map's problem, not a reason to crash here
        inner = None
    return f"{cls} {inner[:40]!r}" if isinstance(inner, str) and inner else cls


def pose_text(world_from_cam: object) -> str:
    """A one-line description of a pose for messages: its centre and rotation rows."""
    try:
        T = np.asarray(world_from_cam, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        return f"a pose of type {type(world_from_cam).__name__}"
    c = ", ".join(f"{x:.6g}" for x in T[:3, 3])
    R = "; ".join(", ".join(f"{x:.4f}" for x in row) for row in T[:3, :3])
    return f"world_from_cam with centre [{c}] and rotation [{R}]"


def check_map(scene_map: object) -> None:
    """InvalidInputError unless scene_map is a map instance whose render can be called as render(intrinsics, pose)."""
    if isinstance(scene_map, type):
        raise InvalidInputError(
            f"scene_map is the class {scene_map.__name__}, not a map: pass an instance (e.g. {scene_map.__name__}(...))"
        )
    try:
        render = getattr(scene_map, "render", None)
    except Exception as e:
        raise InvalidInputError(f"scene_map {map_name(scene_map)}: reading .render raised {type(e).__name__}: {e}") from None
    if not callable(render):
        raise InvalidInputError(
            f"scene_map must have a method render(intrinsics, world_from_cam), got {type(scene_map).__name__}"
        )
    try:
        sig = inspect.signature(render)
    except (TypeError, ValueError):  # a builtin or C extension: nothing to check before calling it
        return
    try:
        sig.bind(None, None)
    except TypeError:
        raise InvalidInputError(
            f"{map_name(scene_map)}.render{sig} cannot be called as render(intrinsics, world_from_cam); "
            "a map renders exactly these two arguments"
        ) from None


def render_checked(scene_map: SceneMap, intrinsics: Intrinsics, world_from_cam: np.ndarray, what: str) -> np.ndarray:
    """``scene_map.render`` with the map contract enforced: float32 RGB (H, W, 3), finite, in [0, 1].

    A render that raises (anything but a VerfError, which is already typed) or returns something else becomes a
    MapRenderError naming the map, the render and the pose.
    """
    fail = _failure(scene_map, world_from_cam, what)

    try:
        img = scene_map.render(intrinsics, world_from_cam)
    except VerfError:
        raise
    except Exception as e:
        raise fail(f"raised {type(e).__name__}: {str(e)[:300]}", e) from e
    return _checked_rgb(img, intrinsics, fail)


def render_with_depth_checked(scene_map: SceneMap, intrinsics: Intrinsics, world_from_cam: np.ndarray,
                              what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(RGB as ``render_checked`` gives it, z-depth (H, W) float32 or None) of a map at a pose.

    From ``render_with_depth`` when the map has it, else ``render`` and ``render_depth``, else no depth. The depth is
    along the camera's optical axis in the map's units; a pixel without a surface (NaN, infinite, zero or negative
    in what the map returned) is +inf. A map that returns no depth, or depth of the wrong shape, gives None: the caller
    then measures depth another way.
    """
    fail = _failure(scene_map, world_from_cam, what)

    both = getattr(scene_map, "render_with_depth", None)
    only_depth = getattr(scene_map, "render_depth", None)
    if not callable(both) and not callable(only_depth):
        return render_checked(scene_map, intrinsics, world_from_cam, what), None
    try:
        if callable(both):
            img, depth = both(intrinsics, world_from_cam)
        else:
            img = scene_map.render(intrinsics, world_from_cam)
            depth = only_depth(intrinsics, world_from_cam)
    except VerfError:
        raise
    except Exception as e:
        raise fail(f"raised {type(e).__name__}: {str(e)[:300]}", e) from e
    img = _checked_rgb(img, intrinsics, fail)
    if not isinstance(depth, np.ndarray) or depth.shape != intrinsics.shape or depth.dtype.kind != "f":
        return img, None
    depth = depth.astype(np.float32, copy=True)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.inf
    return img, depth


def _failure(scene_map: object, world_from_cam: object, what: str):
    """fail(why, cause) -> a MapRenderError naming the map, the render and the pose."""
    def fail(why: str, cause: BaseException | None = None) -> MapRenderError:
        err = MapRenderError(f"{map_name(scene_map)}: the map {why} for the {what} render at {pose_text(world_from_cam)}")
        err.__cause__ = cause
        return err

    return fail


def _checked_rgb(img: object, intrinsics: Intrinsics, fail) -> np.ndarray:
    """The render contract: float RGB (H, W, 3), finite, in [0, 1] (clipped within RENDER_RANGE_TOLERANCE)."""
    h, w = intrinsics.height, intrinsics.width
    if not isinstance(img, np.ndarray):
        raise fail(f"returned {type(img).__name__}; a map must return a numpy array ({h}, {w}, 3)")
    if img.shape != (h, w, 3):
        raise fail(f"returned an array of shape {img.shape}; a map must return ({h}, {w}, 3) RGB")
    if img.dtype.kind != "f":
        raise fail(f"returned dtype {img.dtype}; a map must return floating-point RGB in [0, 1]")
    img = img.astype(np.float32, copy=False)
    lo, hi = float(img.min()), float(img.max())  # NaN propagates into both; +-inf shows in one
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise fail("rendered NaN or infinite values")
    if lo < -RENDER_RANGE_TOLERANCE or hi > 1.0 + RENDER_RANGE_TOLERANCE:
        raise fail(f"returned values in [{lo:.4g}, {hi:.4g}]; a map must return RGB in [0, 1] (not 0-255)")
    if lo < 0.0 or hi > 1.0:
        img = np.clip(img, 0.0, 1.0)
    return img
