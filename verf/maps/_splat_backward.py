"""Gradients of the CPU Gaussian-splat render (the backward pass of :mod:`verf.maps._splat_kernel`).

The image is the kernel's: the same projection (EWA with the clamped pinhole Jacobian,
the 0.3 px dilation, 3-sigma boxes, SH colour ``+ 0.5`` clamped at 0), the same 16x16
tiles in depth order and the same front-to-back compositing (alpha below 1/255 and
outside 3 sigma skipped, clamped at 0.99, a pixel stops before the Gaussian that would
take its transmittance below 1e-4).

How the gradient is taken (the reference way, INRIA's ``diff-gaussian-rasterization``):

1. ``rasterise_forward`` (numba, parallel over tiles) composites like ``_tile`` and stores
   per pixel the final transmittance and the index (into the tile's list) of the last
   Gaussian that contributed.
2. ``rasterise_backward`` (numba, parallel over tiles) walks each tile's list back to
   front from the last contributor, replaying the forward's skip rules, divides the
   transmittance back out (``T_k = T_{k+1} / (1 - alpha_k)``) and keeps the colour behind
   (``R``), so that ``dC/dalpha_k = c_k T_k - R / (1 - alpha_k)``. It gives dL/d(2-D mean,
   conic, colour, opacity) per Gaussian. The tiles are dealt round-robin to ``chunks``
   workers, each with its own gradient buffer, summed at the end (deterministic: the
   same gradients for any thread count with the same ``chunks``).
3. The projection (means, log-scales, quaternions, opacity logits, SH -> 2-D mean, conic,
   colour, opacity) is written in torch (float64) and differentiated by autograd; the
   numba ``preprocess`` decides culling, boxes and depth order (piecewise constant).

:func:`render` is the differentiable render: torch leaf tensors in, an (H, W, 3) image
tensor out, ``loss.backward()`` fills their ``.grad``. Gradients where a clamp is active
(alpha at 0.99, colour below 0, the Jacobian's field-of-view clamp) are those of the
clamped function, i.e. zero through the clamped branch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit, prange

from verf.maps import _splat_kernel as kern
from verf.maps._splat_kernel import ALPHA_MAX, ALPHA_MIN, SIGMA_EXTENT, T_MIN, TILE

N_GRAD = 9
"""Per-Gaussian gradient slots: u, v, conic a, b, c, r, g, b, opacity."""


# --------------------------------------------------------------------------- forward with what the backward needs


@njit(cache=True)
def _tile_forward(t, ntx, offsets, ids, xy, conic, opacities, rgb, box, width, height, background,
                  out_rgb, out_T, out_last):
    ty, tx = t // ntx, t % ntx
    x0, y0 = tx * TILE, ty * TILE
    x1, y1 = min(x0 + TILE, width) - 1, min(y0 + TILE, height) - 1
    tw = x1 - x0 + 1
    npix = tw * (y1 - y0 + 1)
    T = np.ones(TILE * TILE)
    acc = np.zeros((TILE * TILE, 3))
    last = np.full(TILE * TILE, -1, np.int64)
    done = np.zeros(TILE * TILE, np.bool_)
    n_done = 0
    for j in range(offsets[t], offsets[t + 1]):
        g = ids[j]
        gx0, gy0 = max(box[g, 0], x0), max(box[g, 1], y0)
        gx1, gy1 = min(box[g, 2], x1), min(box[g, 3], y1)
        u, v = xy[g, 0], xy[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = opacities[g]
        if op < ALPHA_MIN:
            continue
        p_min = max(-0.5 * SIGMA_EXTENT * SIGMA_EXTENT, math.log(ALPHA_MIN / op))
        m = -2.0 * p_min
        for py in range(gy0, gy1 + 1):
            dy = v - py
            disc = (cb * dy) ** 2 - ca * (cc * dy * dy - m)
            if disc < 0.0:
                continue
            sq = math.sqrt(disc)
            lo = u - (-cb * dy + sq) / ca
            hi = u - (-cb * dy - sq) / ca
            rx0 = max(gx0, int(math.ceil(lo - 1e-6)))
            rx1 = min(gx1, int(math.floor(hi + 1e-6)))
            for px in range(rx0, rx1 + 1):
                i = (py - y0) * tw + (px - x0)
                if done[i]:
                    continue
                dx = u - px
                power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                if power > 0.0 or power < p_min:
                    continue
                alpha = op * math.exp(power)
                if alpha > ALPHA_MAX:
                    alpha = ALPHA_MAX
                if alpha < ALPHA_MIN:
                    continue
                Ti = T[i]
                test_T = Ti * (1.0 - alpha)
                if test_T < T_MIN:
                    done[i] = True
                    n_done += 1
                    continue
                w = alpha * Ti
                acc[i, 0] += w * rgb[g, 0]
                acc[i, 1] += w * rgb[g, 1]
                acc[i, 2] += w * rgb[g, 2]
                T[i] = test_T
                last[i] = j
        if n_done == npix:
            break
    for py in range(y0, y1 + 1):
        for px in range(x0, x1 + 1):
            i = (py - y0) * tw + (px - x0)
            Ti = T[i]
            out_rgb[py, px, 0] = acc[i, 0] + Ti * background[0]
            out_rgb[py, px, 1] = acc[i, 1] + Ti * background[1]
            out_rgb[py, px, 2] = acc[i, 2] + Ti * background[2]
            out_T[py, px] = Ti
            out_last[py, px] = last[i]


@njit(cache=True, parallel=True)
def rasterise_forward(offsets, ids, xy, conic, opacities, rgb, box, width, height, background, stride,
                      out_rgb, out_T, out_last):
    """``_splat_kernel.rasterise``'s colour, plus per pixel the final transmittance and the last contributor.

    out_rgb (H, W, 3), out_T (H, W) float64, out_last (H, W) int64: index into ``ids`` of the last
    Gaussian composited at the pixel, -1 if none.
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    n = ntx * nty
    per = (n + stride - 1) // stride
    for k in prange(stride * per):
        t = (k % stride) * per + k // stride
        if t < n:
            _tile_forward(t, ntx, offsets, ids, xy, conic, opacities, rgb, box, width, height, background,
                          out_rgb, out_T, out_last)


# --------------------------------------------------------------------------- backward


@njit(cache=True)
def _tile_backward(t, ntx, offsets, ids, xy, conic, opacities, rgb, box, width, height, background,
                   final_T, last, grad_img, out):
    """Add tile t's share of dL/d(u, v, conic, rgb, opacity) into out (N, 9)."""
    ty, tx = t // ntx, t % ntx
    x0, y0 = tx * TILE, ty * TILE
    x1, y1 = min(x0 + TILE, width) - 1, min(y0 + TILE, height) - 1
    tw = x1 - x0 + 1
    T = np.empty(TILE * TILE)
    R = np.empty((TILE * TILE, 3))  # colour composited behind (later Gaussians and the background)
    G = np.empty((TILE * TILE, 3))  # dL/dC of the pixel
    lst = np.empty(TILE * TILE, np.int64)
    jmax = -1
    for py in range(y0, y1 + 1):
        for px in range(x0, x1 + 1):
            i = (py - y0) * tw + (px - x0)
            Ti = final_T[py, px]
            T[i] = Ti
            for c in range(3):
                R[i, c] = Ti * background[c]
                G[i, c] = grad_img[py, px, c]
            lst[i] = last[py, px]
            if lst[i] > jmax:
                jmax = lst[i]
    for j in range(jmax, offsets[t] - 1, -1):
        g = ids[j]
        gx0, gy0 = max(box[g, 0], x0), max(box[g, 1], y0)
        gx1, gy1 = min(box[g, 2], x1), min(box[g, 3], y1)
        u, v = xy[g, 0], xy[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = opacities[g]
        if op < ALPHA_MIN:
            continue
        cr, cg, cbl = rgb[g, 0], rgb[g, 1], rgb[g, 2]
        p_min = max(-0.5 * SIGMA_EXTENT * SIGMA_EXTENT, math.log(ALPHA_MIN / op))
        m = -2.0 * p_min
        du = 0.0
        dv = 0.0
        dca = 0.0
        dcb = 0.0
        dcc = 0.0
        dr = 0.0
        dg = 0.0
        db = 0.0
        dop = 0.0
        for py in range(gy0, gy1 + 1):
            dy = v - py
            disc = (cb * dy) ** 2 - ca * (cc * dy * dy - m)
            if disc < 0.0:
                continue
            sq = math.sqrt(disc)
            lo = u - (-cb * dy + sq) / ca
            hi = u - (-cb * dy - sq) / ca
            rx0 = max(gx0, int(math.ceil(lo - 1e-6)))
            rx1 = min(gx1, int(math.floor(hi + 1e-6)))
            for px in range(rx0, rx1 + 1):
                i = (py - y0) * tw + (px - x0)
                if j > lst[i]:
                    continue
                dx = u - px
                power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                if power > 0.0 or power < p_min:
                    continue
                gauss = math.exp(power)
                alpha = op * gauss
                clamped = alpha > ALPHA_MAX
                if clamped:
                    alpha = ALPHA_MAX
                if alpha < ALPHA_MIN:
                    continue
                # This pair was composited in the forward (j <= last contributor, same tests).
                one_m = 1.0 - alpha
                Tk = T[i] / one_m
                w = alpha * Tk
                g0, g1, g2 = G[i, 0], G[i, 1], G[i, 2]
                dr += w * g0
                dg += w * g1
                db += w * g2
                dalpha = (g0 * (cr * Tk - R[i, 0] / one_m) + g1 * (cg * Tk - R[i, 1] / one_m)
                          + g2 * (cbl * Tk - R[i, 2] / one_m))
                R[i, 0] += w * cr
                R[i, 1] += w * cg
                R[i, 2] += w * cbl
                T[i] = Tk
                if clamped:
                    continue
                dop += gauss * dalpha
                dpow = alpha * dalpha
                # power = -0.5 (a dx^2 + c dy^2) - b dx dy, dx = u - px, dy = v - py
                du += dpow * (-(ca * dx + cb * dy))
                dv += dpow * (-(cc * dy + cb * dx))
                dca += dpow * (-0.5 * dx * dx)
                dcb += dpow * (-dx * dy)
                dcc += dpow * (-0.5 * dy * dy)
        out[g, 0] += du
        out[g, 1] += dv
        out[g, 2] += dca
        out[g, 3] += dcb
        out[g, 4] += dcc
        out[g, 5] += dr
        out[g, 6] += dg
        out[g, 7] += db
        out[g, 8] += dop


@njit(cache=True, parallel=True)
def rasterise_backward(offsets, ids, xy, conic, opacities, rgb, box, width, height, background, final_T, last,
                       grad_img, chunks):
    """dL/d(u, v, conic a, b, c, r, g, b, opacity) (N, 9) from dL/dimage (H, W, 3).

    Tile t goes to worker t % chunks; each worker has its own (N, 9) buffer; the buffers are summed.
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    n = ntx * nty
    ng = xy.shape[0]
    buf = np.zeros((chunks, ng, N_GRAD))
    for c in prange(chunks):
        for t in range(c, n, chunks):
            _tile_backward(t, ntx, offsets, ids, xy, conic, opacities, rgb, box, width, height, background,
                           final_T, last, grad_img, buf[c])
    out = np.zeros((ng, N_GRAD))
    for c in range(chunks):
        out += buf[c]
    return out


# --------------------------------------------------------------------------- torch: the projection and the Function


@dataclass
class Camera:
    """A pinhole camera for :func:`render`: OpenCV pixel centres, ``cam_from_world`` 4x4."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    cam_from_world: np.ndarray

    @classmethod
    def from_intrinsics(cls, K, world_from_cam: np.ndarray) -> "Camera":
        from verf.poses import invert

        return cls(float(K.fx), float(K.fy), float(K.cx), float(K.cy), int(K.width), int(K.height),
                   np.ascontiguousarray(invert(np.asarray(world_from_cam, np.float64)), dtype=np.float64))


SH_C0, SH_C1, SH_C2, SH_C3 = kern.SH_C0, kern.SH_C1, kern.SH_C2, kern.SH_C3


def sh_to_rgb(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """INRIA's ``computeColorFromSH`` (``+ 0.5``, clamped at 0) for unit dirs (N, 3) and sh (N, >= (d+1)^2, 3)."""
    r = SH_C0 * sh[:, 0]
    if degree > 0:
        x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
        r = r - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
        if degree > 1:
            xx, yy, zz = x * x, y * y, z * z
            xy, yz, xz = x * y, y * z, x * z
            r = (r + SH_C2[0] * xy * sh[:, 4] + SH_C2[1] * yz * sh[:, 5] + SH_C2[2] * (2.0 * zz - xx - yy) * sh[:, 6]
                 + SH_C2[3] * xz * sh[:, 7] + SH_C2[4] * (xx - yy) * sh[:, 8])
            if degree > 2:
                r = (r + SH_C3[0] * y * (3.0 * xx - yy) * sh[:, 9] + SH_C3[1] * xy * z * sh[:, 10]
                     + SH_C3[2] * y * (4.0 * zz - xx - yy) * sh[:, 11]
                     + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[:, 12]
                     + SH_C3[4] * x * (4.0 * zz - xx - yy) * sh[:, 13] + SH_C3[5] * z * (xx - yy) * sh[:, 14]
                     + SH_C3[6] * x * (xx - 3.0 * yy) * sh[:, 15])
    return torch.clamp_min(r + 0.5, 0.0)


def project(means, quats, log_scales, sh, degree: int, cam: Camera, eps2d: float = 0.3):
    """2-D means (N, 2), conics (N, 3) and colours (N, 3) in torch, as ``_splat_kernel.preprocess`` computes them."""
    Rcw = torch.as_tensor(cam.cam_from_world[:3, :3], dtype=means.dtype)
    tcw = torch.as_tensor(cam.cam_from_world[:3, 3], dtype=means.dtype)
    p = means @ Rcw.T + tcw
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    q = quats / torch.linalg.norm(quats, dim=1, keepdim=True)
    w, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    rot = torch.stack([
        1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy),
        2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx),
        2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy),
    ], dim=1).reshape(-1, 3, 3)
    M = rot * torch.exp(log_scales)[:, None, :]
    A = torch.matmul(Rcw, M)  # (N, 3, 3)
    tan_x, tan_y = 0.5 * cam.width / cam.fx, 0.5 * cam.height / cam.fy
    lim_xp = (cam.width - 0.5 - cam.cx) / cam.fx + 0.3 * tan_x
    lim_xn = (cam.cx + 0.5) / cam.fx + 0.3 * tan_x
    lim_yp = (cam.height - 0.5 - cam.cy) / cam.fy + 0.3 * tan_y
    lim_yn = (cam.cy + 0.5) / cam.fy + 0.3 * tan_y
    txz = torch.clamp(x / z, -lim_xn, lim_xp)
    tyz = torch.clamp(y / z, -lim_yn, lim_yp)
    j00, j02 = cam.fx / z, -cam.fx * txz / z
    j11, j12 = cam.fy / z, -cam.fy * tyz / z
    b0 = j00[:, None] * A[:, 0] + j02[:, None] * A[:, 2]
    b1 = j11[:, None] * A[:, 1] + j12[:, None] * A[:, 2]
    c00 = (b0 * b0).sum(1) + eps2d
    c01 = (b0 * b1).sum(1)
    c11 = (b1 * b1).sum(1) + eps2d
    det = c00 * c11 - c01 * c01
    conic = torch.stack([c11 / det, -c01 / det, c00 / det], dim=1)
    xy = torch.stack([cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy], dim=1)
    centre = torch.as_tensor(-cam.cam_from_world[:3, :3].T @ cam.cam_from_world[:3, 3], dtype=means.dtype)
    d = means - centre
    d = d / torch.linalg.norm(d, dim=1, keepdim=True).clamp_min(1e-30)
    rgb = sh_to_rgb(sh, d, degree)
    return xy, conic, rgb


class _Rasterise(torch.autograd.Function):
    """(xy, conic, rgb, opacity) of the visible Gaussians -> image, with the numba forward and backward."""

    @staticmethod
    def forward(ctx, xy, conic, rgb, opac, plan):
        a = [np.ascontiguousarray(t.detach().numpy(), dtype=np.float64) for t in (xy, conic, rgb, opac)]
        H, W = plan["height"], plan["width"]
        img = np.empty((H, W, 3))
        fT = np.empty((H, W))
        last = np.empty((H, W), np.int64)
        rasterise_forward(plan["offsets"], plan["ids"], a[0], a[1], a[3], a[2], plan["box"], W, H, plan["background"],
                          16, img, fT, last)
        ctx.plan, ctx.arrays, ctx.fT, ctx.last = plan, a, fT, last
        ctx.dtype = xy.dtype
        plan["final_T"] = fT
        return torch.from_numpy(img).to(xy.dtype)

    @staticmethod
    def backward(ctx, grad_img):
        plan, a = ctx.plan, ctx.arrays
        g = np.ascontiguousarray(grad_img.detach().numpy(), dtype=np.float64)
        out = rasterise_backward(plan["offsets"], plan["ids"], a[0], a[1], a[3], a[2], plan["box"], plan["width"],
                                 plan["height"], plan["background"], ctx.fT, ctx.last, g, plan["chunks"])
        out = torch.from_numpy(out).to(ctx.dtype)
        return out[:, 0:2], out[:, 2:5], out[:, 5:8], out[:, 8], None


@dataclass
class RenderOut:
    """A differentiable render: ``image`` (H, W, 3) tensor; ``xy`` the visible Gaussians' 2-D means (a non-leaf
    tensor that keeps its .grad, for densification); ``visible`` their indices; ``alpha`` 1 - final T (numpy)."""

    image: torch.Tensor
    xy: torch.Tensor | None
    visible: np.ndarray
    alpha: np.ndarray
    radii: np.ndarray
    """(n_visible,) max 3-sigma radius in pixels of the visible Gaussians."""


def render(means, quats, log_scales, opacity_logits, sh, degree: int, cam: Camera, background=(0.0, 0.0, 0.0),
           near: float = 0.01, far: float = 1e10, eps2d: float = 0.3, chunks: int = 2,
           keep_xy_grad: bool = False) -> RenderOut:
    """Render torch tensors (means (N, 3), quats (N, 4) wxyz any norm, log-scales (N, 3), opacity logits (N,),
    sh (N, K, 3) with K >= (degree + 1)^2) through the numba rasteriser; the image is differentiable in all of them."""
    bg = np.ascontiguousarray(background, dtype=np.float64)
    W, H = int(cam.width), int(cam.height)
    n = means.shape[0]
    with torch.no_grad():
        m_np = means.detach().numpy().astype(np.float64, copy=False)
        q_np = quats.detach().numpy().astype(np.float64, copy=False)
        s_np = np.exp(log_scales.detach().numpy().astype(np.float64, copy=False))
        o_np = torch.sigmoid(opacity_logits.detach()).numpy().astype(np.float64, copy=False)
        k = (degree + 1) ** 2
        sh_np = np.ascontiguousarray(sh.detach()[:, :k].numpy(), dtype=np.float64)
    xy0, depth, conic0, rgb0 = np.empty((n, 2)), np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    box, n_tiles = np.empty((n, 4), np.int64), np.empty(n, np.int64)
    kern.preprocess(np.ascontiguousarray(m_np), np.ascontiguousarray(q_np), np.ascontiguousarray(s_np),
                    np.ascontiguousarray(o_np), sh_np, degree, np.ascontiguousarray(cam.cam_from_world, np.float64),
                    cam.fx, cam.fy, cam.cx, cam.cy, W, H, float(near), float(far), float(eps2d),
                    xy0, depth, conic0, rgb0, box, n_tiles)
    vis = np.flatnonzero(n_tiles)
    if vis.size == 0:
        img = torch.zeros((H, W, 3), dtype=means.dtype) + torch.as_tensor(bg, dtype=means.dtype)
        # keep the graph connected so backward() works
        img = img + 0.0 * (means.sum() + quats.sum() + log_scales.sum() + opacity_logits.sum() + sh.sum())
        return RenderOut(img, None, vis, np.zeros((H, W)), np.zeros(0))
    order = np.argsort(depth[vis], kind="stable").astype(np.int64)
    bsub = np.ascontiguousarray(box[vis])
    offsets, ids = kern.bin_tiles(order, bsub, n_tiles[vis], W, H)
    vt = torch.from_numpy(vis)
    xy, conic, rgb = project(means[vt], quats[vt], log_scales[vt], sh[vt, :k], degree, cam, eps2d)
    if keep_xy_grad and xy.requires_grad:
        xy.retain_grad()
    opac = torch.sigmoid(opacity_logits[vt])
    plan = dict(offsets=offsets, ids=ids, box=bsub, width=W, height=H, background=bg, chunks=int(chunks))
    img = _Rasterise.apply(xy, conic, rgb, opac, plan)
    ca, cb, cc = conic0[vis, 0], conic0[vis, 1], conic0[vis, 2]
    detc = np.maximum(ca * cc - cb * cb, 1e-30)
    radii = 3.0 * np.sqrt(np.maximum(cc, ca) / detc)  # 3 sigma along the larger axis of the covariance diagonal
    return RenderOut(img, xy, vis, 1.0 - plan["final_T"], radii)
