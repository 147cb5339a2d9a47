"""A 3D Gaussian Splatting map: the user's own ``.ply`` (or ``.splat``), rendered on the CPU.

A robotics team builds its map with INRIA's reference code, nerfstudio's splatfacto
or gsplat, on a GPU, and ships the ``.ply``. verf takes that file as it is.

Files
-----
- The INRIA ``.ply`` (also what splatfacto's export and gsplat's examples write): one
  ``vertex`` element with ``x y z``, ``f_dc_0..2`` and ``f_rest_*`` (spherical-harmonic
  colour of degree 0-3; ``f_rest`` is stored channel-major: all coefficients of R, then G,
  then B), ``opacity`` (a logit), ``scale_0..2`` (logs) and ``rot_0..3`` (a wxyz quaternion,
  not normalised). Read with ``plyfile``: binary little- or big-endian and ASCII all load.
- The web viewers' ``.splat`` (antimatter15/splat): 32 bytes per Gaussian, position
  3 x float32, linear scale 3 x float32, RGBA 4 x uint8 (colour is ``0.5 + C0 f_dc``,
  alpha is ``sigmoid(opacity)``), rotation 4 x uint8 (wxyz, ``q * 128 + 128``).

A bad file (missing, truncated, foreign, a missing property, NaN or inf, zero Gaussians,
a header claiming more Gaussians than ``max_gaussians``) raises :class:`MapLoadError`
before anything large is allocated.

Rendering
---------
The reference 3DGS image formation (see :mod:`verf.maps._splat_kernel`): EWA projection
with the pinhole Jacobian and the 0.3 px dilation, a 3-sigma extent, 16x16 tiles in depth
order, front-to-back compositing (alpha < 1/255 skipped, clamped at 0.99, stop at
transmittance 1e-4), view-dependent SH colour over a background colour, and OpenCV pixel
centres as everywhere in verf (the ray of pixel (u, v) passes through ``K^-1 [u, v, 1]``).
It also renders expected depth (``sum w_i z_i / sum w_i``, camera z).

On the CPU a numba tile rasteriser runs (parallel, compiled once per machine into numba's
cache, loaded once per process). When torch sees CUDA and gsplat is installed, gsplat's
``rasterization`` renders instead (``backend="auto"``); its pixel centres sit at +0.5, so
the principal point is shifted by half a pixel for it.
"""

from __future__ import annotations

import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.errors import BackendUnavailableError, InvalidInputError, MapLoadError
from verf.poses import check_pose, invert

SH_C0 = 0.28209479177387814
MAX_GAUSSIANS = 50_000_000
"""Files claiming more Gaussians than this are refused before anything is allocated (about 12 GB of SH-3 floats)."""
SPLAT_RECORD_BYTES = 32


# --------------------------------------------------------------------------- the data


@dataclass
class GaussianSplats:
    """A set of 3-D Gaussians in world units (float32 storage; rendering computes in float64)."""

    means: np.ndarray  # (N, 3) world positions
    quats: np.ndarray  # (N, 4) rotation, w x y z, unit norm
    scales: np.ndarray  # (N, 3) standard deviations along the rotated axes (linear, > 0)
    opacities: np.ndarray  # (N,) in [0, 1]
    sh: np.ndarray  # (N, K, 3) SH coefficients, K = (degree + 1)^2; sh[:, 0] is the DC term
    name: str = "gaussians"

    def __post_init__(self) -> None:
        self.means = np.ascontiguousarray(self.means, dtype=np.float32)
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise InvalidInputError(f"means must be (N, 3), got {self.means.shape}")
        if n == 0:
            raise InvalidInputError("a Gaussian map needs at least one Gaussian")
        self.quats = np.ascontiguousarray(self.quats, dtype=np.float32)
        self.scales = np.ascontiguousarray(self.scales, dtype=np.float32)
        self.opacities = np.ascontiguousarray(self.opacities, dtype=np.float32).reshape(-1)
        self.sh = np.ascontiguousarray(self.sh, dtype=np.float32)
        if self.sh.ndim == 2:
            self.sh = self.sh.reshape(n, 1, 3)
        for nm, a, shape in (("quats", self.quats, (n, 4)), ("scales", self.scales, (n, 3)),
                             ("opacities", self.opacities, (n,))):
            if a.shape != shape:
                raise InvalidInputError(f"{nm} must have shape {shape}, got {a.shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3 or self.sh.shape[1] not in (1, 4, 9, 16):
            raise InvalidInputError(f"sh must be (N, K, 3) with K in 1, 4, 9, 16, got {self.sh.shape}")
        for nm in ("means", "quats", "scales", "opacities", "sh"):
            bad = ~np.isfinite(getattr(self, nm))
            if bad.any():
                raise InvalidInputError(f"{nm} holds {int(bad.sum())} non-finite values")
        norms = np.linalg.norm(self.quats, axis=1)
        if (norms <= 0).any():
            raise InvalidInputError(f"{int((norms <= 0).sum())} quaternions are zero")
        self.quats /= norms[:, None]
        if (self.scales <= 0).any():
            raise InvalidInputError("scales must be positive (linear standard deviations)")
        if (self.opacities < 0).any() or (self.opacities > 1).any():
            raise InvalidInputError("opacities must lie in [0, 1] (sigmoid of the stored logit)")

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    @property
    def rgb_dc(self) -> np.ndarray:
        """The view-independent colour ``0.5 + C0 * dc``, clamped to [0, 1] (N, 3)."""
        return np.clip(0.5 + SH_C0 * self.sh[:, 0], 0.0, 1.0)

    def subset(self, idx) -> "GaussianSplats":
        return GaussianSplats(self.means[idx], self.quats[idx], self.scales[idx], self.opacities[idx], self.sh[idx], self.name)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # stable for large |x|


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-7, 1 - 1e-7)
    return np.log(p / (1 - p))


# --------------------------------------------------------------------------- INRIA .ply


def _ply_header(path: Path, max_gaussians: int) -> tuple[str, int, int, list[tuple[str, str]]]:
    """Parse the header without reading the body: format, vertex count, header bytes, vertex properties."""
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply"):
        raise MapLoadError(f"{path} is not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise MapLoadError(f"{path}: PLY header has no 'end_header' in its first 64 KiB (truncated or corrupt)")
    nl = head.find(b"\n", end)
    header_bytes = nl + 1 if nl >= 0 else len(head)
    fmt, count, props, element = None, None, [], None
    for raw in head[:end].decode("ascii", errors="replace").splitlines():
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) >= 3:
            element = tok[1]
            if element == "vertex":
                try:
                    count = int(tok[2])
                except ValueError:
                    raise MapLoadError(f"{path}: vertex count {tok[2]!r} is not an integer") from None
        elif tok[0] == "property" and element == "vertex":
            if len(tok) >= 2 and tok[1] == "list":
                raise MapLoadError(f"{path}: vertex property {tok[-1]} is a list; a Gaussian-splat PLY has scalar properties only")
            if len(tok) >= 3:
                props.append((tok[2], tok[1]))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise MapLoadError(f"{path}: unknown PLY format {fmt!r}")
    if count is None:
        raise MapLoadError(f"{path}: the PLY has no 'vertex' element (a Gaussian-splat PLY stores one Gaussian per vertex)")
    if count <= 0:
        raise MapLoadError(f"{path}: the PLY holds zero Gaussians")
    if count > max_gaussians:
        raise MapLoadError(f"{path}: the header claims {count:,} Gaussians, more than the limit of {max_gaussians:,}; "
                           f"refusing to allocate (raise max_gaussians if the file is real)")
    size = path.stat().st_size
    if fmt != "ascii":
        sizes = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
                 "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
        try:
            row = sum(sizes[t] for _, t in props)
        except KeyError as e:
            raise MapLoadError(f"{path}: unknown PLY property type {e}") from None
        if size < header_bytes + count * row:
            raise MapLoadError(f"{path} is truncated: the header claims {count:,} Gaussians of {row} bytes "
                               f"({header_bytes + count * row:,} bytes in all) but the file has {size:,} bytes")
    elif count > size // 2:
        raise MapLoadError(f"{path}: the header claims {count:,} Gaussians but the ASCII file has only {size:,} bytes")
    return fmt, count, header_bytes, props


def load_ply(path: str | os.PathLike, max_gaussians: int = MAX_GAUSSIANS, drop_nonfinite: bool = False) -> GaussianSplats:
    """Read an INRIA-format 3DGS ``.ply`` (binary either endianness, or ASCII) into linear, normalised form.

    ``drop_nonfinite`` drops Gaussians holding NaN or inf instead of refusing the file.
    """
    from plyfile import PlyData

    p = Path(path)
    if not p.is_file():
        raise MapLoadError(f"Gaussian-splat map not found: {p}")
    _, count, _, props = _ply_header(p, max_gaussians)
    names = {n for n, _ in props}
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [n for n in need if n not in names]
    if missing:
        raise MapLoadError(f"{p}: missing PLY properties {missing}; an INRIA 3DGS .ply has x y z, f_dc_0..2, "
                           f"f_rest_*, opacity, scale_0..2, rot_0..3")
    n_rest = len([n for n in names if n.startswith("f_rest_")])
    if n_rest not in (0, 9, 24, 45) or any(f"f_rest_{i}" not in names for i in range(n_rest)):
        raise MapLoadError(f"{p}: {n_rest} f_rest_* properties; SH degree 0, 1, 2, 3 needs 0, 9, 24 or 45 "
                           f"(numbered f_rest_0 upwards)")
    try:
        v = PlyData.read(str(p))["vertex"].data
    except Exception as e:  # plyfile raises PlyParseError, ValueError, EOFError ...
        raise MapLoadError(f"cannot read {p}: truncated or corrupt PLY ({type(e).__name__}: {e})") from None
    if len(v) != count:
        raise MapLoadError(f"{p}: read {len(v)} Gaussians but the header claims {count}")

    def col(name):
        return np.asarray(v[name], dtype=np.float64)

    means = np.stack([col("x"), col("y"), col("z")], axis=1)
    dc = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=1)
    k = n_rest // 3
    sh = np.empty((count, 1 + k, 3))
    sh[:, 0] = dc
    if k:
        rest = np.stack([col(f"f_rest_{i}") for i in range(n_rest)], axis=1).reshape(count, 3, k)
        sh[:, 1:] = rest.transpose(0, 2, 1)
    logit = col("opacity")
    log_scale = np.stack([col(f"scale_{i}") for i in range(3)], axis=1)
    quats = np.stack([col(f"rot_{i}") for i in range(4)], axis=1)
    bad = ~(np.isfinite(means).all(1) & np.isfinite(sh).all((1, 2)) & np.isfinite(logit)
            & np.isfinite(log_scale).all(1) & np.isfinite(quats).all(1))
    if bad.any():
        if not drop_nonfinite:
            raise MapLoadError(f"{p}: {int(bad.sum())} of {count} Gaussians hold NaN or inf values "
                               f"(load with drop_nonfinite=True to drop them)")
        keep = ~bad
        if not keep.any():
            raise MapLoadError(f"{p}: every Gaussian holds NaN or inf values")
        means, sh, logit, log_scale, quats = means[keep], sh[keep], logit[keep], log_scale[keep], quats[keep]
    qn = np.linalg.norm(quats, axis=1)
    if (qn <= 0).any():
        raise MapLoadError(f"{p}: {int((qn <= 0).sum())} Gaussians have a zero rotation quaternion")
    scales = np.exp(np.clip(log_scale, -60.0, 60.0))
    try:
        return GaussianSplats(means, quats / qn[:, None], scales, _sigmoid(logit), sh, name=p.stem)
    except InvalidInputError as e:
        raise MapLoadError(f"{p}: {e}") from None


def save_ply(splats: GaussianSplats, path: str | os.PathLike) -> None:
    """Write the INRIA format (binary little-endian, the reference trainer's layout), atomically."""
    from plyfile import PlyData, PlyElement

    path = os.fspath(path)
    n, k = len(splats), splats.sh.shape[1] - 1
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * k)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    rest = splats.sh[:, 1:].transpose(0, 2, 1).reshape(n, 3 * k)
    cols = np.concatenate([
        splats.means, np.zeros((n, 3), np.float32), splats.sh[:, 0], rest,
        _logit(splats.opacities)[:, None], np.log(splats.scales), splats.quats,
    ], axis=1).astype(np.float32)
    arr = np.empty(n, dtype=[(nm, "<f4") for nm in names])
    for i, nm in enumerate(names):
        arr[nm] = cols[:, i]
    tmp = path + ".tmp"
    PlyData([PlyElement.describe(arr, "vertex")], byte_order="<").write(tmp)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- .splat


def load_splat(path: str | os.PathLike, max_gaussians: int = MAX_GAUSSIANS) -> GaussianSplats:
    """Read the web viewers' 32-byte-per-Gaussian ``.splat`` (SH degree 0)."""
    p = Path(path)
    if not p.is_file():
        raise MapLoadError(f"Gaussian-splat map not found: {p}")
    size = p.stat().st_size
    if size == 0:
        raise MapLoadError(f"{p}: the .splat file is empty (zero Gaussians)")
    if size % SPLAT_RECORD_BYTES:
        raise MapLoadError(f"{p}: {size} bytes is not a whole number of 32-byte .splat records (truncated or not a .splat)")
    n = size // SPLAT_RECORD_BYTES
    if n > max_gaussians:
        raise MapLoadError(f"{p}: {n:,} Gaussians is more than the limit of {max_gaussians:,}")
    rec = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
    data = np.fromfile(p, dtype=rec)
    means = data["pos"].astype(np.float64)
    scales = data["scale"].astype(np.float64)
    rgba = data["rgba"].astype(np.float64) / 255.0
    quats = (data["rot"].astype(np.float64) - 128.0) / 128.0
    bad = ~(np.isfinite(means).all(1) & np.isfinite(scales).all(1))
    if bad.any():
        raise MapLoadError(f"{p}: {int(bad.sum())} of {n} Gaussians hold NaN or inf positions or scales")
    if (scales <= 0).any():
        raise MapLoadError(f"{p}: {int((scales <= 0).any(1).sum())} Gaussians have a scale <= 0 (a .splat stores linear scales)")
    qn = np.linalg.norm(quats, axis=1)
    quats[qn == 0] = (1.0, 0.0, 0.0, 0.0)  # uint8 quantisation can zero a quaternion; identity is its nearest
    sh = ((rgba[:, :3] - 0.5) / SH_C0)[:, None, :]
    return GaussianSplats(means, quats, scales, rgba[:, 3], sh, name=p.stem)


def save_splat(splats: GaussianSplats, path: str | os.PathLike) -> None:
    """Write the web viewers' ``.splat`` (DC colour only; SH rest dropped), atomically."""
    path = os.fspath(path)
    rec = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
    out = np.empty(len(splats), rec)
    out["pos"] = splats.means
    out["scale"] = splats.scales
    rgba = np.concatenate([splats.rgb_dc, splats.opacities[:, None]], axis=1)
    out["rgba"] = np.clip(np.round(rgba * 255.0), 0, 255).astype(np.uint8)
    out["rot"] = np.clip(np.round(splats.quats * 128.0 + 128.0), 0, 255).astype(np.uint8)
    tmp = path + ".tmp"
    out.tofile(tmp)
    os.replace(tmp, path)


def is_ply(path: Path, head: bytes) -> bool:
    return head.startswith(b"ply\n") or head.startswith(b"ply\r\n")


def looks_like_splat(path: Path, head: bytes) -> bool:
    """``.splat`` has no magic bytes: a whole number of 32-byte records whose first 24 bytes are finite floats."""
    size = path.stat().st_size
    if size == 0 or size % SPLAT_RECORD_BYTES or len(head) < SPLAT_RECORD_BYTES or head.startswith((b"ply", b"PK")):
        return False
    vals = struct.unpack("<6f", head[:24])
    return all(np.isfinite(vals)) and all(s > 0 for s in vals[3:])


def load_gaussian_map(path: str | os.PathLike, **config) -> "GaussianMap":
    """A :class:`GaussianMap` from a ``.ply`` or ``.splat`` (told apart by the PLY magic)."""
    p = Path(path)
    if not p.is_file():
        raise MapLoadError(f"Gaussian-splat map not found: {p}")
    with open(p, "rb") as f:
        head = f.read(64)
    splats = load_ply(p) if is_ply(p, head) else load_splat(p)
    return GaussianMap(splats, GaussianRenderConfig(**config))


# --------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class GaussianRenderConfig:
    """How a Gaussian map renders."""

    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Colour behind the Gaussians (RGB in [0, 1]); the reference trainer uses black or white."""
    near: float = 0.01
    """Gaussians nearer than this camera depth (scene units) are culled (gsplat's default; INRIA uses 0.2)."""
    far: float = 1e10
    """Gaussians farther than this are culled."""
    eps2d: float = 0.3
    """The low-pass dilation added to the 2-D covariance's diagonal, px^2 (the reference's 0.3)."""
    depth_alpha_min: float = 0.5
    """``render_depth`` gives +inf where the accumulated opacity is below this."""
    backend: Literal["auto", "numba", "gsplat"] = "auto"
    """auto: gsplat when torch sees CUDA and gsplat is installed, else the numba CPU kernel."""
    threads: int = 0
    """numba threads for the CPU kernel (0: numba's default, every core)."""

    def __post_init__(self) -> None:
        check_types(self)


@dataclass
class SplatRender:
    """One render: colour over the background, expected depth, accumulated opacity."""

    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (H, W) float32 expected camera-z depth; +inf where alpha < depth_alpha_min
    alpha: np.ndarray  # (H, W) float32, 1 - final transmittance
    n_visible: int = 0
    """Gaussians inside the view after culling (numba backend)."""
    n_intersections: int = 0
    """(Gaussian, tile) pairs (numba backend)."""
    seconds: dict = field(default_factory=dict)
    """Wall time per stage: preprocess, sort, bin, rasterise (numba backend)."""


def gsplat_cuda_available() -> bool:
    """True when torch sees a CUDA device and gsplat imports (the capability probe of backend='auto')."""
    try:
        import torch

        if not torch.cuda.is_available():
            return False
        import gsplat  # noqa: F401

        return True
    except Exception:
        return False


class GaussianMap:
    """SceneMap over :class:`GaussianSplats`: ``render`` RGB, ``render_depth`` expected z-depth, ``render_full``."""

    def __init__(self, splats: GaussianSplats, config: GaussianRenderConfig | None = None):
        self.splats = splats
        self.config = config or GaussianRenderConfig()
        bg = np.asarray(self.config.background, dtype=np.float64)
        if bg.shape != (3,) or not np.isfinite(bg).all() or (bg < 0).any() or (bg > 1).any():
            raise InvalidInputError(f"background must be 3 numbers in [0, 1], got {self.config.background}")
        if not (0 < self.config.near < self.config.far):
            raise InvalidInputError(f"need 0 < near < far, got near={self.config.near}, far={self.config.far}")
        if self.config.backend not in ("auto", "numba", "gsplat"):
            raise InvalidInputError(f"backend must be auto, numba or gsplat, got {self.config.backend!r}")
        self._bg = bg
        self._backend: str | None = None

    def __len__(self) -> int:
        return len(self.splats)

    @property
    def backend(self) -> str:
        if self._backend is None:
            b = self.config.backend
            if b == "auto":
                b = "gsplat" if gsplat_cuda_available() else "numba"
            elif b == "gsplat" and not gsplat_cuda_available():
                raise BackendUnavailableError("backend='gsplat' needs torch with CUDA and gsplat installed "
                                              "(pip install gsplat); use backend='numba' on a CPU")
            self._backend = b
        return self._backend

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_backend"] = None  # decide again in the process that renders
        state.pop("_gs_tensors", None)
        return state

    def render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        return self.render_full(intrinsics, world_from_cam).rgb

    def render_depth(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        return self.render_full(intrinsics, world_from_cam).depth

    def reliability(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> dict:
        """The map's own view of itself at a pose (the optional hook of verf.monitors.reliability), from a render at
        a quarter of the resolution: ``score``, the fraction of pixels covered by opaque splats (accumulated opacity
        >= 0.9), and ``holes``, the fraction the background shows through (< 0.5)."""
        small = intrinsics.scaled(max(8, int(intrinsics.width) // 4), max(8, int(intrinsics.height) // 4))
        alpha = self.render_full(small, world_from_cam).alpha
        return {"score": float(np.mean(alpha >= 0.9)), "holes": float(np.mean(alpha < 0.5))}

    def render_full(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> SplatRender:
        if not isinstance(intrinsics, Intrinsics):
            raise InvalidInputError(f"intrinsics must be verf.Intrinsics, got {type(intrinsics).__name__}")
        T = check_pose(world_from_cam, "world_from_cam")
        cam_from_world = invert(T)
        if self.backend == "gsplat":
            return self._render_gsplat(intrinsics, cam_from_world)
        return self._render_numba(intrinsics, cam_from_world)

    # ---------------------------------------------------------------- numba
    def _render_numba(self, K: Intrinsics, cam_from_world: np.ndarray) -> SplatRender:
        from verf.maps import _splat_kernel as kern

        threads = _set_threads(self.config.threads)
        try:
            s = self.splats
            n = len(s)
            W, H = int(K.width), int(K.height)
            t0 = time.perf_counter()
            xy = np.empty((n, 2))
            depth = np.empty(n)
            conic = np.empty((n, 3))
            rgb = np.empty((n, 3))
            box = np.empty((n, 4), np.int64)
            n_tiles = np.empty(n, np.int64)
            kern.preprocess(s.means, s.quats, s.scales, s.opacities, s.sh, s.sh_degree,
                            np.ascontiguousarray(cam_from_world, dtype=np.float64),
                            float(K.fx), float(K.fy), float(K.cx), float(K.cy), W, H,
                            float(self.config.near), float(self.config.far), float(self.config.eps2d),
                            xy, depth, conic, rgb, box, n_tiles)
            t1 = time.perf_counter()
            vis = np.flatnonzero(n_tiles)
            order = vis[np.argsort(depth[vis], kind="stable")]
            t2 = time.perf_counter()
            offsets, ids = kern.bin_tiles(order, box, n_tiles, W, H)
            t3 = time.perf_counter()
            out_rgb = np.empty((H, W, 3))
            out_d = np.empty((H, W))
            out_a = np.empty((H, W))
            kern.rasterise(offsets, ids, xy, conic, s.opacities, rgb, depth, box, W, H, self._bg, 16,
                           out_rgb, out_d, out_a)
            t4 = time.perf_counter()
        finally:
            _restore_threads(threads)
        return self._finish(out_rgb, out_d, out_a, len(vis), int(offsets[-1]),
                            {"preprocess": t1 - t0, "sort": t2 - t1, "bin": t3 - t2, "rasterise": t4 - t3})

    def compositing_weights(self, intrinsics: Intrinsics, world_from_cam: np.ndarray):
        """The render as a linear map of the Gaussians' colours (numba backend, view-independent colours):
        flat arrays ``pixel`` (v * width + u), ``gaussian``, ``weight`` with
        ``render[pixel] = sum weight * colour[gaussian] + (1 - sum weight) * background``.
        For fitting colours to images (:func:`verf.maps.gaussians_from_mesh.fit_colours`)."""
        from verf.maps import _splat_kernel as kern

        K = intrinsics
        cam_from_world = invert(check_pose(world_from_cam, "world_from_cam"))
        threads = _set_threads(self.config.threads)
        try:
            s = self.splats
            n = len(s)
            W, H = int(K.width), int(K.height)
            xy, depth, conic, rgb = np.empty((n, 2)), np.empty(n), np.empty((n, 3)), np.empty((n, 3))
            box, n_tiles = np.empty((n, 4), np.int64), np.empty(n, np.int64)
            kern.preprocess(s.means, s.quats, s.scales, s.opacities, s.sh, s.sh_degree,
                            np.ascontiguousarray(cam_from_world, dtype=np.float64),
                            float(K.fx), float(K.fy), float(K.cx), float(K.cy), W, H,
                            float(self.config.near), float(self.config.far), float(self.config.eps2d),
                            xy, depth, conic, rgb, box, n_tiles)
            vis = np.flatnonzero(n_tiles)
            order = vis[np.argsort(depth[vis], kind="stable")]
            offsets, ids = kern.bin_tiles(order, box, n_tiles, W, H)
            return kern.weights(offsets, ids, xy, conic, s.opacities, box, W, H)
        finally:
            _restore_threads(threads)

    def _finish(self, rgb, wdepth, alpha, n_visible, n_isect, seconds) -> SplatRender:
        ok = alpha >= max(self.config.depth_alpha_min, 1e-6)
        depth = np.full(alpha.shape, np.inf, np.float32)
        depth[ok] = (wdepth[ok] / alpha[ok]).astype(np.float32)
        rgb = np.nan_to_num(np.asarray(rgb, np.float64), nan=0.0, posinf=1.0, neginf=0.0)
        return SplatRender(np.clip(rgb, 0.0, 1.0).astype(np.float32), depth,
                           np.clip(alpha, 0.0, 1.0).astype(np.float32), n_visible, n_isect, seconds)

    # ---------------------------------------------------------------- gsplat (CUDA)
    def _render_gsplat(self, K: Intrinsics, cam_from_world: np.ndarray) -> SplatRender:
        import torch
        from gsplat import rasterization

        dev = torch.device("cuda")
        t0 = time.perf_counter()
        if getattr(self, "_gs_tensors", None) is None:
            s = self.splats
            self._gs_tensors = tuple(torch.from_numpy(np.ascontiguousarray(a)).to(dev)
                                     for a in (s.means, s.quats, s.scales, s.opacities, s.sh))
        means, quats, scales, opac, sh = self._gs_tensors
        # gsplat's pixel (i, j) centre is at (i + 0.5, j + 0.5): shift the principal point by half a pixel.
        Km = torch.tensor([[K.fx, 0, K.cx + 0.5], [0, K.fy, K.cy + 0.5], [0, 0, 1]], dtype=torch.float32, device=dev)
        view = torch.from_numpy(cam_from_world.astype(np.float32)).to(dev)
        with torch.no_grad():
            img, alpha, _ = rasterization(
                means, quats, scales, opac, sh, view[None], Km[None], int(K.width), int(K.height),
                near_plane=self.config.near, far_plane=self.config.far, eps2d=self.config.eps2d,
                sh_degree=self.splats.sh_degree, render_mode="RGB+ED", packed=False,
                backgrounds=torch.zeros(1, 3, device=dev))
        img = img[0].double().cpu().numpy()
        a = alpha[0, ..., 0].double().cpu().numpy()
        rgb = img[..., :3] + (1.0 - a)[..., None] * self._bg
        wdepth = img[..., 3] * a  # gsplat's "ED" is already normalised by alpha
        return self._finish(rgb, wdepth, a, len(self.splats), 0, {"gsplat": time.perf_counter() - t0})


def _set_threads(n: int):
    if n <= 0:
        return None
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(min(int(n), numba.config.NUMBA_NUM_THREADS))
    return old


def _restore_threads(old) -> None:
    if old is not None:
        import numba

        numba.set_num_threads(old)
