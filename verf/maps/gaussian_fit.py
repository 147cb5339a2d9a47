"""Fitting a 3D Gaussian Splatting map to posed images on the CPU (``verf map-fit --representation gaussians``).

The reference 3DGS recipe (Kerbl et al. 2023), scaled to a CPU budget:

- initialisation from the capture's 3D points (COLMAP's sparse points, ``PosedImages.points``) where there
  are any, else from random points along the training cameras' rays (depths within the views' near/far
  bounds, or around the point the cameras look at), each coloured by its pixel; isotropic scales from the
  mean distance to the 3 nearest neighbours, opacity 0.1;
- Adam with the reference learning rates (means' rate x scene extent, decaying exponentially to 1/100);
- loss ``0.8 L1 + 0.2 (1 - SSIM)``, one training view per step;
- coarse to fine: the images start at 1/4 of the training size (long side <= ``max_side``) and double at
  fractions of the budget; the SH degree rises 0 -> 3 in steps;
- densification every ``densify_every`` steps between two budget fractions: Gaussians whose mean
  view-space (NDC) gradient exceeds ``grad_threshold`` are cloned (small) or split in two (large),
  within ``max_gaussians`` (the strongest gradients first); Gaussians with opacity below
  ``prune_opacity`` are pruned; optional opacity resets.

Gradients come from the numba rasteriser's backward pass (:mod:`verf.maps._splat_backward`), two threads by
default. The budget is ``minutes`` (wall clock) and/or ``steps``; the schedule runs on the fraction used.
Every ``checkpoint_every_s`` the map is written atomically (the INRIA ``.ply`` at OUT, and the optimiser
state beside it in ``OUT.fit.pt``), so an interrupted fit leaves the last good file, and ``resume``
continues it. The held-out views (index % 8 == 0) are never trained on; the views used are recorded in
``OUT.fit.json``.

Measured (2 shared, heavily loaded cores, 3-minute fits, held-out PSNR over the views with index % 8 == 0):
the fox (instant-ngp, 50 of its 67 frames on disk, no 3D points: random init) at 135x240, 712 steps,
64k Gaussians: 21.9 dB (21.5 dB rendered at 270x480); fern (LLFF, random init within its near/far
bounds) at 504x378, 252 steps: 20.3 dB, well below the MPI's 24.4 dB in 2 minutes (module
:mod:`verf.maps.mpi_fit`): on a forward-facing capture without 3D points the MPI is the better map, which
is what ``--representation auto`` picks.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from dataclasses import replace as dataclasses_replace
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
import tyro
from numba import njit

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.datasets.base import PosedImages, resize_image
from verf.errors import InvalidInputError
from verf.maps.gaussians import SH_C0, GaussianMap, GaussianRenderConfig, GaussianSplats, load_ply, save_ply
from verf.poses import invert


@dataclass
class GaussianFitConfig:
    """How to initialise and fit a 3D Gaussian map on the CPU. Defaults aim at ~20 minutes on 2 cores."""

    minutes: Annotated[float | None, tyro.conf.Suppress] = 20.0
    """Stop after this much wall-clock time (None: only ``steps`` counts). The schedule runs on the budget fraction.
    (`verf map-fit` sets it from its --minutes.)"""
    steps: Annotated[int | None, tyro.conf.Suppress] = None
    """Stop after this many steps (None: only the time budget counts). One of the two must be set.
    (`verf map-fit` sets it from its --steps.)"""
    max_gaussians: int = 200_000
    """Point budget: densification stops adding Gaussians here."""
    init_gaussians: int = 20_000
    """Gaussians at the start: the capture's 3D points subsampled to this, or this many random points."""
    max_side: int = 480
    """Training resolution: images are shrunk so that their long side is at most this (pixels)."""
    downscales: tuple[int, ...] = (4, 2, 1)
    """Coarse to fine: the training images start this many times smaller than the training resolution."""
    downscale_at: tuple[float, ...] = (0.1, 0.3)
    """Budget fractions at which the next (finer) entry of ``downscales`` starts."""
    sh_degree: int = 3
    """Highest spherical-harmonics degree of the colours (0-3)."""
    sh_degree_at: tuple[float, ...] = (0.15, 0.3, 0.45)
    """Budget fractions at which the SH degree rises by one (from 0)."""
    lr_means: float = 1.6e-4
    """Learning rate of the means at the start, times the scene extent (the reference's 0.00016)."""
    lr_means_final: float = 1.6e-6
    """... and at the end of the budget (exponential decay)."""
    lr_sh_dc: float = 2.5e-3
    """Learning rate of the SH DC term."""
    lr_sh_rest: float = 1.25e-4
    """Learning rate of the higher SH terms (DC / 20)."""
    lr_opacity: float = 0.05
    """Learning rate of the opacity logits."""
    lr_scales: float = 5e-3
    """Learning rate of the log-scales."""
    lr_quats: float = 1e-3
    """Learning rate of the quaternions."""
    ssim_weight: float = 0.2
    """Loss = (1 - w) L1 + w (1 - SSIM)."""
    densify_from: float = 0.03
    """Budget fraction from which densification runs."""
    densify_until: float = 0.6
    """Budget fraction after which it stops (then only the parameters are refined)."""
    densify_every: int = 100
    """Steps between densifications."""
    grad_threshold: float = 2e-4
    """Mean norm of the view-space (NDC) gradient of a Gaussian's 2-D mean above which it is cloned or split."""
    percent_dense: float = 0.01
    """Gaussians larger than this fraction of the scene extent are split, smaller ones cloned."""
    prune_opacity: float = 0.005
    """Gaussians with opacity below this are pruned at each densification."""
    prune_scale: float = 0.5
    """Gaussians larger than this fraction of the scene extent are pruned at each densification."""
    visible_adam: bool = False
    """Adam updates only the Gaussians in the step's view (gsplat's visible_adam: cheaper where most are out of
    view); False: all of them, as the reference."""
    opacity_reset_at: tuple[float, ...] = ()
    """Budget fractions at which every opacity is reset to at most 0.01 (the reference resets every 3000 of
    30000 steps; off by default: a short CPU budget does not recover from it)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Colour behind the Gaussians while fitting (RGB in [0, 1])."""
    init_opacity: float = 0.1
    """Opacity of the initial Gaussians."""
    init_scale: float = 0.4
    """Multiplies the initial scales (the mean distance to the 3 nearest neighbours; the reference: 1): smaller
    Gaussians make the steps cheaper on a CPU (a step costs about the sum of the Gaussians' pixel footprints).
    3-minute fits, 1 vs 0.4: fox at 135x240 21.2-21.6 vs 21.9 dB held-out (about 400 vs 710 steps), fern at
    504x378 (4 vs 3 minutes) 18.7 vs 20.3 dB."""
    near: float = 0.01
    """Gaussians nearer than this camera depth are culled."""
    threads: int = 2
    """CPU threads of the numba kernels."""
    backend: Literal["numba", "gsplat", "auto"] = "numba"
    """numba: the CPU rasteriser and this module's schedule. gsplat: gsplat's CUDA rasterisation and its
    DefaultStrategy (clone/split/prune, the same .ply out; needs torch with CUDA and gsplat). auto: gsplat
    when CUDA and gsplat are there, else numba."""
    seed: int = 0
    """Seed of the initialisation, the view order and the splits."""
    checkpoint_every_s: float = 60.0
    """Seconds between checkpoints (each written atomically)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.steps is None and self.minutes is None:
            raise InvalidInputError("GaussianFitConfig needs a budget: set steps, minutes or both")
        if not 0 <= self.sh_degree <= 3:
            raise InvalidInputError(f"sh_degree must be 0-3, got {self.sh_degree}")
        if len(self.downscale_at) != len(self.downscales) - 1 or any(d < 1 for d in self.downscales):
            raise InvalidInputError("downscales needs factors >= 1 and one more entry than downscale_at")
        if self.init_gaussians < 1 or self.max_gaussians < self.init_gaussians:
            raise InvalidInputError("need 1 <= init_gaussians <= max_gaussians")
        if self.max_side < 8:
            raise InvalidInputError(f"max_side must be at least 8, got {self.max_side}")
        self.downscales = tuple(int(d) for d in self.downscales)
        self.downscale_at = tuple(sorted(float(f) for f in self.downscale_at))
        self.sh_degree_at = tuple(sorted(float(f) for f in self.sh_degree_at))
        self.opacity_reset_at = tuple(sorted(float(f) for f in self.opacity_reset_at))


@dataclass
class GaussianFitReport:
    """What a fit did."""

    path: Path
    steps: int
    """Total optimisation steps, including those of a resumed fit."""
    seconds: float
    """Total fitting time (wall clock), including resumed time."""
    n_gaussians: int
    train_psnr: float
    """PSNR (dB) of the last 100 steps' renders against their training images (at the resolution of the step)."""
    init: str = ""
    """How the Gaussians were initialised."""
    history: list[float] = field(default_factory=list)
    """Loss of every step of this run."""
    resumed_from_step: int = 0


PARAMS = ("means", "quats", "log_scales", "logits", "sh")


# --------------------------------------------------------------------------- scene geometry and initialisation


def camera_centres(dataset: PosedImages, idx: np.ndarray) -> np.ndarray:
    return dataset.world_from_cam[idx, :3, 3]


def scene_extent(dataset: PosedImages, idx: np.ndarray) -> float:
    """The reference's ``cameras_extent``: 1.1 x the largest distance of a camera centre from their mean."""
    c = camera_centres(dataset, idx)
    r = float(np.linalg.norm(c - c.mean(0), axis=1).max()) * 1.1
    return r if r > 0 else 1.0


def look_at_point(dataset: PosedImages, idx: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every training camera's optical axis."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in dataset.world_from_cam[idx]:
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ T[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _depth_range(dataset: PosedImages, idx: np.ndarray, k: int) -> tuple[float, float, bool]:
    """(near, far, uniform in disparity) of the initial points on view k's rays."""
    if dataset.near_far is not None:
        near, far = dataset.near_far[k]
        return float(near), float(far), True
    # No bounds: around the point the cameras look at (an object capture), uniform in depth from 0.4 to
    # 1.6 times the distance to it (uniform in disparity would crowd the space in front of the cameras).
    p = look_at_point(dataset, idx)
    T = dataset.world_from_cam[k]
    z = float((invert(T) @ np.append(p, 1.0))[2])
    if not z > 0:
        z = scene_extent(dataset, idx)
    return 0.4 * z, 1.6 * z, False


def random_points(dataset: PosedImages, idx: np.ndarray, n: int, rng: np.random.Generator):
    """n points on random rays of random training views (depth uniform in disparity within the view's near/far
    bounds, or uniform in depth around the point the cameras look at), each with its pixel's colour."""
    views = rng.choice(idx, size=n)
    pts, cols = np.empty((n, 3)), np.empty((n, 3))
    for k in np.unique(views):
        sel = np.flatnonzero(views == k)
        K = dataset.intrinsics[k]
        img = dataset.images[k]
        u = rng.integers(0, K.width, sel.size)
        v = rng.integers(0, K.height, sel.size)
        near, far, in_disparity = _depth_range(dataset, idx, int(k))
        if in_disparity:
            z = 1.0 / rng.uniform(1.0 / far, 1.0 / max(near, 1e-6), sel.size)
        else:
            z = rng.uniform(near, far, sel.size)
        xc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, np.ones_like(z)], axis=1)
        pts[sel] = (xc @ dataset.world_from_cam[k].T)[:, :3]
        cols[sel] = img[v, u]
    return pts, cols


def nn_scales(points: np.ndarray) -> np.ndarray:
    """The reference's initial scale: sqrt of the mean squared distance to the 3 nearest neighbours."""
    from scipy.spatial import cKDTree

    k = min(4, len(points))
    if k < 2:
        return np.full(len(points), 0.01)
    d, _ = cKDTree(points).query(points, k=k)
    s = np.sqrt(np.mean(d[:, 1:] ** 2, axis=1))
    pos = s[s > 0]
    return np.maximum(s, pos.min() if pos.size else 1e-7)


def init_params(points: np.ndarray, colours: np.ndarray | None, config: GaussianFitConfig) -> dict[str, np.ndarray]:
    """Gaussians at the points: colour from ``colours`` (else grey), isotropic nearest-neighbour scales,
    identity rotation, opacity ``init_opacity``, SH coefficients above DC zero."""
    n = len(points)
    k = (config.sh_degree + 1) ** 2
    rgb = np.full((n, 3), 0.5) if colours is None else np.clip(np.asarray(colours, np.float64), 0.0, 1.0)
    sh = np.zeros((n, k, 3))
    sh[:, 0] = (rgb - 0.5) / SH_C0
    s = nn_scales(points) * config.init_scale
    logit = math.log(config.init_opacity / (1 - config.init_opacity))
    p = dict(means=np.asarray(points, np.float64), quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
             log_scales=np.repeat(np.log(s)[:, None], 3, axis=1), logits=np.full(n, logit), sh=sh)
    return {name: np.ascontiguousarray(a, dtype=np.float64) for name, a in p.items()}


def splats_from_params(p: dict[str, np.ndarray], name: str = "gaussians") -> GaussianSplats:
    g = p
    op = 0.5 * (1.0 + np.tanh(0.5 * g["logits"]))
    return GaussianSplats(g["means"], g["quats"], np.exp(np.clip(g["log_scales"], -30, 30)), op, g["sh"], name=name)


def params_from_splats(s: GaussianSplats, sh_degree: int) -> dict[str, np.ndarray]:
    k = (sh_degree + 1) ** 2
    sh = np.zeros((len(s), k, 3))
    m = min(k, s.sh.shape[1])
    sh[:, :m] = s.sh[:, :m]
    op = np.clip(s.opacities.astype(np.float64), 1e-6, 1 - 1e-6)
    p = dict(means=s.means, quats=s.quats, log_scales=np.log(s.scales), logits=np.log(op / (1 - op)), sh=sh)
    return {name: np.ascontiguousarray(a, dtype=np.float64) for name, a in p.items()}


# --------------------------------------------------------------------------- Adam that survives densification


@njit(cache=True)
def _adam_rows(p, g, m, v, t, lr, b1, b2, eps, c0, c1, rows):
    """Adam on columns [c0, c1) of the given rows of (N, D) arrays, with a step count per row (rows added
    later start afresh)."""
    for r in range(rows.shape[0]):  # serial: memory bound, and a parallel launch costs more on small maps
        i = rows[r]
        ti = t[i] + 1.0
        k1 = 1.0 / (1.0 - b1 ** ti)
        k2 = 1.0 / (1.0 - b2 ** ti)
        for j in range(c0, c1):
            gj = g[i, j]
            mj = b1 * m[i, j] + (1.0 - b1) * gj
            vj = b2 * v[i, j] + (1.0 - b2) * gj * gj
            m[i, j] = mj
            v[i, j] = vj
            p[i, j] -= lr * (mj * k1) / (math.sqrt(vj * k2) + eps)


class _Adam:
    """Adam on the Gaussian parameters (numpy float64) whose moments follow rows being added and removed."""

    def __init__(self, params: dict[str, np.ndarray], betas=(0.9, 0.999), eps=1e-15):
        self.p = {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in params.items()}
        self.m = {k: np.zeros_like(v) for k, v in self.p.items()}
        self.v = {k: np.zeros_like(v) for k, v in self.p.items()}
        self.t = {k: np.zeros(v.shape[0]) for k, v in self.p.items()}
        self.b1, self.b2, self.eps = betas[0], betas[1], eps

    def step(self, grads: dict[str, np.ndarray], lrs: dict[str, float], rows: np.ndarray | None = None) -> None:
        """One step; ``rows``: only these Gaussians (those in view) are updated and count a step, as gsplat's
        ``visible_adam`` (the others' gradients are zero; their moments are left as they are)."""
        for k, g in grads.items():
            n = self.p[k].shape[0]
            r = np.arange(n) if rows is None else np.asarray(rows, np.int64)
            p2, m2, v2 = (a.reshape(n, -1) for a in (self.p[k], self.m[k], self.v[k]))
            g2 = np.ascontiguousarray(g).reshape(n, -1)
            if k == "sh":  # DC and the rest at their own rates
                _adam_rows(p2, g2, m2, v2, self.t[k], lrs["sh_dc"], self.b1, self.b2, self.eps, 0, 3, r)
                _adam_rows(p2, g2, m2, v2, self.t[k], lrs["sh_rest"], self.b1, self.b2, self.eps, 3, p2.shape[1], r)
            else:
                _adam_rows(p2, g2, m2, v2, self.t[k], lrs[k], self.b1, self.b2, self.eps, 0, p2.shape[1], r)
            self.t[k][r] += 1.0

    def keep(self, mask: np.ndarray) -> None:
        for d in (self.p, self.m, self.v, self.t):
            for k in d:
                d[k] = np.ascontiguousarray(d[k][mask])

    def append(self, new: dict[str, np.ndarray]) -> None:
        for k, v in new.items():
            self.p[k] = np.concatenate([self.p[k], v])
            self.m[k] = np.concatenate([self.m[k], np.zeros_like(v)])
            self.v[k] = np.concatenate([self.v[k], np.zeros_like(v)])
            self.t[k] = np.concatenate([self.t[k], np.zeros(v.shape[0])])

    def reset(self, k: str) -> None:
        self.m[k][:] = 0.0
        self.v[k][:] = 0.0
        self.t[k][:] = 0.0


# --------------------------------------------------------------------------- loss

SSIM_C1, SSIM_C2 = 0.01 ** 2, 0.03 ** 2


def _blur(a: np.ndarray) -> np.ndarray:
    """The reference SSIM's 11x11 Gaussian window (sigma 1.5) with zero padding (self-adjoint)."""
    return cv2.GaussianBlur(a, (11, 11), 1.5, borderType=cv2.BORDER_CONSTANT)


def ssim_and_grad(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean SSIM of (H, W, 3) images x and y (the reference's window), and its gradient with respect to x."""
    mx, my = _blur(x), _blur(y)
    exx, eyy, exy = _blur(x * x), _blur(y * y), _blur(x * y)
    a1 = 2 * mx * my + SSIM_C1
    a2 = 2 * (exy - mx * my) + SSIM_C2
    b1 = mx * mx + my * my + SSIM_C1
    b2 = exx - mx * mx + eyy - my * my + SSIM_C2
    S = a1 * a2 / (b1 * b2)
    g = 1.0 / S.size
    d_a1 = g * a2 / (b1 * b2)
    d_a2 = g * a1 / (b1 * b2)
    d_b1 = -g * S / b1
    d_b2 = -g * S / b2
    d_mx = 2 * my * (d_a1 - d_a2) + 2 * mx * (d_b1 - d_b2)
    return float(S.mean()), _blur(d_mx) + 2 * x * _blur(d_b2) + y * _blur(2 * d_a2)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def heldout_psnr(splats: GaussianSplats, dataset: PosedImages, indices, background=(0.0, 0.0, 0.0),
                 threads: int = 2) -> float:
    """Mean PSNR (dB) of the map's renders against the dataset's images at ``indices`` (their full size)."""
    m = GaussianMap(splats, GaussianRenderConfig(background=tuple(background), backend="numba", threads=threads))
    return float(np.mean([psnr(m.render(dataset.intrinsics[i], dataset.world_from_cam[i]), dataset.images[i])
                          for i in indices]))


# --------------------------------------------------------------------------- the fit


class _Views:
    """The training images at each resolution level (made when first needed)."""

    def __init__(self, dataset: PosedImages, idx: np.ndarray, config: GaussianFitConfig):
        self.ds, self.idx = dataset, idx
        h, w = dataset.image_size
        s = min(1.0, config.max_side / max(h, w))
        self.sizes = [(max(8, round(w * s / f)), max(8, round(h * s / f))) for f in config.downscales]
        self.cache: dict[tuple[int, int], tuple[Intrinsics, np.ndarray]] = {}

    def get(self, k: int, level: int):
        key = (int(k), level)
        if key not in self.cache:
            w, h = self.sizes[level]
            K = self.ds.intrinsics[k]
            img = self.ds.images[k]
            if (w, h) != (K.width, K.height):
                img = resize_image(img, w, h)
                K = K.scaled(w, h)
            self.cache[key] = (K, np.ascontiguousarray(img, dtype=np.float64))
        return self.cache[key]


class _Budget:
    def __init__(self, config: GaussianFitConfig, steps0: int, seconds0: float):
        self.config, self.seconds0, self.t0 = config, seconds0, time.perf_counter()

    def seconds(self) -> float:
        return self.seconds0 + time.perf_counter() - self.t0

    def fraction(self, step: int) -> float:
        f = 0.0
        if self.config.steps is not None:
            f = max(f, step / max(self.config.steps, 1))
        if self.config.minutes is not None:
            f = max(f, self.seconds() / (60.0 * self.config.minutes))
        return f


def state_path(out: Path) -> Path:
    """The optimiser checkpoint beside the map: ``OUT.fit.npz``."""
    return out.with_name(out.name + ".fit.npz")


def info_path(out: Path) -> Path:
    """The fit's record beside the map: ``OUT.fit.json`` (train_indices, steps, seconds, config)."""
    return out.with_name(out.name + ".fit.json")


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def _save(out: Path, adam: _Adam, step: int, seconds: float, config: GaussianFitConfig, dataset: PosedImages,
          idx: np.ndarray, extent: float, init: str, stats) -> None:
    save_ply(splats_from_params(adam.p, dataset.name), out)
    arrays = {f"{d}_{k}": v for d, src in (("p", adam.p), ("m", adam.m), ("v", adam.v), ("t", adam.t))
              for k, v in src.items()}
    arrays.update(grad_acc=stats[0], grad_cnt=stats[1], train_indices=np.asarray(idx, np.int64),
                  step=np.int64(step), seconds=np.float64(seconds), extent=np.float64(extent))
    _atomic_write(state_path(out), lambda f: np.savez(f, **arrays))
    info = {"dataset": dataset.name, "units": dataset.units, "steps": step, "seconds": seconds,
            "n_gaussians": int(adam.p["means"].shape[0]), "init": init, "train_indices": [int(i) for i in idx],
            "config": json.loads(json.dumps(asdict(config)))}
    _atomic_write(info_path(out), lambda f: f.write(json.dumps(info, indent=1).encode()))


def fit_gaussians(dataset: PosedImages, config: GaussianFitConfig, out_path: str | Path,
                  train_indices: np.ndarray | list[int] | None = None, progress: bool = True, resume: bool = False,
                  points: np.ndarray | None = None, point_colors: np.ndarray | None = None) -> GaussianFitReport:
    """Fit 3D Gaussians to the training views of ``dataset``; write an INRIA ``.ply`` to ``out_path``.

    ``train_indices`` default to :meth:`PosedImages.train_indices` (every 8th view held out).
    ``points`` (M, 3) (and ``point_colors``, RGB in [0, 1]) start the Gaussians; default: ``dataset.points``,
    else random points in the training cameras' view volume. With ``resume=True`` and a checkpoint beside
    ``out_path`` (``OUT.fit.npz``) the fit continues towards the same total budget. On KeyboardInterrupt the
    state is saved atomically and the interrupt re-raised.
    """
    import numba
    from verf.progress import progress_bar

    from verf.maps import _splat_backward as sb

    out_path = Path(out_path)
    idx = np.asarray(dataset.train_indices() if train_indices is None else train_indices, dtype=np.int64)
    if idx.size == 0:
        raise InvalidInputError("fit_gaussians needs at least one training view")
    rng = np.random.default_rng(config.seed)
    old_threads = numba.get_num_threads()
    numba.set_num_threads(max(1, min(config.threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        adam, steps0, seconds0, extent, init, stats = _start(dataset, idx, config, out_path, resume, points,
                                                             point_colors, rng)
        if _use_gsplat(config):
            return _fit_gsplat(dataset, config, out_path, idx, progress, adam, steps0, seconds0, extent, init)
        rng = np.random.default_rng([config.seed, steps0])
        views = _Views(dataset, idx, config)
        budget = _Budget(config, steps0, seconds0)
        history: list[float] = []
        mses: list[float] = []
        step = steps0
        grad_acc, grad_cnt = stats
        bar = progress_bar(total=config.steps, initial=steps0, disable=not progress, desc=f"3DGS {dataset.name}",
                           unit="step")
        order: list[int] = []
        last_save = time.perf_counter()
        done_resets = {f for f in config.opacity_reset_at if budget.fraction(step) > f}
        w = config.ssim_weight

        def save():
            _save(out_path, adam, step, budget.seconds(), config, dataset, idx, extent, init, (grad_acc, grad_cnt))

        try:
            while True:
                frac = budget.fraction(step)
                if frac >= 1.0:
                    break
                level = sum(frac >= f for f in config.downscale_at)
                degree = min(config.sh_degree, sum(frac >= f for f in config.sh_degree_at))
                if not order:
                    order = list(rng.permutation(idx))
                k = int(order.pop())
                K, target = views.get(k, level)
                cam = sb.Camera.from_intrinsics(K, dataset.world_from_cam[k])
                p = adam.p
                img, out, state = sb.forward(p["means"], p["quats"], p["log_scales"], p["logits"], p["sh"], degree,
                                             cam, config.background, near=config.near, chunks=config.threads)
                diff = img - target
                l1 = float(np.abs(diff).mean())
                grad = (1.0 - w) * np.sign(diff) / diff.size
                loss = l1
                if w > 0:
                    s_val, s_grad = ssim_and_grad(img, target)
                    loss = (1.0 - w) * l1 + w * (1.0 - s_val)
                    grad -= w * s_grad
                gm, gq, gl, go, gs = sb.backward(state, grad)
                lr_m = extent * config.lr_means * (config.lr_means_final / config.lr_means) ** min(frac, 1.0)
                adam.step(dict(means=gm, quats=gq, log_scales=gl, logits=go, sh=gs),
                          dict(means=lr_m, quats=config.lr_quats, log_scales=config.lr_scales,
                               logits=config.lr_opacity, sh_dc=config.lr_sh_dc, sh_rest=config.lr_sh_rest),
                          rows=np.flatnonzero(out.visible) if config.visible_adam else None)
                history.append(loss)
                mses.append(float(np.mean(diff * diff)))
                step += 1
                if frac < config.densify_until:  # view-space gradient statistics, in NDC units as the reference
                    vis = out.visible
                    gx = out.xy_grad[vis, 0] * 0.5 * K.width
                    gy = out.xy_grad[vis, 1] * 0.5 * K.height
                    grad_acc[vis] += np.sqrt(gx * gx + gy * gy)
                    grad_cnt[vis] += 1
                if config.densify_from <= frac < config.densify_until and step % config.densify_every == 0:
                    grad_acc, grad_cnt = _densify(adam, grad_acc, grad_cnt, extent, config, rng)
                for f in config.opacity_reset_at:
                    if frac >= f and f not in done_resets:
                        done_resets.add(f)
                        np.minimum(adam.p["logits"], math.log(0.01 / 0.99), out=adam.p["logits"])
                        adam.reset("logits")
                if step % 10 == 0:
                    recent = float(np.mean(mses[-100:]))
                    bar.set_postfix(psnr=f"{-10 * math.log10(max(recent, 1e-12)):.2f}", n=adam.p["means"].shape[0],
                                    res=f"{K.width}x{K.height}", sh=degree, refresh=False)  # shown at the next update
                bar.update(1)
                if time.perf_counter() - last_save > config.checkpoint_every_s:
                    save()
                    last_save = time.perf_counter()
        except KeyboardInterrupt:
            save()
            raise KeyboardInterrupt(f"fit_gaussians interrupted at step {step}; state saved to {out_path}") from None
        finally:
            bar.close()
        save()
        recent = float(np.mean(mses[-100:])) if mses else float("nan")
        return GaussianFitReport(path=out_path, steps=step, seconds=budget.seconds(),
                                 n_gaussians=int(adam.p["means"].shape[0]),
                                 train_psnr=-10 * math.log10(max(recent, 1e-12)) if mses else float("nan"),
                                 init=init, history=history, resumed_from_step=steps0)
    finally:
        numba.set_num_threads(old_threads)


def _start(dataset, idx, config, out_path: Path, resume: bool, points, point_colors, rng):
    """(Adam over the parameters, steps, seconds, extent, how they were initialised, densification stats)."""
    if resume and state_path(out_path).exists():
        with np.load(state_path(out_path)) as z:
            if sorted(int(i) for i in z["train_indices"]) != sorted(int(i) for i in idx):
                raise InvalidInputError(f"{state_path(out_path)} was fitted on other views; refusing to resume")
            adam = _Adam({k: z[f"p_{k}"] for k in PARAMS})
            for d, name in ((adam.m, "m"), (adam.v, "v"), (adam.t, "t")):
                for k in PARAMS:
                    d[k] = np.ascontiguousarray(z[f"{name}_{k}"])
            info = load_fit_info(out_path) or {}
            return (adam, int(z["step"]), float(z["seconds"]), float(z["extent"]),
                    info.get("init", "resumed"), (z["grad_acc"].copy(), z["grad_cnt"].copy()))
    extent = scene_extent(dataset, idx)
    if resume and out_path.exists():
        p = params_from_splats(load_ply(out_path), config.sh_degree)
        n = p["means"].shape[0]
        return _Adam(p), 0, 0.0, extent, f"resumed from {out_path} (no optimiser state)", (np.zeros(n), np.zeros(n))
    if points is None and getattr(dataset, "points", None) is not None and len(dataset.points):
        points, point_colors = dataset.points, getattr(dataset, "point_colors", None)
    if points is not None and len(points):
        points = np.asarray(points, np.float64).reshape(-1, 3)
        keep = np.isfinite(points).all(1)
        points = points[keep]
        cols = None if point_colors is None else np.asarray(point_colors, np.float64).reshape(-1, 3)[keep]
        if len(points) > config.init_gaussians:
            sel = rng.choice(len(points), config.init_gaussians, replace=False)
            points, cols = points[sel], None if cols is None else cols[sel]
        init = f"{len(points)} of the capture's 3D points"
    else:
        points, cols = random_points(dataset, idx, config.init_gaussians, rng)
        init = (f"{len(points)} random points on the training rays "
                + ("within the views' near/far bounds" if dataset.near_far is not None
                   else "around the point the cameras look at"))
    p = init_params(points, cols, config)
    n = len(points)
    return _Adam(p), 0, 0.0, extent, init, (np.zeros(n), np.zeros(n))


def _rotmats(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)


def _densify(adam: _Adam, grad_acc, grad_cnt, extent: float, config: GaussianFitConfig, rng):
    """Clone small and split large Gaussians of high mean view-space gradient, strongest first within the
    point budget; prune the nearly transparent and the huge. Returns fresh (zero) gradient statistics."""
    p = adam.p
    n = p["means"].shape[0]
    grads = np.where(grad_cnt > 0, grad_acc / np.maximum(grad_cnt, 1), 0.0)
    cand = np.flatnonzero(grads >= config.grad_threshold)
    room = config.max_gaussians - n
    keep = np.ones(n, bool)
    if cand.size and room > 0:
        cand = cand[np.argsort(-grads[cand], kind="stable")][:room]  # clone or split: one more Gaussian each
        scales = np.exp(p["log_scales"][cand])
        big = scales.max(1) > config.percent_dense * extent
        clone, split = cand[~big], cand[big]
        new = {k: v[clone] for k, v in p.items()}
        if split.size:
            s = scales[big]
            R = _rotmats(p["quats"][split])
            halves = []
            for _ in range(2):
                h = {k: v[split].copy() for k, v in p.items()}
                h["means"] = h["means"] + np.einsum("nij,nj->ni", R, rng.normal(size=(split.size, 3)) * s)
                h["log_scales"] = np.log(s / 1.6)
                halves.append(h)
            new = {k: np.concatenate([new[k], halves[0][k], halves[1][k]]) for k in p}
        adam.append(new)
        keep = np.ones(adam.p["means"].shape[0], bool)
        keep[split] = False  # a split Gaussian is replaced by its two halves
    op = 0.5 * (1.0 + np.tanh(0.5 * adam.p["logits"]))
    keep &= op >= config.prune_opacity
    keep &= np.exp(adam.p["log_scales"]).max(1) <= config.prune_scale * extent
    if not keep.any():
        keep[np.argmax(op)] = True
    adam.keep(keep)
    m = adam.p["means"].shape[0]
    return np.zeros(m), np.zeros(m)


def load_fit_info(path: str | Path) -> dict | None:
    """The ``OUT.fit.json`` a fit wrote beside its map (train_indices, steps, seconds, config), or None."""
    f = info_path(Path(path))
    return json.loads(f.read_text()) if f.is_file() else None


FORWARD_FACING_DEG = 30.0
"""A capture whose training optical axes all lie within this angle of their mean is forward-facing."""


def choose_representation(dataset: PosedImages, train_indices=None) -> tuple[str, str]:
    """("mpi" or "gaussians", why) from the capture's geometry: a multiplane image for a forward-facing
    capture with near/far bounds (the cameras' optical axes within ``FORWARD_FACING_DEG`` of their mean),
    3D Gaussians otherwise (an MPI only represents what lies in front of its reference camera)."""
    idx = np.asarray(dataset.train_indices() if train_indices is None else train_indices, dtype=np.int64)
    from verf.poses import view_spread_deg

    spread = view_spread_deg(dataset.world_from_cam[idx])
    if spread > FORWARD_FACING_DEG:
        return "gaussians", (f"the training cameras' optical axes spread up to {spread:.0f} deg from their mean "
                             f"(more than {FORWARD_FACING_DEG:.0f}): not forward-facing, so 3D Gaussians")
    if dataset.near_far is None:
        return "gaussians", (f"forward-facing (optical axes within {spread:.0f} deg of their mean) but the dataset "
                             "has no near/far bounds for an MPI's planes, so 3D Gaussians")
    return "mpi", (f"forward-facing: the training cameras' optical axes lie within {spread:.0f} deg of their mean "
                   f"(at most {FORWARD_FACING_DEG:.0f}), so a multiplane image")


# --------------------------------------------------------------------------- CUDA: gsplat's rasteriser and strategy


def _use_gsplat(config: GaussianFitConfig) -> bool:
    if config.backend == "numba":
        return False
    from verf.maps.gaussians import gsplat_cuda_available

    if gsplat_cuda_available():
        return True
    if config.backend == "gsplat":
        from verf.errors import BackendUnavailableError

        raise BackendUnavailableError("backend='gsplat' needs torch with CUDA and gsplat installed; use 'numba' on a CPU")
    return False


def _torch_ssim(a, b):
    """Mean SSIM of (H, W, 3) torch images (the reference's 11x11 Gaussian window, zero padding)."""
    import torch

    x = torch.arange(11, dtype=a.dtype, device=a.device) - 5
    g = torch.exp(-x * x / (2 * 1.5 ** 2))
    g = g / g.sum()
    win = (g[:, None] * g[None, :]).expand(3, 1, 11, 11).contiguous()
    xa, xb = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    f = lambda t: torch.nn.functional.conv2d(t, win, padding=5, groups=3)  # noqa: E731
    mx, my = f(xa), f(xb)
    sxx, syy, sxy = f(xa * xa) - mx * mx, f(xb * xb) - my * my, f(xa * xb) - mx * my
    S = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    return S.mean()


def _fit_gsplat(dataset, config: GaussianFitConfig, out_path: Path, idx, progress, adam: _Adam, steps0: int,
                seconds0: float, extent: float, init: str, device: str = "cuda") -> GaussianFitReport:
    """The same fit on CUDA: gsplat's rasterization and DefaultStrategy, on a step schedule (``steps``, or the
    reference's 30000 when only ``minutes`` is set; ``minutes`` still stops it). The Adam moments of a resumed
    CPU checkpoint are not carried over."""
    import torch
    from gsplat import rasterization
    from gsplat.strategy import DefaultStrategy
    from verf.progress import progress_bar

    dev = torch.device(device)
    horizon = int(config.steps or 30_000)
    t = lambda a: torch.nn.Parameter(torch.as_tensor(np.asarray(a), dtype=torch.float32, device=dev))  # noqa: E731
    p = adam.p
    params = torch.nn.ParameterDict({"means": t(p["means"]), "scales": t(p["log_scales"]), "quats": t(p["quats"]),
                                     "opacities": t(p["logits"]), "sh0": t(p["sh"][:, :1]), "shN": t(p["sh"][:, 1:])})
    lrs = {"means": config.lr_means * extent, "scales": config.lr_scales, "quats": config.lr_quats,
           "opacities": config.lr_opacity, "sh0": config.lr_sh_dc, "shN": config.lr_sh_rest}
    optimizers = {k: torch.optim.Adam([{"params": params[k], "lr": lr, "name": k}], eps=1e-15) for k, lr in lrs.items()}
    resets = [f for f in config.opacity_reset_at if 0 < f < 1]
    strategy = DefaultStrategy(prune_opa=config.prune_opacity, grow_grad2d=config.grad_threshold,
                               grow_scale3d=config.percent_dense, prune_scale3d=config.prune_scale,
                               refine_start_iter=int(config.densify_from * horizon),
                               refine_stop_iter=int(config.densify_until * horizon),
                               reset_every=int(resets[0] * horizon) if resets else horizon + 1,
                               refine_every=config.densify_every)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=extent)
    views = _Views(dataset, idx, config)
    level = len(config.downscales) - 1  # a GPU trains at the training resolution from the start
    bg = torch.tensor(config.background, dtype=torch.float32, device=dev)
    budget = _Budget(dataclasses_replace(config, steps=horizon), steps0, seconds0)
    rng = np.random.default_rng([config.seed, steps0])
    order: list[int] = []
    mses: list[float] = []
    history: list[float] = []
    step = steps0
    bar = progress_bar(total=horizon, initial=steps0, disable=not progress, desc=f"3DGS (gsplat) {dataset.name}",
                       unit="step")
    last_save = time.perf_counter()

    def snapshot() -> _Adam:
        c = lambda x: x.detach().double().cpu().numpy()  # noqa: E731
        return _Adam({"means": c(params["means"]), "quats": c(params["quats"]), "log_scales": c(params["scales"]),
                      "logits": c(params["opacities"]), "sh": c(torch.cat([params["sh0"], params["shN"]], 1))})

    def save():
        a = snapshot()
        n = a.p["means"].shape[0]
        _save(out_path, a, step, budget.seconds(), config, dataset, idx, extent, init, (np.zeros(n), np.zeros(n)))

    try:
        while budget.fraction(step) < 1.0:
            if not order:
                order = list(rng.permutation(idx))
            k = int(order.pop())
            K, target = views.get(k, level)
            target = torch.as_tensor(target, dtype=torch.float32, device=dev)
            Km = torch.tensor([[K.fx, 0, K.cx + 0.5], [0, K.fy, K.cy + 0.5], [0, 0, 1]], dtype=torch.float32, device=dev)
            view = torch.as_tensor(invert(dataset.world_from_cam[k]), dtype=torch.float32, device=dev)
            degree = min(config.sh_degree, step // max(1, horizon // 30))  # one degree per 1000 of 30000 steps
            colors = torch.cat([params["sh0"], params["shN"]], 1)
            img, _, info = rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                         torch.sigmoid(params["opacities"]), colors, view[None], Km[None],
                                         int(K.width), int(K.height), near_plane=config.near, sh_degree=degree,
                                         backgrounds=bg[None], packed=False)
            img = img[0]
            strategy.step_pre_backward(params, optimizers, state, step, info)
            l1 = (img - target).abs().mean()
            loss = (1 - config.ssim_weight) * l1 + config.ssim_weight * (1 - _torch_ssim(img, target))
            loss.backward()
            frac = budget.fraction(step)
            for g in optimizers["means"].param_groups:
                g["lr"] = extent * config.lr_means * (config.lr_means_final / config.lr_means) ** min(frac, 1.0)
            for opt in optimizers.values():
                opt.step()
                opt.zero_grad(set_to_none=True)
            strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
            step += 1
            history.append(float(loss.detach()))
            mses.append(float(((img.detach() - target) ** 2).mean()))
            bar.update(1)
            if time.perf_counter() - last_save > config.checkpoint_every_s:
                save()
                last_save = time.perf_counter()
    except KeyboardInterrupt:
        save()
        raise KeyboardInterrupt(f"fit_gaussians interrupted at step {step}; state saved to {out_path}") from None
    finally:
        bar.close()
    save()
    recent = float(np.mean(mses[-100:])) if mses else float("nan")
    return GaussianFitReport(path=out_path, steps=step, seconds=budget.seconds(), n_gaussians=int(params["means"].shape[0]),
                             train_psnr=-10 * math.log10(max(recent, 1e-12)) if mses else float("nan"), init=init,
                             history=history, resumed_from_step=steps0)
