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
3. ``project_backward`` (numba, parallel over Gaussians) is the chain rule of
   ``preprocess``: 2-D mean, conic, colour and opacity back to the means, quaternions,
   log-scales, opacity logits and SH coefficients (culling, boxes and the depth order are
   piecewise constant and carry no gradient).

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


# --------------------------------------------------------------------------- the projection's backward


@njit(cache=True, parallel=True)
def project_backward(means, quats, scales, opacities, sh, degree, cam_from_world, fx, fy, cx, cy, width, height,
                     eps2d, n_tiles, g2d, out_means, out_quats, out_log_scales, out_logits, out_sh):
    """Chain rule of ``_splat_kernel.preprocess``: dL/d(u, v, conic, rgb, opacity) (N, 9) -> dL/d(means, quats
    (as given, any norm), log-scales, opacity logits, sh). Gaussians with n_tiles == 0 get zeros."""
    n = means.shape[0]
    R00, R01, R02, t0 = cam_from_world[0, 0], cam_from_world[0, 1], cam_from_world[0, 2], cam_from_world[0, 3]
    R10, R11, R12, t1 = cam_from_world[1, 0], cam_from_world[1, 1], cam_from_world[1, 2], cam_from_world[1, 3]
    R20, R21, R22, t2 = cam_from_world[2, 0], cam_from_world[2, 1], cam_from_world[2, 2], cam_from_world[2, 3]
    ccx = -(R00 * t0 + R10 * t1 + R20 * t2)
    ccy = -(R01 * t0 + R11 * t1 + R21 * t2)
    ccz = -(R02 * t0 + R12 * t1 + R22 * t2)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_xp = (width - 0.5 - cx) / fx + 0.3 * tan_x
    lim_xn = (cx + 0.5) / fx + 0.3 * tan_x
    lim_yp = (height - 0.5 - cy) / fy + 0.3 * tan_y
    lim_yn = (cy + 0.5) / fy + 0.3 * tan_y
    K = sh.shape[1]
    for g in prange(n):
        for c in range(3):
            out_means[g, c] = 0.0
            out_log_scales[g, c] = 0.0
        for c in range(4):
            out_quats[g, c] = 0.0
        out_logits[g] = 0.0
        for k in range(K):
            for c in range(3):
                out_sh[g, k, c] = 0.0
        if n_tiles[g] == 0:
            continue
        gu, gv = g2d[g, 0], g2d[g, 1]
        ga, gb, gc = g2d[g, 2], g2d[g, 3], g2d[g, 4]
        mx, my, mz = means[g, 0], means[g, 1], means[g, 2]
        x = R00 * mx + R01 * my + R02 * mz + t0
        y = R10 * mx + R11 * my + R12 * mz + t1
        z = R20 * mx + R21 * my + R22 * mz + t2
        qw0, qx0, qy0, qz0 = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
        qn = math.sqrt(qw0 * qw0 + qx0 * qx0 + qy0 * qy0 + qz0 * qz0)
        qw, qx, qy, qz = qw0 / qn, qx0 / qn, qy0 / qn, qz0 / qn
        s = (scales[g, 0], scales[g, 1], scales[g, 2])
        Rq = np.empty((3, 3))
        Rq[0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
        Rq[0, 1] = 2.0 * (qx * qy - qw * qz)
        Rq[0, 2] = 2.0 * (qx * qz + qw * qy)
        Rq[1, 0] = 2.0 * (qx * qy + qw * qz)
        Rq[1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
        Rq[1, 2] = 2.0 * (qy * qz - qw * qx)
        Rq[2, 0] = 2.0 * (qx * qz - qw * qy)
        Rq[2, 1] = 2.0 * (qy * qz + qw * qx)
        Rq[2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
        Rc = np.empty((3, 3))
        Rc[0, 0], Rc[0, 1], Rc[0, 2] = R00, R01, R02
        Rc[1, 0], Rc[1, 1], Rc[1, 2] = R10, R11, R12
        Rc[2, 0], Rc[2, 1], Rc[2, 2] = R20, R21, R22
        # A = Rc Rq S
        A = np.empty((3, 3))
        for i in range(3):
            for k in range(3):
                A[i, k] = (Rc[i, 0] * Rq[0, k] + Rc[i, 1] * Rq[1, k] + Rc[i, 2] * Rq[2, k]) * s[k]
        rxz, ryz = x / z, y / z
        txz = min(max(rxz, -lim_xn), lim_xp)
        tyz = min(max(ryz, -lim_yn), lim_yp)
        free_x = 1.0 if (rxz > -lim_xn and rxz < lim_xp) else 0.0
        free_y = 1.0 if (ryz > -lim_yn and ryz < lim_yp) else 0.0
        j00, j02 = fx / z, -fx * txz / z
        j11, j12 = fy / z, -fy * tyz / z
        B0 = np.empty(3)
        B1 = np.empty(3)
        for k in range(3):
            B0[k] = j00 * A[0, k] + j02 * A[2, k]
            B1[k] = j11 * A[1, k] + j12 * A[2, k]
        c00 = B0[0] * B0[0] + B0[1] * B0[1] + B0[2] * B0[2] + eps2d
        c01 = B0[0] * B1[0] + B0[1] * B1[1] + B0[2] * B1[2]
        c11 = B1[0] * B1[0] + B1[1] * B1[1] + B1[2] * B1[2] + eps2d
        det = c00 * c11 - c01 * c01
        id2 = 1.0 / (det * det)
        # conic (a, b, c) = (c11, -c01, c00) / det
        g00 = (-ga * c11 * c11 + gb * c01 * c11 + gc * (det - c00 * c11)) * id2
        g11 = (ga * (det - c11 * c00) + gb * c01 * c00 - gc * c00 * c00) * id2
        g01 = (2.0 * ga * c11 * c01 + gb * (-det - 2.0 * c01 * c01) + 2.0 * gc * c00 * c01) * id2
        gB0 = np.empty(3)
        gB1 = np.empty(3)
        for k in range(3):
            gB0[k] = 2.0 * g00 * B0[k] + g01 * B1[k]
            gB1[k] = 2.0 * g11 * B1[k] + g01 * B0[k]
        gj00 = gB0[0] * A[0, 0] + gB0[1] * A[0, 1] + gB0[2] * A[0, 2]
        gj02 = gB0[0] * A[2, 0] + gB0[1] * A[2, 1] + gB0[2] * A[2, 2]
        gj11 = gB1[0] * A[1, 0] + gB1[1] * A[1, 1] + gB1[2] * A[1, 2]
        gj12 = gB1[0] * A[2, 0] + gB1[1] * A[2, 1] + gB1[2] * A[2, 2]
        # dL/dA, then dL/dM = Rc^T dL/dA, M = Rq S
        gA = np.empty((3, 3))
        for k in range(3):
            gA[0, k] = j00 * gB0[k]
            gA[1, k] = j11 * gB1[k]
            gA[2, k] = j02 * gB0[k] + j12 * gB1[k]
        gR = np.empty((3, 3))
        for i in range(3):
            for k in range(3):
                gm = Rc[0, i] * gA[0, k] + Rc[1, i] * gA[1, k] + Rc[2, i] * gA[2, k]
                gR[i, k] = gm * s[k]
                out_log_scales[g, k] += gm * Rq[i, k] * s[k]
        # Rq(qn) -> qn -> q
        gw = 2.0 * (-qz * gR[0, 1] + qy * gR[0, 2] + qz * gR[1, 0] - qx * gR[1, 2] - qy * gR[2, 0] + qx * gR[2, 1])
        gx = 2.0 * (qy * gR[0, 1] + qz * gR[0, 2] + qy * gR[1, 0] - 2.0 * qx * gR[1, 1] - qw * gR[1, 2]
                    + qz * gR[2, 0] + qw * gR[2, 1] - 2.0 * qx * gR[2, 2])
        gy = 2.0 * (-2.0 * qy * gR[0, 0] + qx * gR[0, 1] + qw * gR[0, 2] + qx * gR[1, 0] + qz * gR[1, 2]
                    - qw * gR[2, 0] + qz * gR[2, 1] - 2.0 * qy * gR[2, 2])
        gz = 2.0 * (-2.0 * qz * gR[0, 0] - qw * gR[0, 1] + qx * gR[0, 2] + qw * gR[1, 0] - 2.0 * qz * gR[1, 1]
                    + qy * gR[1, 2] + qx * gR[2, 0] + qy * gR[2, 1])
        dot = qw * gw + qx * gx + qy * gy + qz * gz
        out_quats[g, 0] = (gw - qw * dot) / qn
        out_quats[g, 1] = (gx - qx * dot) / qn
        out_quats[g, 2] = (gy - qy * dot) / qn
        out_quats[g, 3] = (gz - qz * dot) / qn
        # camera-frame mean: u, v and the Jacobian
        iz = 1.0 / z
        gpx = gu * fx * iz
        gpy = gv * fy * iz
        gpz = -gu * fx * x * iz * iz - gv * fy * y * iz * iz
        gpz += -gj00 * fx * iz * iz - gj11 * fy * iz * iz
        # j02 = -fx txz / z
        gpz += gj02 * fx * txz * iz * iz
        gtx = -gj02 * fx * iz * free_x
        gpx += gtx * iz
        gpz += -gtx * x * iz * iz
        gpz += gj12 * fy * tyz * iz * iz
        gty = -gj12 * fy * iz * free_y
        gpy += gty * iz
        gpz += -gty * y * iz * iz
        gmx = R00 * gpx + R10 * gpy + R20 * gpz
        gmy = R01 * gpx + R11 * gpy + R21 * gpz
        gmz = R02 * gpx + R12 * gpy + R22 * gpz
        # colour: SH of the unit direction, + 0.5, clamped at 0
        dx, dy, dz = mx - ccx, my - ccy, mz - ccz
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 0.0:
            dx, dy, dz = dx / dn, dy / dn, dz / dn
        gdx, gdy, gdz = _sh_backward(sh, g, degree, dx, dy, dz, g2d[g, 5:8], out_sh[g])
        if dn > 0.0:
            dd = dx * gdx + dy * gdy + dz * gdz
            gmx += (gdx - dx * dd) / dn
            gmy += (gdy - dy * dd) / dn
            gmz += (gdz - dz * dd) / dn
        out_means[g, 0] = gmx
        out_means[g, 1] = gmy
        out_means[g, 2] = gmz
        op = opacities[g]
        out_logits[g] = g2d[g, 8] * op * (1.0 - op)


@njit(cache=True)
def _sh_backward(sh, g, degree, x, y, z, grgb, out):
    """dL/dsh into out (K, 3) and dL/d(direction) returned, for the colour ``max(0, SH(d) + 0.5)``."""
    C1 = SH_C1_
    gdx = 0.0
    gdy = 0.0
    gdz = 0.0
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    for c in range(3):
        r = SH_C0_ * sh[g, 0, c]
        if degree > 0:
            r += -C1 * y * sh[g, 1, c] + C1 * z * sh[g, 2, c] - C1 * x * sh[g, 3, c]
            if degree > 1:
                r += (SH_C2_[0] * xy * sh[g, 4, c] + SH_C2_[1] * yz * sh[g, 5, c]
                      + SH_C2_[2] * (2.0 * zz - xx - yy) * sh[g, 6, c]
                      + SH_C2_[3] * xz * sh[g, 7, c] + SH_C2_[4] * (xx - yy) * sh[g, 8, c])
                if degree > 2:
                    r += (SH_C3_[0] * y * (3.0 * xx - yy) * sh[g, 9, c]
                          + SH_C3_[1] * xy * z * sh[g, 10, c]
                          + SH_C3_[2] * y * (4.0 * zz - xx - yy) * sh[g, 11, c]
                          + SH_C3_[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[g, 12, c]
                          + SH_C3_[4] * x * (4.0 * zz - xx - yy) * sh[g, 13, c]
                          + SH_C3_[5] * z * (xx - yy) * sh[g, 14, c]
                          + SH_C3_[6] * x * (xx - 3.0 * yy) * sh[g, 15, c])
        if not r + 0.5 > 0.0:
            continue  # clamped at 0
        gr = grgb[c]
        out[0, c] = SH_C0_ * gr
        if degree > 0:
            out[1, c] = -C1 * y * gr
            out[2, c] = C1 * z * gr
            out[3, c] = -C1 * x * gr
            gdx += -C1 * sh[g, 3, c] * gr
            gdy += -C1 * sh[g, 1, c] * gr
            gdz += C1 * sh[g, 2, c] * gr
            if degree > 1:
                s4, s5, s6, s7, s8 = sh[g, 4, c], sh[g, 5, c], sh[g, 6, c], sh[g, 7, c], sh[g, 8, c]
                out[4, c] = SH_C2_[0] * xy * gr
                out[5, c] = SH_C2_[1] * yz * gr
                out[6, c] = SH_C2_[2] * (2.0 * zz - xx - yy) * gr
                out[7, c] = SH_C2_[3] * xz * gr
                out[8, c] = SH_C2_[4] * (xx - yy) * gr
                gdx += gr * (SH_C2_[0] * y * s4 - 2.0 * SH_C2_[2] * x * s6 + SH_C2_[3] * z * s7
                             + 2.0 * SH_C2_[4] * x * s8)
                gdy += gr * (SH_C2_[0] * x * s4 + SH_C2_[1] * z * s5 - 2.0 * SH_C2_[2] * y * s6
                             - 2.0 * SH_C2_[4] * y * s8)
                gdz += gr * (SH_C2_[1] * y * s5 + 4.0 * SH_C2_[2] * z * s6 + SH_C2_[3] * x * s7)
                if degree > 2:
                    s9, s10, s11, s12 = sh[g, 9, c], sh[g, 10, c], sh[g, 11, c], sh[g, 12, c]
                    s13, s14, s15 = sh[g, 13, c], sh[g, 14, c], sh[g, 15, c]
                    out[9, c] = SH_C3_[0] * y * (3.0 * xx - yy) * gr
                    out[10, c] = SH_C3_[1] * xy * z * gr
                    out[11, c] = SH_C3_[2] * y * (4.0 * zz - xx - yy) * gr
                    out[12, c] = SH_C3_[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * gr
                    out[13, c] = SH_C3_[4] * x * (4.0 * zz - xx - yy) * gr
                    out[14, c] = SH_C3_[5] * z * (xx - yy) * gr
                    out[15, c] = SH_C3_[6] * x * (xx - 3.0 * yy) * gr
                    gdx += gr * (SH_C3_[0] * 6.0 * xy * s9 + SH_C3_[1] * yz * s10 - SH_C3_[2] * 2.0 * xy * s11
                                 - SH_C3_[3] * 6.0 * xz * s12 + SH_C3_[4] * (4.0 * zz - 3.0 * xx - yy) * s13
                                 + SH_C3_[5] * 2.0 * xz * s14 + SH_C3_[6] * 3.0 * (xx - yy) * s15)
                    gdy += gr * (SH_C3_[0] * 3.0 * (xx - yy) * s9 + SH_C3_[1] * xz * s10
                                 + SH_C3_[2] * (4.0 * zz - xx - 3.0 * yy) * s11 - SH_C3_[3] * 6.0 * yz * s12
                                 - SH_C3_[4] * 2.0 * xy * s13 - SH_C3_[5] * 2.0 * yz * s14 - SH_C3_[6] * 6.0 * xy * s15)
                    gdz += gr * (SH_C3_[1] * xy * s10 + SH_C3_[2] * 8.0 * yz * s11
                                 + SH_C3_[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy) * s12 + SH_C3_[4] * 8.0 * xz * s13
                                 + SH_C3_[5] * (xx - yy) * s14)
    return gdx, gdy, gdz


SH_C0_, SH_C1_, SH_C2_, SH_C3_ = kern.SH_C0, kern.SH_C1, kern.SH_C2, kern.SH_C3


# --------------------------------------------------------------------------- the differentiable render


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


@dataclass
class RenderOut:
    """A differentiable render.

    ``image`` (H, W, 3) tensor. After ``backward()``: ``xy_grad`` (N, 2) dL/d(2-D mean) in pixels (zero for
    Gaussians out of view; for densification). ``visible`` (N,) bool, ``radii`` (N,) 3-sigma radius in pixels
    (0 out of view), ``alpha`` (H, W) = 1 - final transmittance.
    """

    image: torch.Tensor
    visible: np.ndarray
    radii: np.ndarray
    alpha: np.ndarray
    xy_grad: np.ndarray | None = None


def forward(means, quats, log_scales, logits, sh, degree: int, cam: Camera, background=(0.0, 0.0, 0.0),
            near: float = 0.01, far: float = 1e10, eps2d: float = 0.3, chunks: int = 2):
    """The plain numpy API: render float64 arrays (as :func:`render` takes them); returns (image (H, W, 3),
    RenderOut, state for :func:`backward`)."""
    c64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    m, q, ls, lg, s = c64(means), c64(quats), c64(log_scales), c64(logits).reshape(-1), c64(sh)
    if s.shape[1] < (degree + 1) ** 2:
        raise ValueError(f"sh holds {s.shape[1]} coefficients, degree {degree} needs {(degree + 1) ** 2}")
    bg = c64(background)
    scales = np.exp(ls)
    op = 0.5 * (1.0 + np.tanh(0.5 * lg))
    W, H, n = int(cam.width), int(cam.height), m.shape[0]
    xy, depth, conic, rgb = np.empty((n, 2)), np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    box, n_tiles = np.empty((n, 4), np.int64), np.empty(n, np.int64)
    cw = c64(cam.cam_from_world)
    kern.preprocess(m, q, scales, op, s, int(degree), cw, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                    W, H, float(near), float(far), float(eps2d), xy, depth, conic, rgb, box, n_tiles)
    vis = np.flatnonzero(n_tiles)
    order = vis[np.argsort(depth[vis], kind="stable")]
    offsets, ids = kern.bin_tiles(order, box, n_tiles, W, H)
    img = np.empty((H, W, 3))
    fT = np.empty((H, W))
    last = np.empty((H, W), np.int64)
    rasterise_forward(offsets, ids, xy, conic, op, rgb, box, W, H, bg, 16, img, fT, last)
    radii = np.zeros(n)
    ca, cb, cc = conic[vis, 0], conic[vis, 1], conic[vis, 2]
    radii[vis] = 3.0 * np.sqrt(np.maximum(ca, cc) / np.maximum(ca * cc - cb * cb, 1e-30))
    out = RenderOut(None, n_tiles > 0, radii, 1.0 - fT)
    state = dict(arrays=(m, q, scales, op, s, cw, xy, conic, rgb, box, n_tiles, offsets, ids, fT, last),
                 cam=cam, degree=int(degree), background=bg, eps2d=float(eps2d), chunks=int(chunks), out=out)
    return img, out, state


def backward(state, grad_img):
    """dL/d(means, quats, log_scales, logits, sh) (numpy float64) from dL/dimage (H, W, 3); also sets
    ``state["out"].xy_grad``."""
    m, q, scales, op, s, cw, xy, conic, rgb, box, n_tiles, offsets, ids, fT, last = state["arrays"]
    cam = state["cam"]
    W, H, n = int(cam.width), int(cam.height), m.shape[0]
    g = np.ascontiguousarray(grad_img, dtype=np.float64)
    g2d = rasterise_backward(offsets, ids, xy, conic, op, rgb, box, W, H, state["background"], fT, last, g,
                             state["chunks"])
    gm, gq, gl = np.empty((n, 3)), np.empty((n, 4)), np.empty((n, 3))
    go, gs = np.empty(n), np.empty(s.shape)
    project_backward(m, q, scales, op, s, state["degree"], cw, float(cam.fx), float(cam.fy), float(cam.cx),
                     float(cam.cy), W, H, state["eps2d"], n_tiles, g2d, gm, gq, gl, go, gs)
    state["out"].xy_grad = g2d[:, :2]
    return gm, gq, gl, go, gs


class _Render(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, log_scales, logits, sh, job):
        a = [t.detach().numpy() for t in (means, quats, log_scales, logits, sh)]
        img, out, state = forward(*a, job["degree"], job["cam"], job["background"], job["near"], job["far"],
                                  job["eps2d"], job["chunks"])
        job["out"].visible, job["out"].radii, job["out"].alpha = out.visible, out.radii, out.alpha
        state["out"] = job["out"]
        ctx.state, ctx.dtypes = state, tuple(t.dtype for t in (means, quats, log_scales, logits, sh))
        return torch.from_numpy(img).to(means.dtype)

    @staticmethod
    def backward(ctx, grad_img):
        grads = backward(ctx.state, grad_img.detach().numpy())
        t = [torch.from_numpy(a).to(d) for a, d in zip(grads, ctx.dtypes)]
        return t[0], t[1], t[2], t[3], t[4], None


def render(means, quats, log_scales, opacity_logits, sh, degree: int, cam: Camera, background=(0.0, 0.0, 0.0),
           near: float = 0.01, far: float = 1e10, eps2d: float = 0.3, chunks: int = 2) -> RenderOut:
    """Render torch tensors through the numba kernels; the image is differentiable in all of them.

    means (N, 3), quats (N, 4) wxyz of any norm, log-scales (N, 3), opacity logits (N,), sh (N, K, 3) with
    K >= (degree + 1)^2 (coefficients above ``degree`` are ignored and get zero gradient). Computes in float64.
    ``chunks``: gradient buffers of the tile-parallel backward (its result does not depend on the threads).
    The plain numpy equivalent is :func:`forward` then :func:`backward`.
    """
    out = RenderOut(None, None, None, None)
    job = dict(cam=cam, degree=int(degree), background=background, near=float(near), far=float(far),
               eps2d=float(eps2d), chunks=int(chunks), out=out)
    out.image = _Render.apply(means, quats, log_scales, opacity_logits, sh, job)
    return out
