"""A 3D Gaussian map fused from an RGB-D run's depth and poses, on the CPU (``verf map-fit RGBD_FOLDER map.ply``).

The map is an INRIA 3DGS ``.ply``, the same map type a GPU-trained scene is, built in minutes:

1. **Keyframes** from the training frames only (index % 8 != 0; the held-out frames are never used): a frame
   becomes a keyframe when the camera has moved ``keyframe_translation`` (times the median scene depth) or turned
   ``keyframe_rotation_deg`` since the last one; at most ``max_keyframes``, evenly thinned.
2. **Back-projection** of every ``pixel_step``-th depth pixel through the dataset's pinhole K (the loaders
   already undistort depth with the colour). Each pixel gets a normal from the depth image (cross product of the
   one-sided neighbour differences with the smaller depth change; none across a depth edge or at grazing
   incidence) and a weight ``cos / z^2`` (structured-light noise grows with z^2).
3. **Voxel fusion**: per voxel (``voxel_size``, by default chosen from the data so that the surface needs about
   ``max_gaussians`` voxels) the weighted mean position, the mean normal, the mean colour and the smallest pixel
   footprint ``z / f`` of the points that fell in it. Outliers go: a voxel needs ``min_keyframes`` keyframes
   whose (smoothed) depth at its projection agrees with its depth; a voxel that keyframes see *through* (their
   depth lies well beyond it: free space) more often than they see it at its depth is dropped; so is a voxel
   with fewer than ``min_neighbours`` occupied neighbours among its 26.
4. **Splats**: one flat Gaussian per voxel, its thin axis along the voxel's normal, its in-plane axes and
   standard deviations ``sigma_factor`` times those of the voxel's points (so a voxel at an object's edge gets a
   splat over its filled part only; at least ``footprint_factor`` pixel footprints), opacity ``opacity``.
5. **Colours** fitted to the training photos by damped linear least squares
   (:func:`verf.maps.gaussians_from_mesh.fit_colours`: a render is linear in the colours for fixed geometry),
   then optionally SH degree 1 (:func:`verf.maps.gaussians_from_mesh.fit_view_dependent`).
6. **Refinement** (optional, ``refine_minutes`` > 0): :func:`verf.maps.gaussian_fit.fit_gaussians` started from
   the fused splats (its resume path: the .ply, no optimiser state), on the same training frames only, within a
   time budget; its schedule is set for a good initial map (:func:`refine_fit_config`): half size throughout
   (no quarter size), no densification, pruning or opacity reset (the Gaussian count stays the fused one), SH
   degree 0. Positions, scales, rotations, opacities and colours all move against the photos (L1 + SSIM). The
   exported room's figures (held-out PSNR before and after, steps, time) are in benchmarks/results/rgbd_maps.json.

The result is written with :func:`verf.maps.gaussians.save_ply`, with ``OUT.fit.json`` beside it (the training
views, the keyframes, the settings and the time per stage), and :func:`fuse_rgbd` reports the held-out PSNR.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from verf.config_checks import check_types
from verf.datasets.base import PosedImages
from verf.errors import DatasetError, InvalidInputError
from verf.maps.gaussians import SH_C0, GaussianMap, GaussianRenderConfig, GaussianSplats, save_ply


@dataclass(frozen=True)
class RGBDFusionConfig:
    """How an RGB-D run's depth is fused into a Gaussian map (``verf map-fit`` on a dataset with depth)."""

    max_gaussians: int = 300_000
    """Gaussian budget: the automatic voxel size is chosen so that the fused surface holds at most this many."""
    voxel_size: float | None = None
    """Voxel edge in the dataset's units (None: automatic, from the scene's extent, the pixel footprint and
    ``max_gaussians``; never finer than ``min_voxel_pixels`` pixel footprints at the median depth)."""
    min_voxel_pixels: float = 2.0
    """The automatic voxel is at least this many pixel footprints (median depth / f) wide."""
    max_keyframes: int = 60
    """At most this many keyframes are fused (evenly thinned from those the motion thresholds pick)."""
    keyframe_translation: float = 0.05
    """A training frame becomes a keyframe when the camera moved this fraction of the median depth since the last..."""
    keyframe_rotation_deg: float = 5.0
    """... or turned this many degrees."""
    pixel_step: int = 2
    """Back-project every pixel_step-th pixel in each direction (1: every pixel)."""
    max_depth: float | None = None
    """Ignore depth beyond this (dataset units; None: no limit beyond the sensor's own)."""
    smooth_radius: int = 2
    """Depth is averaged over (2 r + 1)^2 pixels (edge-aware: neighbours within edge_jump of the centre only)
    before back-projection: the sensor's noise and quantisation steps average out (0: raw depth)."""
    normal_baseline: int = 2
    """Normals from depth differences this many pixels apart."""
    edge_jump: float = 0.05
    """No normal (and no point) where neighbouring depths differ by more than this fraction of the depth."""
    min_cos: float = 0.15
    """Drop points seen at grazing incidence: |cos| between ray and normal below this."""
    min_keyframes: int = 2
    """A voxel needs at least this many keyframes whose depth agrees with it (within the tolerance)."""
    free_space_ratio: float = 1.0
    """Drop a voxel that more than this many times as many keyframes see through (measured depth beyond it by
    more than the tolerance) as see it at its depth."""
    depth_tolerance: float = 2.0
    """Depth agreement tolerance of the free-space test, in voxels (plus three sigmas of ``depth_noise``)."""
    depth_noise: float = 0.001
    """Noise of the smoothed depth, sigma(z) = depth_noise * z^2 (dataset units; a Kinect's raw depth: about
    0.002 per metre, the smoothed depth about half that): the agreement tolerance adds three sigmas."""
    min_neighbours: int = 2
    """Drop voxels with fewer occupied neighbours (of 26) than this (isolated specks)."""
    sigma_factor: float = 2.2
    """A splat's in-plane standard deviations are this times those of its voxel's points along the same axes
    (a voxel full of points: 0.64 voxel, so neighbours overlap and there are no holes; a voxel at an object's
    edge, half full: narrower across the edge)."""
    min_sigma: float = 0.3
    """... and at least this fraction of the voxel (voxels with very few points)."""
    footprint_factor: float = 0.7
    """... and at least this many pixel footprints (nearest observation's depth / f)."""
    thickness: float = 0.1
    """Standard deviation along the normal over the in-plane one (flat disks)."""
    opacity: float = 0.95
    """Opacity of every splat."""
    fit_views: int = 24
    """Training photos the colours are fitted to (evenly spread; 0: keep the voxels' mean colours)."""
    fit_scale: float = 1.0
    """The colours are fitted at this fraction of the photos' size (area-filtered; 1: full size, which the room
    measured best: 24 views at full size 17.7 dB held-out, 48 at half size 17.5 dB)."""
    fit_iterations: int = 60
    """Conjugate-gradient iterations of the colour least squares."""
    fit_damp: float = 0.1
    """Damping of the colour fit towards the voxels' mean colours."""
    sh_degree: int = 0
    """0: one colour per Gaussian; 1: also fit the linear (view-dependent) SH terms."""
    view_dependent_passes: int = 1
    """Passes of the SH degree-1 fit (with sh_degree 1)."""
    threads: int = 2
    """numba threads for the renders of the fit."""
    refine_minutes: float = 3.0
    """After the fusion and the colour fit, refine every Gaussian (position, scale, rotation, opacity, colour)
    against the training photos with verf's CPU 3DGS fit for at most this many minutes (0: no refinement; `verf
    map-fit` also keeps it within ``map_fit_minutes`` and --minutes, counting the fusion and the closing check).
    Chosen on the exported room (120 frames, 504x378, 256k fused Gaussians, 2 cores busy with other jobs): there 3
    minutes took its held-out PSNR from 17.73 to 20.79 dB (401 half-size steps); the results file's run, on a quiet
    machine, is in benchmarks/results/rgbd_maps.json."""
    map_fit_minutes: float = 10.0
    """`verf map-fit` keeps the whole RGB-D run (loading, fusion, colour fit, refinement, the closing map-check)
    within this many minutes, and within --minutes (the smaller): the refinement gets what is left, at most
    ``refine_minutes``, and none when the fusion and the check's estimate (``CHECK_RESERVE``) leave nothing.
    The closing check probes at most 24 of the held-out frames (``FIT_CHECK_MAX_VIEWS`` in verf/cli.py), so on a
    700-frame run it stays within minutes; benchmarks/results/rgbd_maps.json estimates such a run's whole fit."""
    refine_steps: int | None = None
    """... and at most this many steps (one training photo a step; None: only the time counts; `verf map-fit
    --steps N` sets it when it is None)."""
    refine_max_side: int = 640
    """The refinement trains on the photos shrunk to this long side (pixels) at most ..."""
    refine_coarse_until: float = 1.0
    """... and at half that size until this fraction of its budget, then at that size (1: half size throughout;
    0: that size throughout). A half-size step costs about a third: on the room, 3 minutes at half size
    throughout (401 steps) gave 20.79 dB held-out, half size to 0.6 then full size (259 steps) 19.37 dB; 1-minute
    trials: 120 half-size steps 18.14 dB, 60 full-size 18.00, 240 quarter-size 17.76 (from 17.73)."""
    refine_lr_means: float = 1.6e-4
    """The refinement's learning rate of the means at its start, times the scene extent, decaying to 1/100 of it
    (a fit from scratch's rates; on the room, 120 steps at half size: 18.25 dB held-out, 18.14 with a tenth)."""
    refine_sh_degree: int = 0
    """SH degree of the refined colours (0-3; above 0 the .ply holds view-dependent terms)."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.max_gaussians < 1 or self.max_keyframes < 1 or self.pixel_step < 1 or self.min_keyframes < 1:
            raise InvalidInputError("max_gaussians, max_keyframes, pixel_step and min_keyframes must be >= 1")
        if self.voxel_size is not None and not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise InvalidInputError(f"voxel_size must be a positive number (dataset units), got {self.voxel_size}")
        if self.sh_degree not in (0, 1):
            raise InvalidInputError(f"sh_degree must be 0 or 1, got {self.sh_degree}")
        if not 0 < self.opacity <= 1:
            raise InvalidInputError(f"opacity must lie in (0, 1], got {self.opacity}")
        if not (math.isfinite(self.refine_minutes) and self.refine_minutes >= 0):
            raise InvalidInputError(f"refine_minutes must be >= 0 (0: no refinement), got {self.refine_minutes}")
        if self.refine_steps is not None and self.refine_steps < 0:
            raise InvalidInputError(f"refine_steps must be >= 0 or None, got {self.refine_steps}")
        if not 0 <= self.refine_sh_degree <= 3 or self.refine_max_side < 8 or not self.refine_lr_means >= 0:
            raise InvalidInputError("refine_sh_degree must be 0-3, refine_max_side >= 8 and refine_lr_means >= 0")
        if not self.map_fit_minutes > 0:
            raise InvalidInputError(f"map_fit_minutes must be positive, got {self.map_fit_minutes}")
        if not 0 <= self.refine_coarse_until <= 1:
            raise InvalidInputError(f"refine_coarse_until must lie in [0, 1], got {self.refine_coarse_until}")
        if not 0 < self.fit_scale <= 1:
            raise InvalidInputError(f"fit_scale must lie in (0, 1], got {self.fit_scale}")
        for name in ("sigma_factor", "thickness", "min_voxel_pixels", "depth_tolerance", "keyframe_translation",
                     "keyframe_rotation_deg"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass
class RGBDFusionReport:
    """What a fusion did."""

    path: Path
    n_gaussians: int
    voxel_size: float
    keyframes: list[int]
    train_indices: list[int]
    seconds: dict = field(default_factory=dict)
    """Wall time per stage (keyframes, fuse, filter, splats, colour_fit, view_dependent, write) and total."""
    voxels: dict = field(default_factory=dict)
    """Voxel counts: occupied, then kept after each filter."""
    colour_fit: dict = field(default_factory=dict)
    heldout_psnr: float = float("nan")
    """Mean PSNR (dB) of the map's renders at the held-out frames against their photos."""
    heldout_psnr_per_view: dict = field(default_factory=dict)
    map_check: dict | None = None
    """:func:`verf.evaluation.map_check.check_map`'s result, when a dataset path was given."""
    refine: dict = field(default_factory=dict)
    """The refinement: ran (bool), why not, minutes (its budget), seconds, steps, the training frames it used,
    n_gaussians, heldout_psnr_before / heldout_psnr_after (dB; ``heldout_psnr`` is the written map's), and the
    fit's train_psnr of its last steps."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["path"] = str(self.path)
        return d


# --------------------------------------------------------------------------- keyframes


def select_keyframes(world_from_cam: np.ndarray, candidates, translation: float, rotation_deg: float,
                     max_keyframes: int) -> np.ndarray:
    """Indices (of ``candidates``, in order) where the camera moved ``translation`` or turned ``rotation_deg``
    since the previous keyframe; evenly thinned to ``max_keyframes``."""
    cand = np.asarray(candidates, np.int64)
    if cand.size == 0:
        return cand
    keep = [int(cand[0])]
    cos_min = math.cos(math.radians(rotation_deg))
    for i in cand[1:]:
        a, b = world_from_cam[keep[-1]], world_from_cam[int(i)]
        moved = np.linalg.norm(a[:3, 3] - b[:3, 3])
        cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
        if moved >= translation or cos <= cos_min:
            keep.append(int(i))
    keep = np.asarray(keep, np.int64)
    if len(keep) > max_keyframes:
        keep = keep[np.unique(np.round(np.linspace(0, len(keep) - 1, max_keyframes)).astype(np.int64))]
    return keep


# --------------------------------------------------------------------------- depth -> points


def smooth_depth(depth: np.ndarray, radius: int, jump: float) -> np.ndarray:
    """Edge-aware box filter: each valid pixel becomes the mean of the valid depths within ``radius`` pixels
    that differ from it by at most ``jump`` times its depth (0 stays 0). Sensor noise (which grows with z^2)
    and quantisation steps average out; depth edges do not blur."""
    z = np.asarray(depth, np.float32)
    valid = z > 0
    if radius <= 0:
        return np.where(valid, z, 0.0).astype(np.float32)
    pad = np.pad(np.where(valid, z, 0.0), radius)
    H, W = z.shape
    acc = np.zeros((H, W), np.float32)
    cnt = np.zeros((H, W), np.float32)
    tol = jump * z
    for dv in range(2 * radius + 1):
        for du in range(2 * radius + 1):
            n = pad[dv:dv + H, du:du + W]
            ok = (n > 0) & (np.abs(n - z) <= tol)
            acc += np.where(ok, n, 0.0)
            cnt += ok
    return np.where(valid, acc / np.maximum(cnt, 1.0), 0.0).astype(np.float32)


def depth_points(depth: np.ndarray, K, world_from_cam: np.ndarray, step: int, edge_jump: float, min_cos: float,
                 max_depth: float | None = None, smooth_radius: int = 2, normal_baseline: int = 2):
    """(world points, world unit normals facing the camera, weights, pixel rows, pixel cols, z) of the valid
    pixels of a depth image on a ``step`` grid, after :func:`smooth_depth`. Normals from the cross product of
    the neighbour differences ``normal_baseline`` pixels away (the side with the smaller depth change); pixels
    next to a depth edge or seen at grazing incidence go."""
    z = np.asarray(depth, np.float64)
    valid = np.isfinite(z) & (z > 0)
    if max_depth is not None:
        valid &= z <= max_depth
    z = smooth_depth(np.where(valid, z, 0.0), smooth_radius, edge_jump).astype(np.float64)
    H, W = z.shape
    vv, uu = np.mgrid[0:H, 0:W]
    rx = (uu - K.cx) / K.fx
    ry = (vv - K.cy) / K.fy
    P = np.stack([rx * z, ry * z, z], axis=-1)
    b = max(1, int(normal_baseline))

    def tangent(axis):
        n = z.shape[axis]
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, n - b), slice(b, n)
        d = P[tuple(hi)] - P[tuple(lo)]
        ok = valid[tuple(hi)] & valid[tuple(lo)]
        zz = np.minimum(z[tuple(hi)], z[tuple(lo)])
        ok &= np.abs(d[..., 2]) <= edge_jump * b * np.maximum(zz, 1e-12)
        pf, pb = [(0, 0)] * 2, [(0, 0)] * 2
        pf[axis], pb[axis] = (0, b), (b, 0)
        fwd, bwd = np.pad(d, pf + [(0, 0)]), np.pad(d, pb + [(0, 0)])
        okf, okb = np.pad(ok, pf), np.pad(ok, pb)
        use_f = okf & (~okb | (np.abs(fwd[..., 2]) <= np.abs(bwd[..., 2])))
        return np.where(use_f[..., None], fwd, bwd), okf | okb

    tx, okx = tangent(1)
    ty, oky = tangent(0)
    sl = (slice(step // 2, None, step), slice(step // 2, None, step))
    tx, ty = tx[sl], ty[sl]
    ok = (valid & okx & oky)[sl]
    n = np.cross(tx[ok], ty[ok])
    p = P[sl][ok]
    nn = np.linalg.norm(n, axis=1)
    good = nn > 0
    n = n / np.maximum(nn, 1e-30)[:, None]
    dist = np.linalg.norm(p, axis=1)
    cos = -(n * p).sum(1) / np.maximum(dist, 1e-30)
    n = np.where((cos < 0)[:, None], -n, n)  # face the camera
    cos = np.abs(cos)
    good &= cos >= min_cos
    p, n, cos = p[good], n[good], cos[good]
    zc = p[:, 2]
    rows, cols = vv[sl][ok][good], uu[sl][ok][good]
    R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
    return p @ R.T + t, n @ R.T, cos / (zc * zc), rows, cols, zc


_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
_OFF = 1 << 20
"""Voxel coordinates are stored with this offset in 21 bits each of one int64 key."""


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    ijk = np.floor(points / voxel).astype(np.int64) + _OFF
    if (ijk < 0).any() or (ijk >= 2 * _OFF).any():
        raise InvalidInputError(f"voxel size {voxel:g} is too fine for the scene's extent (over 2^20 voxels an axis)")
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def _neighbour_counts(keys_sorted: np.ndarray) -> np.ndarray:
    """Occupied voxels among the 26 neighbours of each (sorted, unique) key."""
    count = np.zeros(len(keys_sorted), np.int32)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if di == dj == dk == 0:
                    continue
                q = keys_sorted + ((di << 42) + (dj << 21) + dk)
                pos = np.searchsorted(keys_sorted, q)
                pos = np.minimum(pos, len(keys_sorted) - 1)
                count += keys_sorted[pos] == q
    return count


def _auto_voxel(points: np.ndarray, footprint: float, cfg: RGBDFusionConfig) -> float:
    """The voxel size at which the occupied surface voxels of ``points`` number about ``max_gaussians`` (a surface:
    the count goes as 1 / voxel^2), at least ``min_voxel_pixels`` footprints."""
    v = max(cfg.min_voxel_pixels * footprint, 1e-12)
    for _ in range(6):
        n = len(np.unique(voxel_keys(points, v)))
        if n <= cfg.max_gaussians:
            break
        v *= math.sqrt(n / cfg.max_gaussians) * 1.02
    return float(v)


# --------------------------------------------------------------------------- the fusion


def _require_depths(dataset: PosedImages) -> None:
    if dataset.depths is None:
        raise DatasetError(
            f"{dataset.name}: this dataset has no depth images, and a map fused from depth needs them; give a TUM "
            "RGB-D folder (rgb.txt, depth.txt, groundtruth.txt, intrinsics.json) or fit the map from the photos "
            "alone with `verf map-fit --representation gaussians` (or mpi)")
    if not any(np.any(d > 0) for d in dataset.depths):
        raise DatasetError(f"{dataset.name}: every depth image is empty (all 0 = missing); check the depth files "
                           "and the depth scale (TUM: 5000 per metre)")


def fuse_splats(dataset: PosedImages, config: RGBDFusionConfig | None = None, train_indices=None, log=None
                ) -> tuple[GaussianSplats, dict]:
    """The fused, filtered, oriented splats (colours: the voxels' mean photo colours) and what was done."""
    cfg = config or RGBDFusionConfig()
    _require_depths(dataset)
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    idx = np.asarray(dataset.train_indices() if train_indices is None else train_indices, np.int64)
    if idx.size == 0:
        raise InvalidInputError("fuse_rgbd needs at least one training frame")
    with_depth = np.array([np.any(dataset.depths[i] > 0) for i in idx], bool)
    idx_d = idx[with_depth]
    if idx_d.size == 0:
        raise DatasetError(f"{dataset.name}: none of the {idx.size} training frames has any valid depth")
    zs = np.concatenate([dataset.depths[i][dataset.depths[i] > 0][::97] for i in idx_d])
    median_z = float(np.median(zs))
    Ks = dataset.intrinsics
    f_med = float(np.median([0.5 * (Ks[i].fx + Ks[i].fy) for i in idx_d]))
    kf = select_keyframes(dataset.world_from_cam, idx_d, cfg.keyframe_translation * median_z,
                          cfg.keyframe_rotation_deg, cfg.max_keyframes)
    t1 = time.perf_counter()
    # back-project every keyframe
    pts, nrm, wts, col, kid, foot, smoothed = [], [], [], [], [], [], []
    for j, i in enumerate(kf):
        K = Ks[i]
        d = np.asarray(dataset.depths[i], np.float32)
        if cfg.max_depth is not None:
            d = np.where(d <= cfg.max_depth, d, 0.0).astype(np.float32)
        d = smooth_depth(d, cfg.smooth_radius, cfg.edge_jump)
        smoothed.append(d)
        p, n, w, r, c, z = depth_points(d, K, dataset.world_from_cam[i], cfg.pixel_step, cfg.edge_jump, cfg.min_cos,
                                        None, 0, cfg.normal_baseline)
        pts.append(p.astype(np.float64))
        nrm.append(n.astype(np.float32))
        wts.append(w)
        col.append(dataset.images[i][r, c].astype(np.float32))
        kid.append(np.full(len(p), j, np.int32))
        foot.append((z / (0.5 * (K.fx + K.fy))).astype(np.float32))
    P = np.concatenate(pts)
    if len(P) == 0:
        raise DatasetError(f"{dataset.name}: the keyframes' depth gave no usable points (all edges or grazing?)")
    N_, Wt, C, KID, FOOT = (np.concatenate(a) for a in (nrm, wts, col, kid, foot))
    del pts, nrm, wts, col, kid, foot
    voxel = cfg.voxel_size or _auto_voxel(P, median_z / f_med, cfg)
    log(f"{len(kf)} keyframes of {idx.size} training frames, {len(P):,} points, voxel {voxel:.4g}")
    keys = voxel_keys(P, voxel)
    ukeys, inv = np.unique(keys, return_inverse=True)
    M = len(ukeys)
    wsum = np.bincount(inv, Wt, minlength=M)
    mean = np.stack([np.bincount(inv, Wt * P[:, k], minlength=M) for k in range(3)], 1) / wsum[:, None]
    # the points' spread in the voxel (second moments about the voxel's mean): a splat covers where they are
    D = P - mean[inv]
    mom = np.stack([np.bincount(inv, Wt * D[:, a] * D[:, b], minlength=M) for a, b in _PAIRS], 1) / wsum[:, None]
    del D
    nsum = np.stack([np.bincount(inv, Wt * N_[:, k], minlength=M) for k in range(3)], 1)
    csum = np.stack([np.bincount(inv, C[:, k], minlength=M) for k in range(3)], 1)
    cnt = np.bincount(inv, minlength=M)
    colour = csum / cnt[:, None]
    fmin = np.full(M, np.inf, np.float32)
    np.minimum.at(fmin, inv, FOOT)
    pair = np.unique(inv.astype(np.int64) * len(kf) + KID)
    n_kf = np.bincount(pair // len(kf), minlength=M)
    del keys, P, N_, Wt, C, KID, FOOT, inv, pair
    t2 = time.perf_counter()
    counts = {"occupied": int(M), "with_points_from_min_keyframes": int((n_kf >= cfg.min_keyframes).sum())}
    # multi-view consistency: keyframes whose (smoothed) depth at the voxel agrees with it support it; those whose
    # depth lies well beyond it see through it (free space)
    support = np.zeros(M, np.int32)
    through = np.zeros(M, np.int32)
    for j, i in enumerate(kf):
        K = Ks[i]
        T = dataset.world_from_cam[i]
        Xc = (mean - T[:3, 3]) @ T[:3, :3]
        zc = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K.fx * Xc[:, 0] / zc + K.cx)
            v = np.round(K.fy * Xc[:, 1] / zc + K.cy)
        inside = (zc > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        sel = np.flatnonzero(inside)
        d = smoothed[j][v[sel].astype(np.int64), u[sel].astype(np.int64)].astype(np.float64)
        has = d > 0
        sel, d = sel[has], d[has]
        z = zc[sel]
        tol = cfg.depth_tolerance * voxel + 3.0 * cfg.depth_noise * z * z
        support[sel] += np.abs(d - z) <= tol
        through[sel] += d > z + tol
    keep = support >= cfg.min_keyframes
    counts["consistent_in_min_keyframes"] = int(keep.sum())
    keep &= through <= cfg.free_space_ratio * support
    counts["after_free_space"] = int(keep.sum())
    kept = np.flatnonzero(keep)
    nb = _neighbour_counts(ukeys[kept])
    kept = kept[nb >= cfg.min_neighbours]
    counts["after_isolated"] = int(len(kept))
    if len(kept) > cfg.max_gaussians:  # over the budget: the best-supported voxels (most keyframes, then weight)
        order = np.lexsort((-wsum[kept], -support[kept]))
        kept = np.sort(kept[order[:cfg.max_gaussians]])
        counts["after_budget"] = int(len(kept))
    if len(kept) == 0:
        raise DatasetError(f"{dataset.name}: no voxel survived the outlier filters (seen by {cfg.min_keyframes}+ "
                           "keyframes, depth consistent across them); are the poses and the depth scale right?")
    t3 = time.perf_counter()
    mean, nsum, colour, fmin, mom = mean[kept], nsum[kept], colour[kept], fmin[kept], mom[kept]
    n = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-30)
    # a frame (t1, t2, n) per splat
    a = np.where((np.abs(n[:, 0]) < 0.9)[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1v = np.cross(n, a)
    t1v /= np.linalg.norm(t1v, axis=1, keepdims=True)
    t2v = np.cross(n, t1v)
    # the points' covariance in the plane (t1, t2): its axes and spread set the splat's, so that a voxel at a
    # silhouette, half filled, gets a splat over its filled half (no halo beyond the object's edge)
    C = np.zeros((len(mom), 3, 3))
    for k, (a_, b_) in enumerate(_PAIRS):
        C[:, a_, b_] = C[:, b_, a_] = mom[:, k]
    B = np.stack([t1v, t2v], axis=2)  # (M, 3, 2)
    C2 = np.einsum("mia,mij,mjb->mab", B, C, B)
    lam, E = np.linalg.eigh(C2)  # ascending
    axes = np.einsum("mia,mab->mib", B, E)  # (M, 3, 2) in-plane axes
    floor = np.maximum(cfg.footprint_factor * fmin.astype(np.float64), cfg.min_sigma * voxel)
    s_ab = np.minimum(np.maximum(cfg.sigma_factor * np.sqrt(np.maximum(lam, 0.0)), floor[:, None]), voxel)
    R = np.concatenate([axes, n[:, :, None]], axis=2)  # columns
    R[np.linalg.det(R) < 0, :, 0] *= -1
    from verf.maps.gaussians_from_mesh import _rotmat_to_quat

    quats = _rotmat_to_quat(R)
    scales = np.stack([s_ab[:, 0], s_ab[:, 1], cfg.thickness * s_ab.max(1)], 1)
    sh = ((np.clip(colour, 0, 1) - 0.5) / SH_C0)[:, None, :]
    splats = GaussianSplats(mean, quats, scales, np.full(len(mean), cfg.opacity), sh, name=f"{dataset.name}-rgbd")
    t4 = time.perf_counter()
    info = {"voxel_size": float(voxel), "keyframes": [int(i) for i in kf], "train_indices": [int(i) for i in idx],
            "median_depth": median_z, "voxels": counts,
            "seconds": {"keyframes": t1 - t0, "fuse": t2 - t1, "filter": t3 - t2, "splats": t4 - t3}}
    log(f"voxels: {counts}")
    return splats, info


def _fit_view_indices(train: np.ndarray, n: int) -> np.ndarray:
    if n <= 0 or len(train) == 0:
        return np.zeros(0, np.int64)
    if len(train) <= n:
        return train
    return train[np.unique(np.round(np.linspace(0, len(train) - 1, n)).astype(np.int64))]


def render_config(dataset: PosedImages, cfg: RGBDFusionConfig, median_depth: float) -> GaussianRenderConfig:
    """How the map is rendered while fitting: as :func:`verf.io.load_map` renders the written .ply (black
    background), on ``threads`` threads."""
    return GaussianRenderConfig(near=min(0.01, 1e-2 * median_depth), threads=cfg.threads)


def heldout_psnr(gmap: GaussianMap, dataset: PosedImages, views) -> dict[int, float]:
    out = {}
    for i in views:
        r = gmap.render(dataset.intrinsics[i], dataset.world_from_cam[i])
        mse = float(np.mean((r.astype(np.float64) - dataset.images[i]) ** 2))
        out[int(i)] = -10.0 * math.log10(max(mse, 1e-12))
    return out


CHECK_RESERVE = 12.0
"""With a total budget, the refinement leaves this many times the fused map's held-out PSNR time for the
held-out PSNR after it and the closing map-check (chosen on the room: held-out PSNR 2.3 s, the check 24 s, at
its 15 held-out views, on a busy machine)."""


def refine_fit_config(cfg: RGBDFusionConfig, minutes: float | None, steps: int | None, n_gaussians: int):
    """The :class:`~verf.maps.gaussian_fit.GaussianFitConfig` of the refinement: the fit's schedule made for a
    map that is already good. Half size (``refine_coarse_until``: then full size), no quarter size (a map with
    the detail already gains nothing there: 240 quarter-size steps on the room gave 17.76 dB held-out from 17.73);
    the means' rate ``refine_lr_means`` decaying to 1/100 of it; no densification, no pruning and no opacity reset
    (a reset would throw away the fused opacities, which a few minutes do not win back; the Gaussian count stays
    ``n_gaussians``, the fusion's budget); SH degree ``refine_sh_degree`` from the start; no checkpoints on
    the way (the caller writes the map)."""
    from verf.maps.gaussian_fit import GaussianFitConfig

    f = cfg.refine_coarse_until
    downscales, at = ((1,), ()) if f <= 0 else ((2,), ()) if f >= 1 else ((2, 1), (f,))
    return GaussianFitConfig(
        minutes=minutes, steps=steps, max_gaussians=max(1, n_gaussians), init_gaussians=1,
        max_side=cfg.refine_max_side, downscales=downscales, downscale_at=at, sh_degree=cfg.refine_sh_degree,
        sh_degree_at=(0.0,) * cfg.refine_sh_degree, lr_means=cfg.refine_lr_means,
        lr_means_final=cfg.refine_lr_means / 100.0, densify_from=1.0, densify_until=0.0, opacity_reset_at=(),
        threads=cfg.threads, backend="numba", checkpoint_every_s=1e9)


def refine_splats(dataset: PosedImages, splats: GaussianSplats, cfg: RGBDFusionConfig, train_indices,
                  work_dir: Path, minutes: float | None, steps: int | None, progress: bool = True
                  ) -> tuple[GaussianSplats, dict]:
    """``splats`` refined against the photos of ``train_indices`` (only those) by
    :func:`verf.maps.gaussian_fit.fit_gaussians` started from them, with :func:`refine_fit_config`; the fit's
    files live in ``work_dir`` (removed afterwards). Returns the refined splats and what the fit did."""
    import shutil

    from verf.maps import gaussian_fit
    from verf.maps.gaussians import load_ply

    idx = np.asarray(train_indices, np.int64)
    fc = refine_fit_config(cfg, minutes, steps, len(splats))
    work_dir.mkdir(parents=True, exist_ok=True)
    start = work_dir / "refine.ply"
    try:
        save_ply(splats, start)
        rep = gaussian_fit.fit_gaussians(dataset, fc, start, train_indices=idx, progress=progress, resume=True)
        fit_info = gaussian_fit.load_fit_info(start) or {}
        refined = load_ply(start)
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)
    info = {"ran": True, "minutes": minutes, "max_steps": steps, "steps": int(rep.steps), "seconds": float(rep.seconds),
            "init": rep.init, "train_indices": [int(i) for i in fit_info.get("train_indices", idx)],
            "n_gaussians": int(rep.n_gaussians), "train_psnr_last_steps": float(rep.train_psnr),
            "fit_config": json.loads(json.dumps(asdict(fc)))}
    return GaussianSplats(refined.means, refined.quats, refined.scales, refined.opacities, refined.sh,
                          name=splats.name), info


def fuse_rgbd(dataset: PosedImages, config: RGBDFusionConfig | None = None, out_path: str | Path = "map.ply",
              train_indices=None, dataset_path: str | Path | None = None, progress: bool = True,
              total_minutes: float | None = None) -> RGBDFusionReport:
    """Fuse ``dataset``'s depth (training frames only) into flat Gaussians, fit their colours to the training
    photos, write an INRIA 3DGS ``.ply`` at ``out_path`` (and ``OUT.fit.json``) and report the held-out PSNR.

    ``train_indices`` default to :meth:`PosedImages.train_indices` (index % 8 == 0 held out). With
    ``refine_minutes`` > 0 the fused map is then refined against the same training photos
    (:func:`refine_splats`) for at most ``refine_minutes``, and with ``total_minutes`` (the whole map-fit's
    budget, counted from this call) for at most what is left of it after the fusion less ``CHECK_RESERVE`` times
    the held-out PSNR's time (for the PSNR after it and a closing map-check). With
    ``dataset_path`` (the folder ``dataset`` was loaded from) it ends with
    :func:`verf.evaluation.map_check.check_map` and puts its result in the report.
    A dataset without depth is a :class:`~verf.errors.DatasetError` that says what to give instead.
    """
    import sys

    from verf.maps.gaussians_from_mesh import fit_colours, fit_view_dependent

    cfg = config or RGBDFusionConfig()
    out_path = Path(out_path)
    log = (lambda msg: print(f"rgbd-fusion: {msg}", file=sys.stderr)) if progress else None
    t0 = time.perf_counter()
    splats, info = fuse_splats(dataset, cfg, train_indices, log)
    seconds = dict(info["seconds"])
    rc = render_config(dataset, cfg, info["median_depth"])
    gm = GaussianMap(splats, rc)
    train = np.asarray(info["train_indices"], np.int64)
    fit_idx = _fit_view_indices(train, cfg.fit_views)
    colour_info: dict = {"views": [int(i) for i in fit_idx]}
    if len(fit_idx):
        # One camera per fit: the photos of the fit views, looked up by pose.
        from verf.datasets.base import resize_image

        poses = dataset.world_from_cam[fit_idx]
        K = dataset.intrinsics[int(fit_idx[0])]
        if any(dataset.intrinsics[int(i)] != K for i in fit_idx):
            raise InvalidInputError("fuse_rgbd's colour fit needs one camera for all frames")
        if cfg.fit_scale != 1.0:
            K = K.scaled(max(8, round(K.width * cfg.fit_scale)), max(8, round(K.height * cfg.fit_scale)))
        photos = [resize_image(dataset.images[int(i)], K.width, K.height) for i in fit_idx]

        def target(T):
            j = int(np.argmin(np.abs(poses - np.asarray(T)[None]).reshape(len(poses), -1).sum(1)))
            return photos[j]

        t = time.perf_counter()
        fitted, fi = fit_colours(gm, poses, target, K, cfg.fit_iterations, cfg.fit_damp, log=log)
        gm = GaussianMap(fitted, rc)
        seconds["colour_fit"] = time.perf_counter() - t
        colour_info.update({k: v for k, v in fi.items()})
        if cfg.sh_degree >= 1 and cfg.view_dependent_passes > 0:
            t = time.perf_counter()
            fitted, vi = fit_view_dependent(gm, poses, target, K, cfg.view_dependent_passes, cfg.fit_damp, log=log)
            gm = GaussianMap(fitted, rc)
            seconds["view_dependent"] = time.perf_counter() - t
            colour_info["view_dependent"] = vi
    held = [i for i in dataset.held_out_indices() if int(i) not in set(int(j) for j in train)]
    t = time.perf_counter()
    per_view = heldout_psnr(GaussianMap(gm.splats, GaussianRenderConfig(threads=cfg.threads)), dataset, held)
    seconds["heldout_psnr"] = time.perf_counter() - t
    psnr_fused = float(np.mean(list(per_view.values()))) if per_view else float("nan")
    refine: dict = {"ran": False, "heldout_psnr_before": psnr_fused}

    def write(splats_now, refine_now: dict, psnr_now: float, record_only: bool = False) -> None:
        """The map (unless record_only) and its record at out_path, each replaced atomically."""
        out_path.parent.mkdir(parents=True, exist_ok=True)
        if not record_only:
            tmp = out_path.with_name(out_path.name + ".tmp")
            save_ply(splats_now, tmp)
            tmp.replace(out_path)
        record = {"representation": "rgbd-fusion", "dataset": dataset.name, "units": dataset.units,
                  "n_gaussians": len(splats_now), "voxel_size": info["voxel_size"], "keyframes": info["keyframes"],
                  "train_indices": info["train_indices"], "seconds": seconds, "voxels": info["voxels"],
                  "heldout_psnr": psnr_now, "refine": refine_now, "config": json.loads(json.dumps(asdict(cfg)))}
        rec = out_path.with_name(out_path.name + ".fit.json")
        rec.with_name(rec.name + ".tmp").write_text(json.dumps(record, indent=1))
        rec.with_name(rec.name + ".tmp").replace(rec)

    minutes = cfg.refine_minutes
    if total_minutes is not None:
        left = 60.0 * total_minutes - (time.perf_counter() - t0) - CHECK_RESERVE * seconds["heldout_psnr"]
        minutes = min(minutes, max(0.0, left / 60.0))
    if cfg.refine_minutes <= 0 or cfg.refine_steps == 0:
        refine["why_not"] = "off (refine_minutes 0)" if cfg.refine_minutes <= 0 else "off (refine_steps 0)"
    elif minutes < 0.05:
        refine["why_not"] = f"no time left within total_minutes {total_minutes}"
    else:
        if log:
            log(f"refining the fused map against the {len(train)} training photos for at most {minutes:.2f} min"
                + (f" / {cfg.refine_steps} steps" if cfg.refine_steps else "")
                + f" (held-out PSNR before: {psnr_fused:.2f} dB)")
        # the fused map first, so that an interrupt during the refinement leaves it (minutes of work), not nothing
        write(gm.splats, {**refine, "why_not": "interrupted: the fused map, not refined"}, psnr_fused)
        t = time.perf_counter()
        refined, ri = refine_splats(dataset, gm.splats, cfg, train, out_path.with_name(out_path.name + ".refine"),
                                    minutes, cfg.refine_steps, progress)
        gm = GaussianMap(refined, rc)
        seconds["refine"] = time.perf_counter() - t
        refine.update(ri)
        t = time.perf_counter()
        per_view = heldout_psnr(GaussianMap(gm.splats, GaussianRenderConfig(threads=cfg.threads)), dataset, held)
        seconds["heldout_psnr_after_refine"] = time.perf_counter() - t
        refine["heldout_psnr_after"] = float(np.mean(list(per_view.values()))) if per_view else float("nan")
    psnr = float(np.mean(list(per_view.values()))) if per_view else float("nan")
    t = time.perf_counter()
    write(gm.splats, refine, psnr)
    seconds["write"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t0
    write(gm.splats, refine, psnr, record_only=True)  # the record again, with the times complete
    report = RGBDFusionReport(
        path=out_path, n_gaussians=len(gm.splats), voxel_size=info["voxel_size"], keyframes=info["keyframes"],
        train_indices=info["train_indices"], seconds=seconds, voxels=info["voxels"], colour_fit=colour_info,
        heldout_psnr=psnr, heldout_psnr_per_view=per_view, refine=refine)
    if log:
        log(f"{report.n_gaussians:,} Gaussians (voxel {report.voxel_size:.4g}) in {seconds['total']:.1f} s; "
            f"held-out PSNR {report.heldout_psnr:.2f} dB over {len(per_view)} frames")
        if refine["ran"]:
            log(f"refinement: {refine['steps']} steps in {refine['seconds']:.0f} s (budget {refine['minutes']:.2f} "
                f"min) on the {len(refine['train_indices'])} training frames; held-out PSNR "
                f"{refine['heldout_psnr_before']:.2f} -> {refine['heldout_psnr_after']:.2f} dB")
        else:
            log(f"refinement: not run, {refine['why_not']}")
    if dataset_path is not None:
        from verf.evaluation.map_check import check_map

        t = time.perf_counter()
        report.map_check = check_map(out_path, dataset_path)
        seconds["map_check"] = time.perf_counter() - t
    return report
