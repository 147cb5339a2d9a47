"""A multiplane image (MPI): a learned map for forward-facing captures that renders fast on a CPU.

Representation
--------------
``D`` planes fronto-parallel to a reference camera (``ref_world_from_cam``,
OpenCV axes), at depths ``z_ref = depths[i]`` spaced uniformly in disparity and
stored back to front (``depths`` decreasing). Every plane is a texture on the
reference camera's pixel grid (``ref_intrinsics``, a slightly wider field of
view than the training cameras so that off-reference views stay on the planes):
texel (u, v) of plane i is the point ``depths[i] * K_ref^-1 [u, v, 1]``.
Each plane has its own alpha; colour lives in ``G`` textures shared by groups of
``D / G`` consecutive planes (``G = 1`` shares one colour per texel between all
planes, as NeX does; ``G = D`` gives every plane its own RGBA). Textures hold
logits squashed by a sigmoid. The farthest plane is opaque, so every ray ends on
something. Fitting runs coarse to fine: the textures start at 1/2^k of full size
with their knots on every 2^k-th reference pixel (``level_sizes``), so doubling
them is exact and the geometry never changes.

Why an MPI (and not a radiance field) on this machine: rendering an image is
``D`` bilinear texture look-ups per pixel (no network, no ray marching), and
training on random ray batches needs only the same look-ups and their gradients.
32 planes at 504x378 render in about 0.05 s on one CPU thread
(benchmarks/studies/mpi_check_time.py; the torch path below took 0.2-0.27 s).

Rendering (pixel convention of docs/conventions.md)
---------------------------------------------------
For a target camera ``K_t`` at ``world_from_cam``, let ``[R | t]`` be
``tgt_from_ref``. A point on plane i (``n^T X_ref = d`` with ``n = e_z``) seen
at reference pixel ``x_ref`` appears at target pixel
``x_t ~ H x_ref``, ``H = K_t (R + t n^T / d) K_ref^-1`` (:func:`plane_homography`;
the same as ``K_t (R - t n^T / d) K_ref^-1`` written for the plane ``n^T X + d = 0``).
Each target pixel centre (integer u, v) is pulled back with ``H^-1``; the third
homogeneous coordinate of ``H^-1 [u, v, 1]`` is ``d / z_t``, so a non-positive value
marks a plane point behind the target camera. Reference pixel u maps to the normalised
``grid_sample`` coordinate ``2 u / (W_ref - 1) - 1`` with ``align_corners=True``,
so texel centres sit exactly on OpenCV's integer pixel centres. Planes are then
composited back to front with the over operator.

The CPU render (:meth:`MPIMap.render`) computes the same image in four steps per plane, each
chosen by measurement (one thread, fern, 32 planes; the torch path spent half its time building
the float64 sampling grid):

1. ``_plane_spans``: the pixels on the plane (in front of the camera and inside the texture)
   are five half-planes in (u, v), so each row's set is one interval, solved in float64 and its
   ends snapped with the torch path's own per-pixel test: the same pixel set, in O(rows).
2. ``cv2.warpPerspective`` of the plane's 4-channel (alpha + rgb) logit texture, channels last,
   over only the bounding box of those pixels: one C++ pass samples all four channels with
   shared weights. OpenCV 5 interpolates float32 in floating point, not in 1/32-pixel fixed
   point, so it matches ``grid_sample`` to float32 rounding of the coordinates.
3. torch's vectorised sigmoid in place (the logits are squashed after interpolation, as before), in slices small
   enough that torch runs each on the calling thread (:func:`_sigmoid_in_place`): its OpenMP threads, woken 32 times
   a render, spin against whatever else the machine runs.
4. ``_over``: a compiled loop applies ``out += a (rgb - out)`` on the interval of each row.

Measured and not used: early termination (on fern fewer than 0.5 % of pixels are ever behind a
transmittance of 1e-6), skipping transparent planes (no plane's alpha is negligible anywhere),
a compiled per-pixel loop doing all of it front to back (scalar ``exp``, no SIMD: 2x slower
than this). The 4-channel textures are built on the first render and cached
(:meth:`MPIMap._cpu_textures`): D x h x w x 16 bytes, 195 MB for 32 planes of 741x513, beside
the map's own 84 MB.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numba import njit

from verf.camera import Intrinsics
from verf.errors import InvalidInputError, MapLoadError
from verf.poses import check_pose, invert, make_pose

FORMAT = "verf-mpi"
"""The ``format`` tag of an MPI file."""
VERSION = 1
"""The newest file version this code reads and the one it writes."""
EDGE_ON_TOLERANCE = 1e-9
"""A plane whose depth equals the camera centre's to this relative precision is seen edge-on (covers no pixel)."""


def default_device() -> torch.device:
    """CUDA when torch sees a GPU, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


# --------------------------------------------------------------------------- geometry


def plane_homography(K_src: np.ndarray, K_dst: np.ndarray, dst_from_src: np.ndarray, depth: float) -> np.ndarray:
    """3x3 homography taking src pixels to dst pixels for the plane ``z_src = depth``.

    ``x_dst ~ K_dst (R + t n^T / depth) K_src^-1 x_src`` with ``[R | t] = dst_from_src``
    and ``n = (0, 0, 1)`` (the plane ``n^T X_src = depth``). Scaled so that a src
    pixel maps to homogeneous coordinates whose last entry is ``z_dst / depth``.
    """
    T = np.asarray(dst_from_src, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    n = np.array([0.0, 0.0, 1.0])
    return K_dst @ (R + np.outer(t, n) / depth) @ np.linalg.inv(K_src)


def mean_pose(world_from_cam: np.ndarray) -> np.ndarray:
    """An average camera (OpenCV axes): mean centre, mean viewing direction, mean image-down vector."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    z = T[:, :3, 2].mean(axis=0)
    z /= np.linalg.norm(z)
    x = np.cross(T[:, :3, 1].mean(axis=0), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), T[:, :3, 3].mean(axis=0))


def disparity_depths(near: float, far: float, planes: int) -> np.ndarray:
    """``planes`` depths uniform in 1/z from far to near, back to front (decreasing), float64."""
    if not (0 < near < far) or planes < 2:
        raise InvalidInputError(f"need 0 < near < far and >= 2 planes, got near={near}, far={far}, planes={planes}")
    return 1.0 / np.linspace(1.0 / far, 1.0 / near, planes)


def level_sizes(width: int, height: int, levels: int) -> list[tuple[int, int]]:
    """(w, h) of each pyramid level; ``width - 1`` and ``height - 1`` must divide by ``2^(levels-1)``."""
    step = 2 ** (levels - 1)
    if (width - 1) % step or (height - 1) % step:
        raise InvalidInputError(f"texture {width}x{height}: width-1 and height-1 must be multiples of {step}")
    return [((width - 1) // 2**l + 1, (height - 1) // 2**l + 1) for l in range(levels)]


def texture_size(extent: float, levels: int) -> int:
    """The smallest texel count >= extent with (count - 1) a multiple of 2^(levels-1)."""
    step = 2 ** (levels - 1)
    return int(np.ceil(max(extent - 1.0, step) / step)) * step + 1


def pull_back(Hinv: torch.Tensor, uv: torch.Tensor, ref: Intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    """Map target pixels to normalised reference-texture coordinates.

    Hinv: (..., D, 3, 3) target->reference homographies; uv: (..., M, 2) target
    pixels (OpenCV centres). Returns grid (..., D, M, 2) in ``grid_sample``'s
    align_corners=True units and valid (..., D, M) bool (in front of the target
    camera and inside the texture).
    """
    uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    x = torch.einsum("...dij,...mj->...dmi", Hinv[..., :2, :], uv1)
    w = torch.einsum("...dj,...mj->...dm", Hinv[..., 2, :], uv1)
    ok = w > 1e-8
    ref_uv = x / torch.where(ok, w, torch.ones_like(w)).unsqueeze(-1)
    scale = torch.tensor([2.0 / (ref.width - 1), 2.0 / (ref.height - 1)], dtype=uv.dtype, device=uv.device)
    grid = ref_uv * scale - 1.0
    inside = (grid.abs() <= 1.0).all(dim=-1)
    return torch.where(ok.unsqueeze(-1), grid, torch.full_like(grid, 2.0)), ok & inside


# --------------------------------------------------------------------------- the map


def upsample(logits: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resample (P, C, h, w) logits to size = (H, W) with knots kept on the same reference pixels.

    With align_corners=True, texel j of a texture w wide sits at reference pixel
    ``j * (W_ref - 1) / (w - 1)``; when ``(W - 1)`` is a multiple of ``(w - 1)`` the
    coarse knots are fine knots and the result is exactly the coarse bilinear surface.
    """
    return F.interpolate(logits, size=size, mode="bilinear", align_corners=True)


@dataclass
class MPIGeometry:
    """Where the planes are: the reference camera and the plane depths (back to front)."""

    ref_world_from_cam: np.ndarray
    """(4, 4) float64, OpenCV axes."""
    ref_intrinsics: Intrinsics
    """The texture extent: texel (u, v) at full resolution is the ray K_ref^-1 [u, v, 1] of the reference camera."""
    depths: np.ndarray
    """(D,) float64 plane depths along the reference z axis, decreasing (back to front)."""

    def homographies_to_ref(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """(D, 3, 3) float64: target pixels -> reference pixels, one homography per plane.

        A plane that contains the target camera's centre is seen edge-on: it covers no pixel, and its homography
        is singular. Its entry is all zeros, which every consumer reads as "behind the camera" (third coordinate
        0), so the plane contributes nothing instead of raising numpy's LinAlgError.
        """
        tgt_from_ref = invert(world_from_cam) @ self.ref_world_from_cam
        centre_z = invert(tgt_from_ref)[2, 3]  # the target camera's centre, reference z
        Ks, Kt = self.ref_intrinsics.K, intrinsics.K
        out = np.zeros((len(self.depths), 3, 3))
        for i, d in enumerate(self.depths):
            if abs(d - centre_z) <= EDGE_ON_TOLERANCE * max(abs(d), abs(centre_z)):
                continue
            try:
                Hinv = np.linalg.inv(plane_homography(Ks, Kt, tgt_from_ref, d))
            except np.linalg.LinAlgError:
                continue
            if np.all(np.isfinite(Hinv)):
                out[i] = Hinv
        return out


class MPIMap:
    """A multiplane image map; implements :class:`verf.maps.base.SceneMap`.

    ``alpha``: (D, 1, h, w) alpha logits; ``color``: (G, 3, h, w) colour logits,
    plane i (0 = farthest) using colour group ``i * G // D``. The textures span the
    reference image ``ref_intrinsics`` (texel 0 at pixel 0, texel w-1 at pixel
    width-1); h and w may be smaller than its size while a fit runs coarse to fine.
    """

    def __init__(
        self,
        geometry: MPIGeometry,
        alpha: torch.Tensor,
        color: torch.Tensor,
        meta: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        _check_geometry(geometry)
        _check_texture(alpha, "alpha")
        _check_texture(color, "color")
        self.geometry = geometry
        self.device = torch.device(device) if device is not None else default_device()
        self.alpha = alpha.detach().to(self.device, torch.float32).contiguous()
        self.color = color.detach().to(self.device, torch.float32).contiguous()
        self.meta = dict(meta or {})
        D = len(geometry.depths)
        if self.alpha.ndim != 4 or self.alpha.shape[:2] != (D, 1) or min(self.alpha.shape[2:]) < 2:
            raise InvalidInputError(f"alpha must be ({D}, 1, h, w) with h, w >= 2, got {tuple(self.alpha.shape)}")
        G = self.color.shape[0] if self.color.ndim == 4 else 0
        if G < 1 or D % G or self.color.shape[1:] != (3, *self.alpha.shape[2:]):
            raise InvalidInputError(f"color must be (G, 3, h, w) with G dividing {D}, got {tuple(self.color.shape)}")

    @property
    def planes(self) -> int:
        return len(self.geometry.depths)

    @property
    def color_groups(self) -> int:
        return int(self.color.shape[0])

    # ------------------------------------------------------------------ sampling (differentiable)

    def sample(self, grid: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Alpha (D, M) and rgb (D, 3, M) at grid (D, M, 2) (normalised texture coordinates).

        Invalid samples (off the texture, behind the camera) get alpha 0, except
        on the farthest plane (index 0), which is opaque and clamps to its border.
        """
        D, M = grid.shape[:2]
        G = self.color_groups
        g = grid.unsqueeze(2)
        logit_a = F.grid_sample(self.alpha, g, mode="bilinear", padding_mode="border", align_corners=True)
        gc = g.reshape(G, (D // G) * M, 1, 2)
        logit_c = F.grid_sample(self.color, gc, mode="bilinear", padding_mode="border", align_corners=True)
        rgb = torch.sigmoid(logit_c.reshape(G, 3, D // G, M).transpose(1, 2).reshape(D, 3, M))
        return _alpha(logit_a.reshape(D, M), valid), rgb

    # ------------------------------------------------------------------ rendering

    def render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """RGB float32 (intrinsics.height, intrinsics.width, 3) in [0, 1] of the camera at world_from_cam.

        On the CPU each plane's RGBA logits are warped by OpenCV (``cv2.warpPerspective``, bilinear, over only the
        bounding box of the pixels the plane covers), squashed by torch's sigmoid and composited back to front by a
        compiled loop over exactly the pixels the torch path counts as on the plane (:func:`_plane_spans`). On a GPU
        the torch path (:meth:`render_reference`) runs. The two agree to 1e-4 (tests/maps/test_mpi.py; at most 5e-5
        on the fern map, from float32 rounding of the sampling coordinates in either path)."""
        return self._render(intrinsics, world_from_cam, with_depth=False)[0]

    def render_with_depth(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``render`` and the expected z-depth (H, W) float32 of the same composite: every pixel's plane depths (along
        the camera's own optical axis) weighted as its colours are. None where the CPU path does not run (a GPU, or a
        camera beyond the farthest plane)."""
        return self._render(intrinsics, world_from_cam, with_depth=True)

    def _render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray,
                with_depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        if not isinstance(intrinsics, Intrinsics):
            raise InvalidInputError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
        T = check_pose(world_from_cam, "world_from_cam")
        if self.device.type != "cpu":
            return self.render_reference(intrinsics, T), None
        h, w = intrinsics.shape
        Hinv = self.geometry.homographies_to_ref(intrinsics, T)
        if np.any(Hinv[0]) and not _in_front(Hinv[0], w, h):
            # The camera is beyond the farthest plane, which the torch path samples at the pixels' raw (not
            # projected) coordinates there; such a pose is far outside any map, so the slow path is fine.
            return self.render_reference(intrinsics, T), None
        tex, far_mean = self._cpu_textures()
        ref = self.geometry.ref_intrinsics
        # reference pixels -> texels (the textures span the reference image and may be coarser while a fit runs)
        to_texel = np.diag([(tex.shape[2] - 1) / (ref.width - 1), (tex.shape[1] - 1) / (ref.height - 1), 1.0])
        depth, ray_z, centre_z = None, None, 0.0
        if with_depth:
            # a pixel's ray K^-1 [u, v, 1] (unit camera z) has reference z  a u + b v + c; it meets the plane at
            # reference depth d at camera z (d - centre_z) / (a u + b v + c)
            ref_from_cam = invert(self.geometry.ref_world_from_cam) @ T
            ray_z = np.ascontiguousarray((ref_from_cam[:3, :3] @ np.linalg.inv(intrinsics.K))[2])
            centre_z = float(ref_from_cam[2, 3])
        if np.any(Hinv[0]):
            far = _warp(tex[0], to_texel @ Hinv[0], 0, 0, w, h)
            out = _sigmoid_rgb(far)
            if with_depth:
                depth = np.empty((h, w), np.float32)
                _plane_z(depth, ray_z, float(self.geometry.depths[0]) - centre_z)
        else:  # the camera sits on the farthest plane: its mean colour
            out = np.ascontiguousarray(np.broadcast_to(far_mean, (h, w, 3)))
        lo, hi = np.empty(h, np.int64), np.empty(h, np.int64)
        for i in range(1, self.planes):  # back to front
            if not np.any(Hinv[i]):  # edge-on: covers nothing
                continue
            v0, v1, u0, u1 = _plane_spans(Hinv[i], ref.width, ref.height, w, h, lo, hi)
            if v1 <= v0:
                continue
            rgba = _sigmoid_in_place(_warp(tex[i], to_texel @ Hinv[i], u0, v0, u1 - u0, v1 - v0))
            _over(out, rgba, lo, hi, u0, v0, v1)
            if depth is not None:
                _over_z(depth, rgba, lo, hi, u0, v0, v1, ray_z, float(self.geometry.depths[i]) - centre_z)
        return np.clip(out, 0.0, 1.0, out=out), depth

    def reliability(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> dict:
        """The map's own view of itself at a pose (the optional hook of verf.monitors.reliability): how far the camera
        is from the reference view (``ref_distance_baselines``) and from the nearest training camera
        (``train_distance_baselines``), in units of the capture's baseline (the median distance between neighbouring
        training cameras). An MPI is exact only near its reference view; away from the views it was fitted on its
        layers separate into ghosts. Maps fitted before verf recorded the training cameras give only the first."""
        T = check_pose(world_from_cam, "world_from_cam")
        c = T[:3, 3]
        centres = np.asarray(self.meta.get("train_centres") or [], dtype=np.float64).reshape(-1, 3)
        out = {}
        if len(centres) >= 2:
            d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
            np.fill_diagonal(d, np.inf)
            baseline = float(np.median(d.min(axis=1)))
            if baseline > 0:
                out["train_distance_baselines"] = float(np.linalg.norm(centres - c, axis=1).min() / baseline)
                out["ref_distance_baselines"] = float(np.linalg.norm(self.geometry.ref_world_from_cam[:3, 3] - c)
                                                      / baseline)
        return out

    def _cpu_textures(self) -> tuple[np.ndarray, np.ndarray]:
        """(per-plane RGBA logits (D, h, w, 4) float32, the farthest plane's mean colour (3,) float32).

        One 4-channel texture per plane (its alpha and its colour group's rgb, channels last) so that one OpenCV warp
        samples all four at once; cached, and rebuilt when a texture is replaced or changed in place (torch's
        version counter), as a fit does.
        """
        key = (self.alpha, self.alpha._version, self.color, self.color._version)  # the tensors themselves, not id()s
        cached = getattr(self, "_cpu_cache", None)
        if cached is None or not (cached[0][0] is key[0] and cached[0][2] is key[2]
                                  and (cached[0][1], cached[0][3]) == (key[1], key[3])):
            cached = self._cpu_cache = None  # free the old textures before building the new ones
            a, c = self.alpha.detach().numpy(), self.color.detach().numpy()
            D, G = self.planes, self.color_groups
            rgba = np.empty((D, *a.shape[2:], 4), dtype=np.float32)
            for i in range(D):  # plane by plane: no full-size temporary beside the result
                rgba[i, ..., 0] = a[i, 0]
                rgba[i, ..., 1:] = c[i * G // D].transpose(1, 2, 0)
            far_mean = torch.sigmoid(self.color.detach()[0]).mean(dim=(1, 2)).numpy().astype(np.float32)
            cached = self._cpu_cache = (key, (rgba, far_mean))
        return cached[1]

    def render_reference(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        """:meth:`render` with torch ``grid_sample``, plane by plane back to front (the GPU path, and the
        reference the CPU kernel is tested against)."""
        if not isinstance(intrinsics, Intrinsics):
            raise InvalidInputError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
        T = check_pose(world_from_cam, "world_from_cam")
        h, w = intrinsics.shape
        ref = self.geometry.ref_intrinsics
        Hinv = self.geometry.homographies_to_ref(intrinsics, T)
        dev = self.device
        u = torch.arange(w, dtype=torch.float64, device=dev).reshape(1, w)
        v = torch.arange(h, dtype=torch.float64, device=dev).reshape(h, 1)
        D, G = self.planes, self.color_groups
        out = torch.zeros(3, h, w, dtype=torch.float32, device=dev)
        with torch.no_grad():
            for i in range(D):  # back to front
                Hi = torch.as_tensor(Hinv[i], device=dev)
                z = Hi[2, 0] * u + Hi[2, 1] * v + Hi[2, 2]
                ok = z > 1e-8
                z = torch.where(ok, z, torch.ones_like(z))
                gx = (Hi[0, 0] * u + Hi[0, 1] * v + Hi[0, 2]) / z * (2.0 / (ref.width - 1)) - 1.0
                gy = (Hi[1, 0] * u + Hi[1, 1] * v + Hi[1, 2]) / z * (2.0 / (ref.height - 1)) - 1.0
                grid = torch.stack([gx, gy], dim=-1).to(torch.float32).unsqueeze(0)  # (1, h, w, 2)
                g = i * G // D
                rgb = torch.sigmoid(
                    F.grid_sample(self.color[g : g + 1], grid, mode="bilinear", padding_mode="border", align_corners=True)[0]
                )
                if i == 0:
                    if not np.any(Hinv[0]):  # the camera sits on the farthest plane: its mean colour
                        rgb = torch.sigmoid(self.color[0]).mean(dim=(1, 2)).reshape(3, 1, 1).expand(3, h, w)
                    out = rgb
                    continue
                la = F.grid_sample(self.alpha[i : i + 1], grid, mode="bilinear", padding_mode="border", align_corners=True)
                inside = ok & (gx.abs() <= 1.0) & (gy.abs() <= 1.0)
                a = torch.sigmoid(la[0]) * inside.to(torch.float32)
                out = out + a * (rgb - out)
        return out.permute(1, 2, 0).clamp(0.0, 1.0).cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------ files

    def to_payload(self) -> dict[str, Any]:
        """A dict of tensors and a JSON string that :func:`torch.load` reads with ``weights_only=True``."""
        g = self.geometry
        meta = {
            **self.meta,
            "ref_world_from_cam": g.ref_world_from_cam.tolist(),
            "ref_intrinsics": {k: float(v) for k, v in g.ref_intrinsics.to_dict().items()},
            "depths": [float(d) for d in g.depths],
        }
        tensors = {"alpha": self.alpha.detach().cpu().contiguous(), "color": self.color.detach().cpu().contiguous()}
        return {"format": FORMAT, "version": VERSION, "tensors": tensors, "meta": json.dumps(meta)}

    def save(self, path: str | Path) -> Path:
        """Write the map atomically (temporary file in the same folder, then os.replace)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            torch.save(self.to_payload(), tmp)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path


def _check_geometry(geometry: object) -> None:
    """InvalidInputError unless geometry is an MPIGeometry with a rigid pose, an Intrinsics and sane depths."""
    if not isinstance(geometry, MPIGeometry):
        raise InvalidInputError(f"geometry must be an MPIGeometry, got {type(geometry).__name__}")
    geometry.ref_world_from_cam = check_pose(geometry.ref_world_from_cam, "MPI ref_world_from_cam")
    if not isinstance(geometry.ref_intrinsics, Intrinsics):
        raise InvalidInputError(f"MPI ref_intrinsics must be an Intrinsics, got {type(geometry.ref_intrinsics).__name__}")
    try:
        depths = np.asarray(geometry.depths)
    except (TypeError, ValueError, RecursionError):
        raise InvalidInputError("MPI depths must be a list of numbers") from None
    if depths.dtype.kind not in "iuf" or depths.ndim != 1:
        raise InvalidInputError(f"MPI depths must be a 1-D list of numbers, got {depths.dtype} of shape {depths.shape}")
    depths = depths.astype(np.float64)
    if len(depths) < 2 or not np.all(np.isfinite(depths)) or not np.all(np.diff(depths) < 0) or depths[-1] <= 0 \
            or depths[0] > 1e15:
        raise InvalidInputError("MPI depths must be finite, positive, at least 2 and decreasing (back to front)")
    geometry.depths = depths


def _check_texture(t: object, name: str) -> None:
    """InvalidInputError unless t is a dense, real, finite tensor that holds its data (not on the meta device)."""
    if not isinstance(t, torch.Tensor):
        raise InvalidInputError(f"{name} must be a torch tensor, got {type(t).__name__}")
    if t.layout != torch.strided:
        raise InvalidInputError(f"{name} must be a dense tensor, got layout {t.layout}")
    if t.device.type == "meta":
        raise InvalidInputError(f"{name} is a meta-device tensor (shape only, no values); save the map's real tensors")
    if not t.dtype.is_floating_point:
        raise InvalidInputError(f"{name} must hold real floating-point logits, got dtype {t.dtype}")
    if t.numel() == 0 or not bool(torch.isfinite(t).all()):
        raise InvalidInputError(f"{name} is empty or holds NaN or infinite values")


def _alpha(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Alpha (D, M) from logits: zero where invalid, one on the farthest plane (index 0)."""
    alpha = torch.sigmoid(logits) * valid
    return torch.cat([torch.ones_like(alpha[:1]), alpha[1:]], dim=0)


def composite(alpha: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """Over-composite back to front. alpha (D, M), rgb (D, 3, M), plane 0 farthest -> (3, M)."""
    # transmittance in front of plane i: product of (1 - alpha_j) over the nearer planes j > i
    one_minus = torch.flip(1.0 - alpha, dims=[0])
    trans = torch.cumprod(torch.cat([torch.ones_like(one_minus[:1]), one_minus[:-1]], dim=0), dim=0)
    weights = alpha * torch.flip(trans, dims=[0])
    return (weights.unsqueeze(1) * rgb).sum(dim=0)


# --------------------------------------------------------------------------- the CPU render kernel


def _in_front(Hinv: np.ndarray, w: int, h: int) -> bool:
    """Whether every pixel centre of a w x h image is in front of the plane's camera (third coordinate > 1e-8).

    The third coordinate is linear in (u, v), so its minimum over the image is at a corner.
    """
    z = Hinv[2, 0] * np.array([0.0, w - 1.0, 0.0, w - 1.0]) + Hinv[2, 1] * np.array([0.0, 0.0, h - 1.0, h - 1.0])
    return bool(np.all(z + Hinv[2, 2] > 1e-8))


TORCH_GRAIN = 32768
"""torch runs an element-wise op on one thread below this many elements (``at::internal::GRAIN_SIZE``)."""


def _sigmoid_in_place(a: np.ndarray) -> np.ndarray:
    """torch's sigmoid of a C-contiguous float32 array, in place, in slices of fewer than ``TORCH_GRAIN`` elements so
    that each runs on the calling thread, without waking torch's OpenMP threads 32 times a render. On 2 cores with the
    other one busy, one call on a 378x504x4 plane took 7.4 ms against 1.1 ms in slices (the threads' spin-wait);
    0.7 ms with torch on one thread. The slices are whole multiples of 64 elements (torch's vector loop takes 16 or 32
    at a time and the rest one by one), so the values are torch's on one thread, bit for bit."""
    flat = torch.from_numpy(a.reshape(-1))
    step = (TORCH_GRAIN - 1) // 64 * 64
    for i in range(0, flat.shape[0], step):
        flat[i:i + step].sigmoid_()
    return a


def _sigmoid_rgb(rgba: np.ndarray) -> np.ndarray:
    """torch's sigmoid of the rgb channels of an (h, w, 4) float32 array into a new (h, w, 3) one, in slices as
    :func:`_sigmoid_in_place` (torch's strided kernel, as the one call on ``rgba[..., 1:]`` was)."""
    src = torch.from_numpy(rgba)[..., 1:]
    out = np.empty((*rgba.shape[:2], 3), np.float32)
    rows = max(1, (TORCH_GRAIN - 1) // max(1, 3 * rgba.shape[1]))
    for r in range(0, rgba.shape[0], rows):
        out[r:r + rows] = src[r:r + rows].sigmoid().numpy()
    return out


def _warp(tex: np.ndarray, Hinv: np.ndarray, u0: int, v0: int, w: int, h: int) -> np.ndarray:
    """Bilinear samples (h, w, C) of tex (hr, wr, C) at ``Hinv [u0 + u, v0 + v, 1]`` (border clamped).

    OpenCV 5 interpolates float32 images in floating point (no fixed-point weights): it matches
    ``grid_sample(align_corners=True, padding_mode="border")`` to float32 rounding of the coordinates.
    """
    shift = np.array([[1.0, 0.0, u0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
    return cv2.warpPerspective(tex, Hinv @ shift, (int(w), int(h)), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)


@njit(cache=True, nogil=True)
def _on_plane(H, u, v, sx, sy):  # pragma: no cover (compiled)
    """The torch path's test, to the same float64 operations: pixel (u, v) pulls back onto the texture."""
    z = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    if not z > 1e-8:
        return False
    gx = (H[0, 0] * u + H[0, 1] * v + H[0, 2]) / z * sx - 1.0
    gy = (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / z * sy - 1.0
    return abs(gx) <= 1.0 and abs(gy) <= 1.0


@njit(cache=True, nogil=True)
def _plane_spans(H, wr, hr, w, h, lo, hi):  # pragma: no cover (compiled)
    """Per row v, the pixels [lo[v], hi[v]) that plane homography H (target -> reference) puts on the texture.

    On the texture means in front of the camera (z > 1e-8) and inside the reference image [0, wr-1] x [0, hr-1]
    (wr x hr: the reference camera's size, which the textures span); with z > 0 these are
    five half-planes in (u, v), so each row's set is one interval. It is solved in float64 and its ends are then
    moved to where :func:`_on_plane` (the torch path's own test) changes, so the pixel sets are identical.
    Returns the bounding box (v0, v1, u0, u1) of the covered pixels (v1 <= v0 when none).
    """
    sx, sy = 2.0 / (wr - 1), 2.0 / (hr - 1)
    v0, v1, u0, u1 = h, 0, w, 0
    for v in range(h):
        fv = float(v)
        lo_f, hi_f = 0.0, w - 1.0
        # f(u) = A u + B >= 0 for: z - 1e-8, x, (wr-1) z - x, y, (hr-1) z - y  (x, y, z: rows of H [u, v, 1])
        za, zb = H[2, 0], H[2, 1] * fv + H[2, 2]
        xa, xb = H[0, 0], H[0, 1] * fv + H[0, 2]
        ya, yb = H[1, 0], H[1, 1] * fv + H[1, 2]
        empty = False
        for k in range(5):
            if k == 0:
                A, B = za, zb - 1e-8
            elif k == 1:
                A, B = xa, xb
            elif k == 2:
                A, B = (wr - 1) * za - xa, (wr - 1) * zb - xb
            elif k == 3:
                A, B = ya, yb
            else:
                A, B = (hr - 1) * za - ya, (hr - 1) * zb - yb
            if A > 0.0:
                lo_f = max(lo_f, -B / A)
            elif A < 0.0:
                hi_f = min(hi_f, -B / A)
            elif B < 0.0:
                empty = True
        a, b = 0, 0
        if not empty and lo_f <= hi_f + 2.0:
            c0 = int(max(0.0, min(w - 1.0, math.floor(lo_f) - 1.0)))
            c1 = int(max(0.0, min(w - 1.0, math.ceil(hi_f) + 1.0)))
            # the float solve is within a pixel of the exact ends: find them with the torch path's test
            a = c0
            while a <= c1 and not _on_plane(H, float(a), fv, sx, sy):
                a += 1
            if a <= c1:
                while a > 0 and _on_plane(H, float(a - 1), fv, sx, sy):
                    a -= 1
                b = c1
                while b >= a and not _on_plane(H, float(b), fv, sx, sy):
                    b -= 1
                b += 1
                while b < w and _on_plane(H, float(b), fv, sx, sy):
                    b += 1
            else:
                a = 0
        lo[v], hi[v] = a, b
        if b > a:
            v0, v1, u0, u1 = min(v0, v), max(v1, v + 1), min(u0, a), max(u1, b)
    return v0, v1, u0, u1


@njit(cache=True, fastmath=True, nogil=True)
def _over(out, rgba, lo, hi, u0, v0, v1):  # pragma: no cover (compiled)
    """Composite one plane over out (h, w, 3) on rows v0..v1-1, pixels lo[v]..hi[v]-1: ``out += a (rgb - out)``.

    rgba (v1 - v0, *, 4) holds the plane's sigmoid-ed samples of the box starting at pixel (u0, v0); all finite
    and in [0, 1], so fastmath (fused multiply-adds, about 10 % faster here) changes only the last bit. No numba
    threads: their launch, 32 times a render, cost more than they gained once the other core was busy.
    """
    for v in range(v0, v1):
        r = rgba[v - v0]
        o = out[v]
        for u in range(lo[v], hi[v]):
            p = r[u - u0]
            a = p[0]
            o[u, 0] += a * (p[1] - o[u, 0])
            o[u, 1] += a * (p[2] - o[u, 1])
            o[u, 2] += a * (p[3] - o[u, 2])


@njit(cache=True, nogil=True)
def _plane_z(depth, ray_z, num):  # pragma: no cover (compiled)
    """depth[v, u] = the camera z at which pixel (u, v)'s ray meets a plane: num / (ray_z . [u, v, 1]) (inf when
    the plane is behind it)."""
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            den = ray_z[0] * u + ray_z[1] * v + ray_z[2]
            z = num / den if den != 0.0 else math.inf
            depth[v, u] = z if z > 0.0 else math.inf


@njit(cache=True, nogil=True)
def _over_z(depth, rgba, lo, hi, u0, v0, v1, ray_z, num):  # pragma: no cover (compiled)
    """Composite one plane's depth over ``depth`` as :func:`_over` does its colour: ``d += a (z - d)``, z the camera
    z at which the pixel's ray meets the plane (``_plane_z``)."""
    for v in range(v0, v1):
        r = rgba[v - v0]
        for u in range(lo[v], hi[v]):
            den = ray_z[0] * u + ray_z[1] * v + ray_z[2]
            if den > 0.0 and num / den > 0.0 and math.isfinite(depth[v, u]):
                depth[v, u] += r[u - u0, 0] * (num / den - depth[v, u])


# --------------------------------------------------------------------------- loading


def _fail(path: Path, why: str) -> MapLoadError:
    return MapLoadError(f"cannot load MPI map {path}: {why}")


def load_mpi(path: str | Path, device: torch.device | str | None = None) -> MPIMap:
    """Read a map written by :meth:`MPIMap.save` (no code is unpickled: ``weights_only=True``).

    Raises MapLoadError for a missing, truncated, corrupt or foreign file.
    """
    path = Path(path)
    try:
        exists = path.is_file()
    except (OSError, ValueError):
        exists = False
    if not exists:
        raise _fail(path, "the file does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # torch's text here advises weights_only=False, which verf never does
        raise _fail(path, "the file is corrupt, or holds objects other than tensors and plain values (verf loads maps "
                          "with torch.load(weights_only=True) and runs no code from them)") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as e:
        raise _fail(path, f"the file is truncated, corrupt or not a torch file ({type(e).__name__}: {e})") from None
    except Exception as e:  # the unpickler of a hostile or foreign file can raise nearly anything
        raise _fail(path, f"the file is not a readable torch file ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("format"), str) or payload["format"] != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        found = found if isinstance(found, (str, type(None))) else type(found).__name__
        raise _fail(path, f"not a {FORMAT} file (format tag {found!r}); was it written by MPIMap.save?")
    version = payload.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION or version < 1:
        raise _fail(path, f"file version {version!r}; this verf reads versions 1..{VERSION} (upgrade verf)")
    try:
        meta = json.loads(payload["meta"])
        tensors = payload["tensors"]
        geometry = MPIGeometry(
            ref_world_from_cam=check_pose(np.asarray(meta["ref_world_from_cam"]), "ref_world_from_cam"),
            ref_intrinsics=Intrinsics.from_dict(meta["ref_intrinsics"]),
            depths=np.asarray(meta["depths"], dtype=np.float64),
        )
        alpha, color = tensors["alpha"], tensors["color"]
        if not (isinstance(alpha, torch.Tensor) and isinstance(color, torch.Tensor)):
            raise TypeError("alpha and color must be tensors")
        return MPIMap(geometry, alpha, color, meta=meta, device=device)
    except (KeyError, TypeError, ValueError, IndexError, json.JSONDecodeError, InvalidInputError) as e:
        raise _fail(path, f"the contents are inconsistent ({type(e).__name__}: {e})") from None
    except RecursionError:
        raise _fail(path, "the metadata JSON is nested too deeply") from None
