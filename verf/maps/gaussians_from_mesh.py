"""Convert a textured mesh map into flat 3D Gaussians carrying its texture (an INRIA ``.ply``).

So that the whole protocol can run with a splat map on the built-in scenes, each
mesh face is covered by flat Gaussian disks laid on a quadtree of its dominant world
plane (the plane the mesh texture is projected on). The disk spacing follows the
pixel footprint of the nearest camera that sees the spot (``pixels_per_gaussian``
pixels at the nearest view distance, between ``min_spacing`` and ``max_spacing``), as a
trained 3DGS densifies where the cameras look closely. Every disk carries the mesh map's
shaded colour at its centre, with the texture layers faded at the disk spacing (the mesh
map's own mip rule), as a degree-0 SH colour; its in-plane standard deviation is
``sigma_factor`` times the spacing, its thickness ``thickness`` times the spacing, so
neighbours overlap and an opaque surface stays opaque. The quadtree refines a cell while
any part of it (not only its centre) is seen closely.

Point-sampled colours are not enough (measured in benchmarks/studies/gaussians_diagnose.py): under
the reference front-to-back compositing, of two overlapping coplanar disks the one nearer
the camera takes most of a pixel, so the image of a surface shifts away from the camera by
a large fraction of the disk spacing (about 1.5 px at 4 px spacing: the flow from the mesh
render to the splat render was 1.6 px at good features, against 0.17 px from the mesh render
to the sensor image). So, as training a 3DGS does, the colours are then fitted to the mesh
map's renders at poses near the trajectory (trajectory views moved by up to two epsilons and
turned by up to 1 degree; never a trajectory pose itself, never a sensor image): first one
colour per Gaussian by linear least squares (:func:`fit_colours`), then SH degree 1
(:func:`fit_view_dependent`), because the side the shift goes to depends on where the
camera is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from verf.config_checks import check_types
from verf.camera import Intrinsics
from verf.errors import InvalidInputError
from verf.maps.gaussians import SH_C0, GaussianMap, GaussianRenderConfig, GaussianSplats
from verf.maps.mesh import MeshMap, _sample_points


@dataclass(frozen=True)
class MeshToSplatsConfig:
    """How densely a mesh becomes Gaussians."""

    pixels_per_gaussian: float = 4.0
    """Disk spacing in pixels of the nearest view that sees the spot."""
    min_spacing: float = 0.004
    """Finest disk spacing, scene units."""
    max_spacing: float = 0.5
    """Coarsest disk spacing (also used where no view looks), scene units."""
    sigma_factor: float = 0.75
    """In-plane standard deviation over spacing."""
    thickness: float = 0.05
    """Normal standard deviation over spacing."""
    opacity: float = 0.98
    texture_filter: float = 1.0
    """The texture layers fade at this multiple of the disk spacing (the disk colours are point samples of the
    texture: detail finer than about two spacings aliases into features that are not in the mesh render)."""
    frustum_margin: float = 1.3
    """A view 'sees' a spot inside this multiple of its half field of view."""
    max_views: int = 30
    """Views used for the spacing (every k-th of the trajectory), to keep the conversion fast."""
    fit_poses: int = 120
    """Poses near the trajectory at which the colours are fitted to the mesh map's renders (0: no fit, the
    colours stay point samples of the texture)."""
    fit_iterations: int = 100
    """Conjugate-gradient iterations of the colour fit."""
    fit_damp: float = 0.1
    """Damping of the colour fit towards the sampled colours (Gaussians that no pose sees keep theirs)."""
    fit_view_dependent: int = 2
    """Passes of the degree-1 SH fit after the colour fit (0: view-independent colours only). Front-to-back
    compositing of coplanar disks shifts the image towards the side away from the camera, and that side
    depends on where the camera is: a colour linear in the view direction (SH degree 1) undoes it to first
    order, which one colour cannot do for surfaces seen from all around (the room)."""
    fit_shift_epsilons: float = 2.0
    """Fit poses are trajectory views moved by up to this many epsilons in a random direction ..."""
    fit_rotation_deg: float = 1.0
    """... and turned by up to this angle about a random axis."""

    def __post_init__(self) -> None:
        check_types(self)


def _plane_coords(p: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) on the dominant plane, as MeshMap.render computes them."""
    a = np.where(axis == 0, p[:, 1], p[:, 0])
    b = np.where(axis == 2, p[:, 1], p[:, 2])
    return a, b


def _nearest_view_distance(points: np.ndarray, views: np.ndarray, K: Intrinsics, margin: float,
                           normals: np.ndarray | None = None, radius: np.ndarray | float = 0.0):
    """Distance to the nearest camera centre whose (widened) frustum holds the point; +inf if none.

    With ``radius`` > 0 the point stands for a ball of that radius (a quadtree cell): the
    frustum test is widened by it and the distance is to the ball's nearest point, so the
    answer bounds every point of the cell (a cell is not left coarse because its centre lies
    outside a close view while part of it is inside).
    With ``normals``, also |cos| of the angle between that view's ray and the surface normal.
    """
    out = np.full(len(points), np.inf)
    cos = np.ones(len(points))
    r = np.broadcast_to(np.asarray(radius, np.float64), (len(points),))
    tx, ty = margin * 0.5 * K.width / K.fx, margin * 0.5 * K.height / K.fy
    wx, wy = r * np.sqrt(1.0 + tx * tx), r * np.sqrt(1.0 + ty * ty)
    for T in views:
        d = points - T[:3, 3]
        pc = d @ T[:3, :3]  # camera frame: R^T (p - c)
        z = pc[:, 2]
        ok = (z > -r) & (np.abs(pc[:, 0]) < tx * z + wx) & (np.abs(pc[:, 1]) < ty * z + wy)
        centre_dist = np.linalg.norm(d, axis=1)
        dist = np.maximum(centre_dist - r, 0.0)
        better = ok & (dist < out)
        out = np.where(better, dist, out)
        if normals is not None:
            cos = np.where(better, np.abs(np.einsum("ij,ij->i", d, normals)) / np.maximum(centre_dist, 1e-30), cos)
    return out if normals is None else (out, cos)


def mesh_to_splats(mesh_map: MeshMap, views: np.ndarray, intrinsics: Intrinsics,
                   config: MeshToSplatsConfig | None = None, chunk: int = 400_000) -> GaussianSplats:
    """Flat Gaussians covering every face of ``mesh_map``, denser where ``views`` look closely."""
    cfg = config or MeshToSplatsConfig()
    if not (0 < cfg.min_spacing <= cfg.max_spacing):
        raise InvalidInputError(f"need 0 < min_spacing <= max_spacing, got {cfg.min_spacing}, {cfg.max_spacing}")
    mesh = mesh_map.mesh
    views = np.asarray(views, dtype=np.float64).reshape(-1, 4, 4)
    views = views[:: max(1, len(views) // cfg.max_views)]
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    normals, axis = mesh_map._normals, mesh_map._axis
    a_t, b_t = [], []
    for k in range(3):
        a, b = _plane_coords(tri[:, k], axis)
        a_t.append(a)
        b_t.append(b)
    A, B = np.stack(a_t, 1), np.stack(b_t, 1)  # (F, 3) triangle corners on the plane
    n_levels = int(np.ceil(np.log2(cfg.max_spacing / cfg.min_spacing))) + 1
    top = n_levels - 1
    s_top = cfg.min_spacing * 2.0**top
    # Coarse cells overlapping each face's bounding box on its plane.
    i0 = np.floor(A.min(1) / s_top).astype(np.int64)
    i1 = np.floor(A.max(1) / s_top).astype(np.int64)
    j0 = np.floor(B.min(1) / s_top).astype(np.int64)
    j1 = np.floor(B.max(1) / s_top).astype(np.int64)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    cnt = ni * nj
    face = np.repeat(np.arange(len(tri)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ci = i0[face] + local // nj[face]
    cj = j0[face] + local % nj[face]
    # Barycentric set-up per face on its plane.
    det = (B[:, 1] - B[:, 2]) * (A[:, 0] - A[:, 2]) + (A[:, 2] - A[:, 1]) * (B[:, 0] - B[:, 2])
    good = np.abs(det) > 1e-18
    det = np.where(good, det, 1.0)
    leaves_f, leaves_a, leaves_b, leaves_s = [], [], [], []
    for level in range(top, -1, -1):
        s = cfg.min_spacing * 2.0**level
        ca, cb = (ci + 0.5) * s, (cj + 0.5) * s
        f = face
        l1 = ((B[f, 1] - B[f, 2]) * (ca - A[f, 2]) + (A[f, 2] - A[f, 1]) * (cb - B[f, 2])) / det[f]
        l2 = ((B[f, 2] - B[f, 0]) * (ca - A[f, 2]) + (A[f, 0] - A[f, 2]) * (cb - B[f, 2])) / det[f]
        l3 = 1.0 - l1 - l2
        inside = good[f] & (l1 >= -1e-9) & (l2 >= -1e-9) & (l3 >= -1e-9)
        if level > 0:
            # The spacing the nearest view wants at the cell centre (lifted onto the face's plane).
            p = l1[:, None] * tri[f, 0] + l2[:, None] * tri[f, 1] + l3[:, None] * tri[f, 2]
            # The cell's half diagonal on its plane, lifted onto the face (at most sqrt(3) longer): the
            # refinement test bounds the whole cell, not only its centre.
            radius = s * np.sqrt(0.5) * np.sqrt(3.0)
            dist = np.concatenate([_nearest_view_distance(p[k:k + chunk], views, intrinsics, cfg.frustum_margin,
                                                          radius=radius)
                                   for k in range(0, len(p), chunk)]) if len(p) else np.zeros(0)
            want = np.clip(cfg.pixels_per_gaussian * dist / intrinsics.fx, cfg.min_spacing, cfg.max_spacing)
            leaf = want >= s * 0.999
        else:
            leaf = np.ones(len(f), bool)
        emit = leaf & inside
        leaves_f.append(f[emit])
        leaves_a.append(ca[emit])
        leaves_b.append(cb[emit])
        leaves_s.append(np.full(int(emit.sum()), s))
        split = ~leaf
        if level > 0 and split.any():
            # Children whose cell can still overlap the triangle's bounding box.
            fs, is_, js = face[split], ci[split], cj[split]
            ch_f = np.repeat(fs, 4)
            ch_i = (2 * np.repeat(is_, 4) + np.tile([0, 1, 0, 1], len(fs)))
            ch_j = (2 * np.repeat(js, 4) + np.tile([0, 0, 1, 1], len(fs)))
            hs = s / 2
            keep = ((ch_i + 1) * hs >= A[ch_f].min(1)) & (ch_i * hs <= A[ch_f].max(1)) & \
                   ((ch_j + 1) * hs >= B[ch_f].min(1)) & (ch_j * hs <= B[ch_f].max(1))
            face, ci, cj = ch_f[keep], ch_i[keep], ch_j[keep]
        else:
            break
    f = np.concatenate(leaves_f)
    pa, pb = np.concatenate(leaves_a), np.concatenate(leaves_b)
    sp = np.concatenate(leaves_s)
    if len(f) == 0:
        raise InvalidInputError("the mesh produced no Gaussians (degenerate faces?)")
    # Lift (a, b) onto each face's plane.
    n = normals[f]
    ax = axis[f]
    p0 = tri[f, 0]
    pts = np.empty((len(f), 3))
    ia = np.where(ax == 0, 1, 0)
    ib = np.where(ax == 2, 1, 2)
    rows = np.arange(len(f))
    pts[rows, ia] = pa
    pts[rows, ib] = pb
    na, nb, nc = n[rows, ia], n[rows, ib], n[rows, ax]
    c0 = p0[rows, ax]
    pts[rows, ax] = c0 - (na * (pa - p0[rows, ia]) + nb * (pb - p0[rows, ib])) / nc
    # Covariance: the plane's lattice cell mapped onto the face, plus a thin normal extent.
    ea = np.zeros((len(f), 3))
    eb = np.zeros((len(f), 3))
    ea[rows, ia] = 1.0
    ea[rows, ax] = -na / nc
    eb[rows, ib] = 1.0
    eb[rows, ax] = -nb / nc
    st = (cfg.sigma_factor * sp)[:, None]
    cov = (st * ea)[:, :, None] * (st * ea)[:, None, :] + (st * eb)[:, :, None] * (st * eb)[:, None, :]
    sn = (cfg.thickness * sp)[:, None]
    cov += (sn * n)[:, :, None] * (sn * n)[:, None, :]
    w, V = np.linalg.eigh(cov)
    V[np.linalg.det(V) < 0, :, 0] *= -1
    quats = _rotmat_to_quat(V)
    scales = np.sqrt(np.maximum(w, 1e-20))
    # Texture fades at the disk spacing, or at the nearest view's foreshortened pixel footprint if larger.
    dist, cos = _nearest_view_distance(pts, views, intrinsics, cfg.frustum_margin, n)
    foot = np.where(np.isfinite(dist), dist / intrinsics.fx / np.maximum(cos, 0.2), sp)
    colour = _mesh_colour(mesh_map, f, pts, pa, pb, np.maximum(cfg.texture_filter * sp, foot))
    sh = ((colour - 0.5) / SH_C0)[:, None, :]
    return GaussianSplats(pts, quats, scales, np.full(len(f), cfg.opacity), sh, name=f"{mesh.name}-splats")


def _mesh_colour(mesh_map: MeshMap, f, pts, a, b, footprint) -> np.ndarray:
    """MeshMap.render's shading at surface points, texture layers faded at the given footprint."""
    m = mesh_map.mesh
    detail = np.zeros((len(f), 3), np.float32)
    off = m.face_texture_offset[f]
    size = mesh_map._tex_size
    for layer in m.layers:
        c, s = np.cos(np.radians(layer.rotation_deg)), np.sin(np.radians(layer.rotation_deg))
        ua = np.mod((c * a - s * b) * layer.texels_per_unit + layer.offset[0] + off[:, 0], size).astype(np.float32)
        vb = np.mod((s * a + c * b) * layer.texels_per_unit + layer.offset[1] + off[:, 1], size).astype(np.float32)
        sample = _sample_points(mesh_map._tex, ua, vb)
        alpha = np.clip((1.0 / layer.texels_per_unit / footprint - 0.7) / 1.3, 0.0, 1.0).astype(np.float32)
        detail += (layer.weight * alpha)[:, None] * sample
    return np.clip(mesh_map._face_colour[f] * (1.0 + m.texture_contrast * detail), 0.0, 1.0)


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) wxyz (Shepperd's method)."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(R).as_quat()
    return xyzw[:, [3, 0, 1, 2]]


def fit_poses(views: np.ndarray, epsilon: float, cfg: "MeshToSplatsConfig", seed: int = 0) -> np.ndarray:
    """Poses around a trajectory for the colour fit: random views, each moved by up to
    ``fit_shift_epsilons * epsilon`` and turned by up to ``fit_rotation_deg`` (seeded), so the fit
    covers where estimates are rendered and never uses a trajectory pose itself."""
    from verf.poses import axis_angle

    rng = np.random.default_rng(seed)
    views = np.asarray(views, np.float64).reshape(-1, 4, 4)
    out = []
    # Every view once (in random order) before any twice.
    picks = np.concatenate([rng.permutation(len(views)) for _ in range(-(-cfg.fit_poses // len(views)))])
    for k in picks[:cfg.fit_poses]:
        T = views[k].copy()
        d = rng.normal(size=3)
        T[:3, 3] += d / np.linalg.norm(d) * rng.uniform(0.2, 1.0) * cfg.fit_shift_epsilons * epsilon
        a = rng.normal(size=3)
        T[:3, :3] = T[:3, :3] @ axis_angle(a / np.linalg.norm(a), np.radians(rng.uniform(0, cfg.fit_rotation_deg)))
        out.append(T)
    return np.stack(out)


def fit_colours(gmap: GaussianMap, poses: np.ndarray, targets, intrinsics: Intrinsics, iterations: int = 100,
                damp: float = 0.1, log=None) -> tuple[GaussianSplats, dict]:
    """Fit the Gaussians' (view-independent) colours so that their renders at ``poses`` match ``targets``.

    A render is linear in the colours for fixed geometry (``render = W c + T_final background``,
    :meth:`GaussianMap.compositing_weights`), so this is damped linear least squares per channel,
    started from and damped towards the current colours: the normal equations
    ``(sum_j W_j^T W_j + damp^2 I) x = sum_j W_j^T r_j`` are accumulated pose by pose (their size
    does not grow with the number of poses) and solved by Jacobi-preconditioned conjugate gradients.
    This is what training a 3DGS does to its colours, and it undoes what point-sampled colours get
    wrong under front-to-back compositing: a coplanar neighbour nearer the camera takes most of a
    pixel, which shifts the image towards the far side by a sizeable fraction of the disk spacing.
    ``targets`` is a callable ``pose -> (H, W, 3) image``.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import LinearOperator, cg

    s = gmap.splats
    K = intrinsics
    P = K.width * K.height
    N = len(s)
    bg = np.asarray(gmap.config.background, np.float64)
    c0 = np.clip(0.5 + SH_C0 * s.sh[:, 0].astype(np.float64), 0.0, 1.0)
    H = sp.csr_matrix((N, N))
    rhs = np.zeros((N, 3))
    rr = np.zeros(3)  # |r0|^2 per channel
    n_pix = 0
    batch: list = []

    def flush():
        nonlocal H
        if batch:
            A = sp.vstack(batch, format="csr")
            H = H + (A.T @ A)
            batch.clear()

    for j, T in enumerate(poses):
        pix, gid, w = gmap.compositing_weights(K, T)
        sw = np.bincount(pix, w, minlength=P)
        hit = np.flatnonzero(sw > 0)
        row = np.searchsorted(hit, pix).astype(np.int32)
        A = sp.csr_matrix((w.astype(np.float32), (row, gid.astype(np.int32))), shape=(len(hit), N))
        del pix, gid, w, row
        tgt = np.asarray(targets(T), np.float64).reshape(P, 3)[hit]
        r0 = tgt - (1.0 - sw[hit])[:, None] * bg - A @ c0
        rhs += A.T @ r0
        rr += (r0 ** 2).sum(0)
        n_pix += len(hit)
        batch.append(A)
        if len(batch) == 8:  # one product per 8 poses: fewer passes over the growing normal matrix
            flush()
    flush()
    H = (H.astype(np.float64) + sp.identity(N, format="csr") * damp ** 2).tocsr()
    diag = H.diagonal()
    M = LinearOperator((N, N), matvec=lambda v: v / diag, dtype=np.float64)
    c = c0.copy()
    info = {"poses": len(poses), "normal_matrix_nonzeros": int(H.nnz), "pixels": n_pix,
            "residual_rms_before": [], "residual_rms_after": []}
    for ch in range(3):
        x, _ = cg(H, rhs[:, ch], rtol=1e-6, maxiter=iterations, M=M)
        c[:, ch] = np.clip(c0[:, ch] + x, 0.0, 1.0)
        d = c[:, ch] - c0[:, ch]  # the clipped step; |A d - r0|^2 = d^T A^T A d - 2 d^T A^T r0 + |r0|^2
        after = float(d @ (H @ d) - damp ** 2 * (d @ d) - 2.0 * d @ rhs[:, ch] + rr[ch])
        info["residual_rms_before"].append(float(np.sqrt(rr[ch] / max(n_pix, 1))))
        info["residual_rms_after"].append(float(np.sqrt(max(after, 0.0) / max(n_pix, 1))))
        if log:
            log(f"colour fit channel {ch}: rms {info['residual_rms_before'][-1]:.4f} -> {info['residual_rms_after'][-1]:.4f}")
    sh = s.sh.copy()
    sh[:, 0] = (c - 0.5) / SH_C0
    return GaussianSplats(s.means, s.quats, s.scales, s.opacities, sh, name=s.name), info


def fit_view_dependent(gmap: GaussianMap, poses: np.ndarray, targets, intrinsics: Intrinsics, passes: int = 2,
                       damp: float = 0.1, log=None) -> tuple[GaussianSplats, dict]:
    """Fit SH degree 0-1 colour (per Gaussian: DC and the three linear terms, per channel) to ``targets``.

    Each pass renders every pose, and moves each Gaussian's coefficients by the majorised
    least-squares step ``(sum_p w alpha_p Y Y^T + damp^2 I)^-1 sum_p w Y r_p`` (w: its compositing
    weight at pixel p, alpha_p the pixel's total, Y its SH basis for the pose's view direction,
    r_p the residual): a Gaussian-by-Gaussian step that can not overshoot however many Gaussians
    share a pixel (``sum_j w_j alpha_p`` bounds the coupling), so passes only lower the error.
    """
    from verf.maps._splat_kernel import SH_C1

    s = gmap.splats
    K = intrinsics
    P = K.width * K.height
    N = len(s)
    sh = np.zeros((N, 4, 3), np.float32)
    sh[:, : min(4, s.sh.shape[1])] = s.sh[:, :4]
    info = {"passes": passes, "residual_rms": []}
    for it in range(passes + 1):
        cur = GaussianMap(GaussianSplats(s.means, s.quats, s.scales, s.opacities, sh, name=s.name), gmap.config)
        if it == passes:
            tot, cnt = 0.0, 0
            for T in poses:
                rf = cur.render_full(K, T)
                r = np.asarray(targets(T), np.float64) - rf.rgb
                hit = rf.alpha > 0
                tot += float((r[hit] ** 2).sum())
                cnt += int(hit.sum()) * 3
            info["residual_rms"].append(float(np.sqrt(tot / max(cnt, 1))))
            break
        M = np.zeros((N, 10))  # the upper triangle of the 4x4 sum w alpha Y Y^T
        B = np.zeros((N, 4, 3))
        tot, cnt = 0.0, 0
        for T in poses:
            pix, gid, w = cur.compositing_weights(K, T)
            alpha = np.bincount(pix, w, minlength=P)
            r = (np.asarray(targets(T), np.float64) - cur.render(K, T)).reshape(P, 3)
            hit = alpha > 0
            tot += float((r[hit] ** 2).sum())
            cnt += int(hit.sum()) * 3
            d = s.means.astype(np.float64) - T[:3, 3]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-30)
            Yg = np.stack([np.full(N, SH_C0), -SH_C1 * d[:, 1], SH_C1 * d[:, 2], -SH_C1 * d[:, 0]], axis=1)
            Y = Yg[gid]
            wa = w * alpha[pix]
            k = 0
            for i in range(4):
                for j in range(i, 4):
                    M[:, k] += np.bincount(gid, wa * Y[:, i] * Y[:, j], minlength=N)
                    k += 1
            rp = r[pix]
            for i in range(4):
                for c in range(3):
                    B[:, i, c] += np.bincount(gid, w * Y[:, i] * rp[:, c], minlength=N)
        info["residual_rms"].append(float(np.sqrt(tot / max(cnt, 1))))
        if log:
            log(f"view-dependent fit pass {it}: rms {info['residual_rms'][-1]:.4f}")
        A = np.zeros((N, 4, 4))
        k = 0
        for i in range(4):
            for j in range(i, 4):
                A[:, i, j] = A[:, j, i] = M[:, k]
                k += 1
        A += np.eye(4) * damp ** 2
        sh += np.linalg.solve(A, B).astype(np.float32).reshape(N, 4, 3)
    if log:
        log(f"view-dependent fit: rms {info['residual_rms'][-1]:.4f}")
    return GaussianSplats(s.means, s.quats, s.scales, s.opacities, sh, name=s.name), info


def scene_splat_map(scene, config: MeshToSplatsConfig | None = None,
                    render: GaussianRenderConfig | None = None, log=None) -> GaussianMap:
    """The splat map of a built-in scene: its mesh map converted, over the mesh map's background colour,
    with the colours fitted to the mesh map's renders at poses near the trajectory (:func:`fit_colours`)."""
    cfg = config or default_config(scene)
    splats = mesh_to_splats(scene.map, scene.views, scene.intrinsics, cfg)
    rc = render or GaussianRenderConfig(background=tuple(float(x) for x in scene.map.mesh.background),
                                        near=1e-3 * cfg.max_spacing)
    gm = GaussianMap(splats, rc)
    if cfg.fit_poses > 0:
        poses = fit_poses(scene.views, scene.epsilon, cfg)
        fitted, _ = fit_colours(gm, poses, lambda T: scene.map.render(scene.intrinsics, T), scene.intrinsics,
                                cfg.fit_iterations, cfg.fit_damp, log=log)
        gm = GaussianMap(fitted, rc)
        if cfg.fit_view_dependent > 0:
            fitted, _ = fit_view_dependent(gm, poses, lambda T: scene.map.render(scene.intrinsics, T), scene.intrinsics,
                                           cfg.fit_view_dependent, log=log)
            gm = GaussianMap(fitted, rc)
    return gm


def default_config(scene) -> MeshToSplatsConfig:
    """Spacing bounds in the scene's units: the room in millimetres to half a metre, the terrain in metres to km."""
    if scene.name.startswith("terrain"):
        # The ascent looks one way (one heading, 25 deg off nadir): one colour per Gaussian already takes the
        # flow from the mesh render to the splat render to 0.15 px (benchmarks/results/gaussians/
        # diagnose_dc_fit.json), so the slower view-dependent pass is left out.
        return MeshToSplatsConfig(min_spacing=0.5, max_spacing=512.0, fit_view_dependent=0)
    scale = float(np.abs(scene.map.mesh.vertices).max()) / 4.0
    return MeshToSplatsConfig(min_spacing=0.004 * max(scale, 1e-6), max_spacing=0.5 * max(scale, 1e-6))


def conversion_identity(scene) -> tuple:
    """What a scene's conversion depends on (its name, settings and mesh): the cache key of
    :func:`cached_scene_splat_map`, and part of the key of the bad maps made from it."""
    return (scene.name, default_config(scene), len(scene.views), scene.map.mesh.vertices.shape,
            float(scene.map.mesh.vertices.sum()))


def cached_scene_splat_map(scene, cache_dir: str | None = None, threads: int = 1) -> GaussianMap:
    """:func:`scene_splat_map`, saved as an INRIA ``.ply`` in ``cache_dir`` (default
    :func:`verf.cache.cache_root`) and loaded from there next time. The file name holds the scene name and the
    conversion settings, so a changed setting converts again."""
    import hashlib
    from pathlib import Path

    from verf.cache import cache_root
    from verf.maps.gaussians import load_ply, save_ply

    cfg = default_config(scene)
    key = hashlib.sha1(repr(conversion_identity(scene)).encode()).hexdigest()[:10]
    root = Path(cache_dir) if cache_dir else cache_root()
    path = root / f"{scene.name}-splats-{key}.ply"
    # One numba thread: the evaluation runs one worker process per core.
    rc = GaussianRenderConfig(background=tuple(float(x) for x in scene.map.mesh.background), near=1e-3 * cfg.max_spacing,
                              threads=threads)
    if path.is_file():
        return GaussianMap(load_ply(path), rc)
    gm = scene_splat_map(scene, cfg, rc)
    root.mkdir(parents=True, exist_ok=True)
    save_ply(gm.splats, path)
    return gm
