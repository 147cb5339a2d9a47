"""Numba kernels of the CPU Gaussian-splat rasteriser (used by :mod:`verf.maps.gaussians`).

The image formation is the reference 3DGS one (Kerbl et al. 2023, INRIA's
``diff-gaussian-rasterization``), written for OpenCV pixel centres:

1. ``preprocess`` (parallel over Gaussians): world -> camera, cull behind the near
   plane, 3-D covariance ``R S S^T R^T`` from the normalised wxyz quaternion and the
   linear scales, EWA projection ``J W Sigma W^T J^T`` with the Jacobian of the pinhole
   at the camera-frame mean (its x/y clamped to 1.3x the field of view, as the reference
   does), the 0.3 px low-pass dilation on the diagonal, the conic (inverse 2-D
   covariance), the 3-sigma bounding box of the dilated ellipse, and the view-dependent
   colour from spherical harmonics of degree 0-3 (``SH + 0.5``, clamped at 0).
2. ``bin_tiles`` (serial, O(intersections)): Gaussians already in depth order are
   scattered into the 16x16 tiles their box touches, so every tile's list is in depth
   order without a per-tile sort.
3. ``rasterise`` (parallel over tiles): front-to-back alpha compositing per pixel:
   ``alpha = min(0.99, opacity * exp(-0.5 d^T conic d))``, skipped below 1/255 and
   outside the 3-sigma ellipse, and a pixel stops before the Gaussian that would take its
   transmittance below 1e-4. Each Gaussian visits only the pixels of its box inside the
   tile, and a tile stops when all its pixels are done.

Pixel (u, v) (integers) is the centre of the pixel in row v, column u, and the camera
ray of a pixel passes through ``K^-1 [u, v, 1]`` (docs/conventions.md).

Everything is float64 inside; the inputs may be float32. All functions are compiled with
``cache=True`` (once per machine, then loaded from numba's cache, once per process).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

TILE = 16
"""Tile side in pixels."""
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
SIGMA_EXTENT = 3.0
"""A Gaussian reaches pixels up to 3 sigma of its dilated 2-D covariance."""

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)


@njit(cache=True, inline="always")
def _sh_colour(sh, g, degree, x, y, z, out):
    """INRIA's ``computeColorFromSH`` for Gaussian g and unit direction (x, y, z) (mean minus camera centre)."""
    for c in range(3):
        r = SH_C0 * sh[g, 0, c]
        if degree > 0:
            r += -SH_C1 * y * sh[g, 1, c] + SH_C1 * z * sh[g, 2, c] - SH_C1 * x * sh[g, 3, c]
            if degree > 1:
                xx, yy, zz = x * x, y * y, z * z
                xy, yz, xz = x * y, y * z, x * z
                r += (SH_C2[0] * xy * sh[g, 4, c] + SH_C2[1] * yz * sh[g, 5, c]
                      + SH_C2[2] * (2.0 * zz - xx - yy) * sh[g, 6, c]
                      + SH_C2[3] * xz * sh[g, 7, c] + SH_C2[4] * (xx - yy) * sh[g, 8, c])
                if degree > 2:
                    r += (SH_C3[0] * y * (3.0 * xx - yy) * sh[g, 9, c]
                          + SH_C3[1] * xy * z * sh[g, 10, c]
                          + SH_C3[2] * y * (4.0 * zz - xx - yy) * sh[g, 11, c]
                          + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[g, 12, c]
                          + SH_C3[4] * x * (4.0 * zz - xx - yy) * sh[g, 13, c]
                          + SH_C3[5] * z * (xx - yy) * sh[g, 14, c]
                          + SH_C3[6] * x * (xx - 3.0 * yy) * sh[g, 15, c])
        r += 0.5
        out[c] = r if r > 0.0 else 0.0


@njit(cache=True, parallel=True)
def preprocess(means, quats, scales, opacities, sh, degree, cam_from_world, fx, fy, cx, cy, width, height,
               near, far, eps2d, xy, depth, conic, rgb, box, n_tiles):
    """Project every Gaussian; write its 2-D mean, depth, conic, colour, pixel box; n_tiles = 0 when culled.

    means (N, 3), quats (N, 4) wxyz (any norm > 0), scales (N, 3) linear, opacities (N,), sh (N, K, 3);
    cam_from_world (4, 4). Outputs: xy (N, 2), depth (N,), conic (N, 3) = (a, b, c) of
    ``a dx^2 + 2 b dx dy + c dy^2``, rgb (N, 3), box (N, 4) int = inclusive pixel x0, y0, x1, y1,
    n_tiles (N,) int64.
    """
    n = means.shape[0]
    R00, R01, R02, t0 = cam_from_world[0, 0], cam_from_world[0, 1], cam_from_world[0, 2], cam_from_world[0, 3]
    R10, R11, R12, t1 = cam_from_world[1, 0], cam_from_world[1, 1], cam_from_world[1, 2], cam_from_world[1, 3]
    R20, R21, R22, t2 = cam_from_world[2, 0], cam_from_world[2, 1], cam_from_world[2, 2], cam_from_world[2, 3]
    # Camera centre in the world: -R^T t.
    ccx = -(R00 * t0 + R10 * t1 + R20 * t2)
    ccy = -(R01 * t0 + R11 * t1 + R21 * t2)
    ccz = -(R02 * t0 + R12 * t1 + R22 * t2)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    # The image spans [-0.5, W - 0.5] with OpenCV pixel centres.
    lim_xp = (width - 0.5 - cx) / fx + 0.3 * tan_x
    lim_xn = (cx + 0.5) / fx + 0.3 * tan_x
    lim_yp = (height - 0.5 - cy) / fy + 0.3 * tan_y
    lim_yn = (cy + 0.5) / fy + 0.3 * tan_y
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    for g in prange(n):
        n_tiles[g] = 0
        mx, my, mz = np.float64(means[g, 0]), np.float64(means[g, 1]), np.float64(means[g, 2])
        x = R00 * mx + R01 * my + R02 * mz + t0
        y = R10 * mx + R11 * my + R12 * mz + t1
        z = R20 * mx + R21 * my + R22 * mz + t2
        if not (z > near and z < far):
            continue
        # 3-D covariance M M^T with M = R(q) S.
        qw, qx, qy, qz = np.float64(quats[g, 0]), np.float64(quats[g, 1]), np.float64(quats[g, 2]), np.float64(quats[g, 3])
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not qn > 0.0:
            continue
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        sx, sy, sz = np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])
        m00 = (1.0 - 2.0 * (qy * qy + qz * qz)) * sx
        m01 = 2.0 * (qx * qy - qw * qz) * sy
        m02 = 2.0 * (qx * qz + qw * qy) * sz
        m10 = 2.0 * (qx * qy + qw * qz) * sx
        m11 = (1.0 - 2.0 * (qx * qx + qz * qz)) * sy
        m12 = 2.0 * (qy * qz - qw * qx) * sz
        m20 = 2.0 * (qx * qz - qw * qy) * sx
        m21 = 2.0 * (qy * qz + qw * qx) * sy
        m22 = (1.0 - 2.0 * (qx * qx + qy * qy)) * sz
        # Rotate into the camera: A = R_cw M; camera covariance = A A^T.
        a00 = R00 * m00 + R01 * m10 + R02 * m20
        a01 = R00 * m01 + R01 * m11 + R02 * m21
        a02 = R00 * m02 + R01 * m12 + R02 * m22
        a10 = R10 * m00 + R11 * m10 + R12 * m20
        a11 = R10 * m01 + R11 * m11 + R12 * m21
        a12 = R10 * m02 + R11 * m12 + R12 * m22
        a20 = R20 * m00 + R21 * m10 + R22 * m20
        a21 = R20 * m01 + R21 * m11 + R22 * m21
        a22 = R20 * m02 + R21 * m12 + R22 * m22
        # Jacobian of the pinhole at the (clamped) mean: rows (fx/z, 0, -fx x/z^2), (0, fy/z, -fy y/z^2).
        txz = min(max(x / z, -lim_xn), lim_xp)
        tyz = min(max(y / z, -lim_yn), lim_yp)
        j00, j02 = fx / z, -fx * txz / z
        j11, j12 = fy / z, -fy * tyz / z
        # B = J A (2x3); cov2d = B B^T.
        b00 = j00 * a00 + j02 * a20
        b01 = j00 * a01 + j02 * a21
        b02 = j00 * a02 + j02 * a22
        b10 = j11 * a10 + j12 * a20
        b11 = j11 * a11 + j12 * a21
        b12 = j11 * a12 + j12 * a22
        c00 = b00 * b00 + b01 * b01 + b02 * b02 + eps2d
        c01 = b00 * b10 + b01 * b11 + b02 * b12
        c11 = b10 * b10 + b11 * b11 + b12 * b12 + eps2d
        det = c00 * c11 - c01 * c01
        if not det > 0.0:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        rx = SIGMA_EXTENT * math.sqrt(c00)
        ry = SIGMA_EXTENT * math.sqrt(c11)
        fx0 = math.ceil(u - rx)
        fx1 = math.floor(u + rx)
        fy0 = math.ceil(v - ry)
        fy1 = math.floor(v + ry)
        if fx1 < 0.0 or fy1 < 0.0 or fx0 > width - 1.0 or fy0 > height - 1.0:
            continue
        px0 = int(max(fx0, 0.0))
        py0 = int(max(fy0, 0.0))
        px1 = int(min(fx1, width - 1.0))
        py1 = int(min(fy1, height - 1.0))
        xy[g, 0] = u
        xy[g, 1] = v
        depth[g] = z
        conic[g, 0] = c11 / det
        conic[g, 1] = -c01 / det
        conic[g, 2] = c00 / det
        box[g, 0] = px0
        box[g, 1] = py0
        box[g, 2] = px1
        box[g, 3] = py1
        dx, dy, dz = mx - ccx, my - ccy, mz - ccz
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 0.0:
            dx, dy, dz = dx / dn, dy / dn, dz / dn
        _sh_colour(sh, g, degree, dx, dy, dz, rgb[g])
        tiles = (px1 // TILE - px0 // TILE + 1) * (py1 // TILE - py0 // TILE + 1)
        if tiles > ntx * nty:
            tiles = ntx * nty
        n_tiles[g] = tiles


@njit(cache=True)
def bin_tiles(order, box, n_tiles, width, height):
    """Tile lists: ``offsets`` (n_tiles_total + 1,) and ``ids`` with each tile's Gaussians in the given order.

    ``order`` lists the visible Gaussians front to back.
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    counts = np.zeros(ntx * nty + 1, np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        for ty in range(box[g, 1] // TILE, box[g, 3] // TILE + 1):
            for tx in range(box[g, 0] // TILE, box[g, 2] // TILE + 1):
                counts[ty * ntx + tx + 1] += 1
    offsets = np.cumsum(counts)
    cursor = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        for ty in range(box[g, 1] // TILE, box[g, 3] // TILE + 1):
            for tx in range(box[g, 0] // TILE, box[g, 2] // TILE + 1):
                t = ty * ntx + tx
                ids[cursor[t]] = g
                cursor[t] += 1
    return offsets, ids


@njit(cache=True, parallel=True)
def rasterise(offsets, ids, xy, conic, opacities, rgb, depth, box, width, height, background, stride,
              out_rgb, out_depth, out_alpha):
    """Composite every tile front to back. out_rgb (H, W, 3), out_depth (H, W) = sum of w z, out_alpha (H, W) = 1 - T.

    ``stride`` interleaves the tiles over the threads (static scheduling would hand one
    thread the sky and the other the ground).
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    n = ntx * nty
    per = (n + stride - 1) // stride
    for k in prange(stride * per):
        t = (k % stride) * per + k // stride  # a bijection of [0, stride * per)
        if t < n:
            _tile(t, ntx, offsets, ids, xy, conic, opacities, rgb, depth, box, width, height, background,
                  out_rgb, out_depth, out_alpha)


@njit(cache=True)
def _tile(t, ntx, offsets, ids, xy, conic, opacities, rgb, depth, box, width, height, background,
          out_rgb, out_depth, out_alpha):
    ty, tx = t // ntx, t % ntx
    x0, y0 = tx * TILE, ty * TILE
    x1, y1 = min(x0 + TILE, width) - 1, min(y0 + TILE, height) - 1
    tw = x1 - x0 + 1
    npix = tw * (y1 - y0 + 1)
    T = np.ones(TILE * TILE)
    acc = np.zeros((TILE * TILE, 4))
    done = np.zeros(TILE * TILE, np.bool_)
    n_done = 0
    for j in range(offsets[t], offsets[t + 1]):
        g = ids[j]
        gx0, gy0 = max(box[g, 0], x0), max(box[g, 1], y0)
        gx1, gy1 = min(box[g, 2], x1), min(box[g, 3], y1)
        u, v = xy[g, 0], xy[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = np.float64(opacities[g])
        r, gr, b, z = rgb[g, 0], rgb[g, 1], rgb[g, 2], depth[g]
        # Below this exponent alpha < 1/255 or the pixel is outside 3 sigma: skip it without exp().
        if op < ALPHA_MIN:
            continue
        p_min = max(-0.5 * SIGMA_EXTENT * SIGMA_EXTENT, math.log(ALPHA_MIN / op))
        m = -2.0 * p_min  # Mahalanobis^2 bound
        for py in range(gy0, gy1 + 1):
            dy = v - py
            # Pixels of this row inside the ellipse ca dx^2 + 2 cb dx dy + cc dy^2 <= m (dx = u - px),
            # widened by a hair: the per-pixel test below decides, this only bounds the loop.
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
                acc[i, 0] += w * r
                acc[i, 1] += w * gr
                acc[i, 2] += w * b
                acc[i, 3] += w * z
                T[i] = test_T
        if n_done == npix:
            break
    for py in range(y0, y1 + 1):
        for px in range(x0, x1 + 1):
            i = (py - y0) * tw + (px - x0)
            Ti = T[i]
            out_rgb[py, px, 0] = acc[i, 0] + Ti * background[0]
            out_rgb[py, px, 1] = acc[i, 1] + Ti * background[1]
            out_rgb[py, px, 2] = acc[i, 2] + Ti * background[2]
            out_depth[py, px] = acc[i, 3]
            out_alpha[py, px] = 1.0 - Ti


# --------------------------------------------------------------------------- compositing weights (for fitting)


@njit(cache=True)
def _tile_weights(t, ntx, offsets, ids, xy, conic, opacities, box, width, height, write, start, out_pix, out_gid, out_w):
    """The weights ``w = alpha T`` that ``_tile`` gives each (pixel, Gaussian) pair of tile t, by the same rules.

    With ``write`` False only counts them; else writes them from ``start`` on. Returns the count.
    The rendered colour of a pixel is ``sum w c_g + T_final background`` with ``T_final = 1 - sum w``.
    """
    ty, tx = t // ntx, t % ntx
    x0, y0 = tx * TILE, ty * TILE
    x1, y1 = min(x0 + TILE, width) - 1, min(y0 + TILE, height) - 1
    tw = x1 - x0 + 1
    npix = tw * (y1 - y0 + 1)
    T = np.ones(TILE * TILE)
    done = np.zeros(TILE * TILE, np.bool_)
    n_done = 0
    k = 0
    for j in range(offsets[t], offsets[t + 1]):
        g = ids[j]
        gx0, gy0 = max(box[g, 0], x0), max(box[g, 1], y0)
        gx1, gy1 = min(box[g, 2], x1), min(box[g, 3], y1)
        u, v = xy[g, 0], xy[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = np.float64(opacities[g])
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
                if write:
                    out_pix[start + k] = py * width + px
                    out_gid[start + k] = g
                    out_w[start + k] = alpha * Ti
                k += 1
                T[i] = test_T
        if n_done == npix:
            break
    return k


@njit(cache=True, parallel=True)
def weights(offsets, ids, xy, conic, opacities, box, width, height):
    """Every (pixel, Gaussian, w) of one render, as flat arrays (pixel = v * width + u), tile by tile.

    The linear map from per-Gaussian colours to the image that ``rasterise`` applies for one view
    (used to fit colours to target images by least squares).
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    n = ntx * nty
    dummy_i = np.empty(0, np.int64)
    dummy_w = np.empty(0, np.float64)
    counts = np.zeros(n + 1, np.int64)
    for t in prange(n):
        counts[t + 1] = _tile_weights(t, ntx, offsets, ids, xy, conic, opacities, box, width, height, False, 0,
                                      dummy_i, dummy_i, dummy_w)
    starts = np.cumsum(counts)
    out_pix = np.empty(starts[-1], np.int64)
    out_gid = np.empty(starts[-1], np.int64)
    out_w = np.empty(starts[-1], np.float64)
    for t in prange(n):
        _tile_weights(t, ntx, offsets, ids, xy, conic, opacities, box, width, height, True, starts[t],
                      out_pix, out_gid, out_w)
    return out_pix, out_gid, out_w
