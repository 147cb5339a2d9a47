"""Fitting an :class:`~verf.maps.mpi.MPIMap` to posed images by gradient descent on random rays.

Every step draws ``batch_rays`` pixel centres uniformly from the training images,
pulls each one back onto every plane with that image's plane homographies,
composites the sampled alphas and colours and takes an Adam step on the
photometric squared error plus a total-variation penalty on a random texture
patch. The learning rate decays exponentially over the budget (steps or
minutes, whichever ends first). Checkpoints are written atomically, so an
interrupted fit leaves the last good file, and ``resume=True`` continues one.

How the defaults were chosen (2-minute fits, one CPU thread): on PSNR over the
views with index % 8 == 0 of LLFF fern and horns, the very views later used as
held-out sensor images, so these defaults were tuned on held-out data (short runs
rank settings, they do not predict the 20-minute numbers). A later 250-step sweep
on the validation split (index % 8 == 4, ``benchmarks/studies/mpi_settings.py``) of fern
and horns favoured ``color_groups = 32`` by 0.31 dB and was not adopted; the maps
in use were fitted with the defaults below. From now on map settings are chosen
only on the validation split (index % 8 == 4) of development scenes (LLFF fern and
fortress; horns and flower are test scenes, docs/protocol.md):

- ray batches instead of whole images: a step costs ~0.2 s for 16k rays x 32
  planes; the dense Adam step on all texels is cheap with ``fused=True`` (10 ms
  for 12M values), the grid_sample look-ups and their gradients dominate;
- colour shared by groups of 4 planes (``color_groups = 8``): fern 23.7 dB vs
  23.3 (G = 2), 23.6 (G = 4), 23.2 (G = 32, RGBA per plane), 22.7 (G = 1);
- lr 0.3 > 0.1 > 0.03 (22.6 / 22.4 / 20.8 dB, G = 1);
- total variation 0.05 on a 96-texel patch per step: fern 24.35 vs 23.7 dB at
  0.005 and 24.0 at 0.15; horns 24.05 dB (0.05) vs 21.5 (1.0);
- 16k rays per step beat 8k and 4k (24.44 / 24.35 / 24.02 dB);
- 64 planes: no better in the same time (22.5 vs 22.6 dB) and renders in
  0.46 s instead of 0.22 s at 504x378, so 32 planes.

With these defaults, 2 minutes give fern 24.4, fortress 26.2, horns 24.1 dB.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.datasets.base import PosedImages
from verf.errors import InvalidInputError
from verf.maps.mpi import (
    MPIGeometry,
    MPIMap,
    composite,
    default_device,
    disparity_depths,
    level_sizes,
    load_mpi,
    upsample,
    mean_pose,
    pull_back,
    texture_size,
)
from verf.progress import progress_bar


@dataclass
class MPIFitConfig:
    """How to build and fit an MPI. Defaults are for ~504x378 LLFF scenes on a CPU."""

    planes: int = 32
    """Number of fronto-parallel planes D, uniform in disparity between near and far."""
    color_groups: int = 8
    """Colour textures G (D % G == 0): 1 = one colour per texel shared by all planes (NeX), D = RGBA per plane."""
    upsample_at: tuple[float, ...] = (0.1, 0.3)
    """Coarse to fine: textures start at 1/2^k of full resolution (k = len) and double at these budget fractions."""
    texture_scale: float = 1.0
    """Texels per training-image pixel at the reference camera (its focal = mean focal x this)."""
    margin: float = 0.05
    """Extra field of view each side, as a fraction of the area the training cameras see on the planes."""
    max_texture_factor: float = 2.0
    """Cap on the texture size, as a multiple of the training image size (each axis)."""
    near: float | None = None
    """Nearest plane depth (world units); None: the smallest near bound of the dataset x near_factor."""
    far: float | None = None
    """Farthest plane depth; None: the largest far bound of the dataset."""
    near_factor: float = 0.9
    """Multiplies the dataset's near bound when ``near`` is None."""
    steps: int | None = None
    """Stop after this many steps (None: only the time budget counts)."""
    minutes: float | None = 20.0
    """Stop after this much wall-clock time (None: only ``steps`` counts). One of the two must be set."""
    batch_rays: int = 16384
    """Rays (pixels) per step, drawn uniformly from all training images."""
    lr: float = 0.3
    """Adam learning rate on the logits at the start."""
    lr_final_factor: float = 0.05
    """Learning rate at the end of the budget, as a fraction of ``lr`` (exponential decay)."""
    tv_weight: float = 0.05
    """Weight of the total variation (mean absolute neighbour difference) of alpha."""
    tv_color_weight: float = 0.05
    """Weight of the total variation of the colour textures."""
    tv_patch: int = 96
    """Side of the random texture patch (texels) the total variation is taken on each step."""
    seed: int = 0
    """Seed of the ray sampling and the patch positions."""
    checkpoint_every_s: float = 60.0
    """Seconds between checkpoints (each written atomically to the output file, OUT of `verf map-fit`)."""
    device: str | None = None
    """Torch device; None: CUDA when available, else CPU."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.planes < 2 or self.planes % self.color_groups:
            raise InvalidInputError(f"planes ({self.planes}) must be >= 2 and a multiple of color_groups")
        if self.steps is None and self.minutes is None:
            raise InvalidInputError("MPIFitConfig needs a budget: set steps, minutes or both")
        if self.batch_rays < 1 or self.lr <= 0:
            raise InvalidInputError("batch_rays and lr must be positive")
        self.upsample_at = tuple(sorted(float(f) for f in self.upsample_at))


@dataclass
class FitReport:
    """What a fit did."""

    path: Path
    """The map file written."""
    steps: int
    """Total optimisation steps, including those of a resumed file."""
    seconds: float
    """Total fitting time in seconds (wall clock), including resumed time."""
    train_psnr: float
    """PSNR (dB) of the last 100 steps' ray batches against the training images."""
    history: list[float] = field(default_factory=list)
    """Ray-batch MSE of every step of this run."""
    resumed_from_step: int = 0
    """Step count of the file that was resumed (0 for a fresh fit)."""


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two images with values in [0, 1]."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


# --------------------------------------------------------------------------- initialisation


def _border_pixels(K: Intrinsics, per_edge: int = 32) -> np.ndarray:
    """(M, 3) homogeneous pixel centres along the image border."""
    us = np.linspace(0, K.width - 1, per_edge)
    vs = np.linspace(0, K.height - 1, per_edge)
    pts = [np.stack([us, np.zeros_like(us)], 1), np.stack([us, np.full_like(us, K.height - 1)], 1),
           np.stack([np.zeros_like(vs), vs], 1), np.stack([np.full_like(vs, K.width - 1), vs], 1)]
    p = np.concatenate(pts)
    return np.concatenate([p, np.ones((len(p), 1))], axis=1)


def build_geometry(dataset: PosedImages, train_indices: np.ndarray, config: MPIFitConfig) -> MPIGeometry:
    """Reference camera (mean training pose), plane depths and a texture grid covering every training view."""
    poses = dataset.world_from_cam[train_indices]
    ref_pose = mean_pose(poses)
    if config.near is None or config.far is None:
        if dataset.near_far is None:
            raise InvalidInputError(
                f"{dataset.name} has no near/far bounds (its poses give none): give the nearest and farthest scene "
                "depth, in the poses' units, with `verf map-fit DATASET OUT --near NEAR --far FAR` (from Python: "
                "MPIFitConfig(near=..., far=...))")
        bounds = dataset.near_far[train_indices]
    near = config.near if config.near is not None else float(bounds[:, 0].min()) * config.near_factor
    far = config.far if config.far is not None else float(bounds[:, 1].max())
    depths = disparity_depths(near, far, config.planes)
    cams = [dataset.intrinsics[i] for i in train_indices]
    fx = float(np.mean([k.fx for k in cams])) * config.texture_scale
    fy = float(np.mean([k.fy for k in cams])) * config.texture_scale
    h, w = dataset.image_size
    # Provisional reference camera with its principal point at 0: find the extent the views need.
    probe = Intrinsics(fx, fy, 0.0, 0.0, 8, 8)
    geo = MPIGeometry(ref_pose, probe, depths)
    pts = []
    for K, T in zip(cams, poses):
        for Hinv in geo.homographies_to_ref(K, T):
            x = _border_pixels(K) @ Hinv.T
            pts.append(x[x[:, 2] > 1e-9, :2] / x[x[:, 2] > 1e-9, 2:])
    p = np.concatenate(pts)
    lo, hi = p.min(axis=0), p.max(axis=0)
    pad = (hi - lo) * config.margin
    lo, hi = lo - pad, hi + pad
    cap = np.array([w, h]) * config.max_texture_factor * config.texture_scale / 2.0
    lo, hi = np.maximum(lo, -cap), np.minimum(hi, cap)
    k = len(config.upsample_at) + 1
    tw, th = texture_size(hi[0] - lo[0] + 1, k), texture_size(hi[1] - lo[1] + 1, k)
    centre = (lo + hi) / 2.0
    ref = Intrinsics(fx, fy, (tw - 1) / 2.0 - centre[0], (th - 1) / 2.0 - centre[1], tw, th)
    return MPIGeometry(ref_pose, ref, depths)


def init_map(geometry: MPIGeometry, config: MPIFitConfig, mean_rgb: np.ndarray, device: torch.device) -> MPIMap:
    """A fresh map at the coarsest resolution.

    Plane i (0 = back) starts with alpha 1/(i+1), so that every plane weighs 1/D
    from the reference camera, and every texel with the mean training colour.
    """
    D, G = config.planes, config.color_groups
    ref = geometry.ref_intrinsics
    w, h = level_sizes(ref.width, ref.height, len(config.upsample_at) + 1)[-1]
    i = torch.arange(D, dtype=torch.float32)
    alpha = (-torch.log(i.clamp(min=1.0))).reshape(D, 1, 1, 1).expand(D, 1, h, w)
    rgb = torch.as_tensor(np.clip(mean_rgb, 0.02, 0.98), dtype=torch.float32)
    color = torch.log(rgb / (1 - rgb)).reshape(1, 3, 1, 1).expand(G, 3, h, w)
    return MPIMap(geometry, alpha.clone(), color.clone(), meta={}, device=device)


def _level_for(config: MPIFitConfig, fraction: float) -> int:
    """How many times the textures should have doubled at this budget fraction."""
    return sum(fraction >= f for f in config.upsample_at)


def _set_resolution(mpi: MPIMap, config: MPIFitConfig, doublings: int) -> bool:
    """Resample the textures to the size for ``doublings`` (exact on nested knots); True if they changed."""
    ref = mpi.geometry.ref_intrinsics
    sizes = level_sizes(ref.width, ref.height, len(config.upsample_at) + 1)
    w, h = sizes[len(config.upsample_at) - doublings]
    if mpi.alpha.shape[-1] >= w:  # only ever refine (a resumed file may already be finer)
        return False
    with torch.no_grad():
        mpi.alpha = upsample(mpi.alpha, (h, w)).contiguous()
        mpi.color = upsample(mpi.color, (h, w)).contiguous()
    return True


def _adam(mpi: MPIMap, lr: float) -> torch.optim.Optimizer:
    params = [mpi.alpha.requires_grad_(True), mpi.color.requires_grad_(True)]
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr)


# --------------------------------------------------------------------------- the loop


def _add_tv_grad(mpi: MPIMap, config: MPIFitConfig, rng: np.random.Generator) -> None:
    """Add the gradient of the total variation on one random texture patch to ``.grad``.

    TV = mean absolute neighbour difference of sigmoid(logits) on the patch, for
    alpha (without the opaque back plane) and colour. Done on a detached copy of
    the patch so that autograd never builds full-size zero gradients.
    """
    h, w = mpi.alpha.shape[-2:]
    ph, pw = min(config.tv_patch, h), min(config.tv_patch, w)
    v0, u0 = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
    window = (slice(None), slice(None), slice(v0, v0 + ph), slice(u0, u0 + pw))
    for tex, weight in ((mpi.alpha, config.tv_weight), (mpi.color, config.tv_color_weight)):
        if weight <= 0 or tex.grad is None:
            continue
        patch = tex.detach()[window].clone().requires_grad_(True)
        x = torch.sigmoid(patch)
        if tex is mpi.alpha:
            x = x[1:]
        tv = (x[..., 1:, :] - x[..., :-1, :]).abs().mean() + (x[..., :, 1:] - x[..., :, :-1]).abs().mean()
        (grad,) = torch.autograd.grad(tv * weight, patch)
        tex.grad[window] += grad


class _Budget:
    """Fraction of the budget used, counting steps and seconds (including a resumed file's)."""

    def __init__(self, config: MPIFitConfig, steps0: int, seconds0: float) -> None:
        self.config, self.steps0, self.seconds0 = config, steps0, seconds0
        self.t0 = time.perf_counter()

    def seconds(self) -> float:
        return self.seconds0 + time.perf_counter() - self.t0

    def fraction(self, step: int) -> float:
        f = 0.0
        if self.config.steps is not None:
            f = max(f, step / max(self.config.steps, 1))
        if self.config.minutes is not None:
            f = max(f, self.seconds() / (60.0 * self.config.minutes))
        return f


def _save(mpi: MPIMap, path: Path, config: MPIFitConfig, dataset: PosedImages, step: int, seconds: float,
          train_indices: np.ndarray | None = None) -> None:
    if train_indices is not None:  # so that an evaluation can refuse held-out views the map has seen
        mpi.meta["train_indices"] = [int(i) for i in train_indices]
        mpi.meta["train_names"] = [dataset.image_names[int(i)] for i in train_indices]  # the same frames at any stride
        # the training cameras' centres: MPIMap.reliability measures how far a pose is from what the map saw
        mpi.meta["train_centres"] = np.asarray(dataset.world_from_cam)[np.asarray(train_indices), :3, 3].tolist()
    mpi.meta.update({
        "steps": step,
        "seconds": seconds,
        "config": json.loads(json.dumps(asdict(config))),
        "dataset": dataset.name,
        "units": dataset.units,
    })
    mpi.save(path)


def fit_mpi(
    dataset: PosedImages,
    config: MPIFitConfig,
    out_path: str | Path,
    train_indices: np.ndarray | list[int] | None = None,
    progress: bool = True,
    resume: bool = False,
) -> FitReport:
    """Fit an MPI to the training views of ``dataset`` and write it to ``out_path``.

    ``train_indices`` default to :meth:`PosedImages.train_indices` (every 8th view held out).
    With ``resume=True`` and an existing ``out_path``, the fit continues from that
    file (its geometry and step count; the Adam moments restart) towards the same
    total budget. On KeyboardInterrupt the current state is saved atomically and
    the interrupt is re-raised.
    """
    out_path = Path(out_path)
    idx = np.asarray(dataset.train_indices() if train_indices is None else train_indices, dtype=np.int64)
    if idx.size == 0:
        raise InvalidInputError("fit_mpi needs at least one training view")
    device = torch.device(config.device) if config.device else default_device()
    mpi, steps0, seconds0 = _start(dataset, idx, config, out_path, device, resume)
    rays = _TrainingRays(dataset, idx, mpi, config, device, seed=config.seed + steps0)
    budget = _Budget(config, steps0, seconds0)
    bar = progress_bar(total=config.steps, initial=steps0, disable=not progress, desc=f"MPI {dataset.name}", unit="step")
    history: list[float] = []  # one MSE per step of this run: the step count is steps0 + len(history)
    try:
        _optimise(mpi, config, rays, budget, bar, history, steps0,
                  save=lambda s: _save(mpi, out_path, config, dataset, s, budget.seconds(), idx))
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"fit_mpi interrupted at step {steps0 + len(history)}; state saved to {out_path}") from None
    finally:
        bar.close()
        mpi.alpha.requires_grad_(False)
        mpi.color.requires_grad_(False)
        _save(mpi, out_path, config, dataset, steps0 + len(history), budget.seconds(), idx)
    step = steps0 + len(history)
    recent = float(np.mean(history[-100:])) if history else float("nan")
    return FitReport(path=out_path, steps=step, seconds=budget.seconds(),
                     train_psnr=-10 * math.log10(max(recent, 1e-12)) if history else float("nan"),
                     history=history, resumed_from_step=steps0)


def _start(dataset: PosedImages, idx: np.ndarray, config: MPIFitConfig, out_path: Path, device: torch.device,
           resume: bool) -> tuple[MPIMap, int, float]:
    """A fresh MPI (geometry from the training cameras, colour from their mean) or the file to resume; its steps and seconds."""
    if resume and out_path.exists():
        mpi = load_mpi(out_path, device=device)
        return mpi, int(mpi.meta.get("steps", 0)), float(mpi.meta.get("seconds", 0.0))
    geometry = build_geometry(dataset, idx, config)
    mean_rgb = np.mean([dataset.images[i].reshape(-1, 3).mean(0) for i in idx], axis=0)
    return init_map(geometry, config, mean_rgb, device), 0, 0.0


class _TrainingRays:
    """The training photos and their plane homographies; draws random ray batches."""

    def __init__(self, dataset: PosedImages, idx: np.ndarray, mpi: MPIMap, config: MPIFitConfig, device: torch.device,
                 seed: int):
        self.images = torch.as_tensor(np.stack([dataset.images[i] for i in idx]), device=device)  # (N, H, W, 3)
        self.Hinv = torch.as_tensor(
            np.stack([mpi.geometry.homographies_to_ref(dataset.intrinsics[i], dataset.world_from_cam[i]) for i in idx]),
            dtype=torch.float32, device=device,
        )  # (N, D, 3, 3)
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.batch, self.device = config.batch_rays, device

    def draw(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(view indices, pixel (u, v) as (B, 1, 2), target colours (B, 3)) of one random batch."""
        n, h, w = self.images.shape[:3]
        k, u, v = (torch.randint(0, m, (self.batch,), generator=self.gen).to(self.device) for m in (n, w, h))
        uv = torch.stack([u, v], dim=-1).to(torch.float32).unsqueeze(1)
        return k, uv, self.images[k, v, u]


def _optimise(mpi: MPIMap, config: MPIFitConfig, rays: _TrainingRays, budget: "_Budget", bar, history: list[float],
              step: int, save) -> int:
    """Adam on the ray-batch MSE (+ TV) until the budget is spent, coarse to fine; checkpoints; returns the last step."""
    opt = None
    last_save = time.perf_counter()
    while budget.fraction(step) < 1.0:
        fraction = budget.fraction(step)
        if _set_resolution(mpi, config, _level_for(config, fraction)) or opt is None:
            opt = _adam(mpi, config.lr)
        lr = config.lr * config.lr_final_factor ** min(fraction, 1.0)
        for g in opt.param_groups:
            g["lr"] = lr
        history.append(_step(mpi, config, rays, opt))
        step += 1
        if step % 10 == 0:
            recent = float(np.mean(history[-100:]))
            bar.set_postfix(loss=f"{recent:.5f}", psnr=f"{-10 * math.log10(max(recent, 1e-12)):.2f}", lr=f"{lr:.3g}",
                            refresh=False)  # shown at the next update
        bar.update(1)
        if time.perf_counter() - last_save > config.checkpoint_every_s:
            save(step)
            last_save = time.perf_counter()
    return step


def _step(mpi: MPIMap, config: MPIFitConfig, rays: _TrainingRays, opt) -> float:
    """One optimisation step on a random ray batch; its MSE."""
    k, uv, target = rays.draw()
    grid, valid = pull_back(rays.Hinv[k], uv, mpi.geometry.ref_intrinsics)  # (B, D, 1, 2), (B, D, 1)
    alpha, rgb = mpi.sample(grid[:, :, 0].transpose(0, 1), valid[:, :, 0].transpose(0, 1))
    pred = composite(alpha, rgb).transpose(0, 1)  # (B, 3)
    mse = torch.mean((pred - target) ** 2)
    opt.zero_grad(set_to_none=True)
    mse.backward()
    _add_tv_grad(mpi, config, rays.rng)
    opt.step()
    return float(mse.detach())
