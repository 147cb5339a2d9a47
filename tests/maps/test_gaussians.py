"""The numba splat rasteriser against a slow per-pixel numpy reference and gsplat's pure-torch functions."""

from __future__ import annotations

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.errors import InvalidInputError, InvalidPoseError
from verf.maps import _splat_kernel as kern
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats
from verf.poses import invert, look_at

# --------------------------------------------------------------------------- the reference


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)


def sh_basis(d: np.ndarray, k: int) -> np.ndarray:
    """Real SH basis (Sloan's ordering, as gsplat), written out from the polynomials, for unit d (N, 3)."""
    x, y, z = d.T
    b = [np.full_like(x, 0.28209479177387814)]
    if k > 1:
        c1 = 0.4886025119029199
        b += [-c1 * y, c1 * z, -c1 * x]
    if k > 4:
        b += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.31539156525252005 * (2 * z * z - x * x - y * y),
              -1.0925484305920792 * x * z, 0.5462742152960396 * (x * x - y * y)]
    if k > 9:
        b += [-0.5900435899266435 * y * (3 * x * x - y * y), 2.890611442640554 * x * y * z,
              -0.4570457994644658 * y * (4 * z * z - x * x - y * y),
              0.3731763325901154 * z * (2 * z * z - 3 * x * x - 3 * y * y),
              -0.4570457994644658 * x * (4 * z * z - x * x - y * y), 1.445305721320277 * z * (x * x - y * y),
              -0.5900435899266435 * x * (x * x - 3 * y * y)]
    return np.stack(b, axis=1)


def reference_project(s: GaussianSplats, K: Intrinsics, world_from_cam: np.ndarray, eps2d: float = 0.3):
    """Per-Gaussian 2-D mean, 2-D covariance (dilated), depth, colour, the textbook way (float64)."""
    cw = invert(world_from_cam)
    R, t = cw[:3, :3], cw[:3, 3]
    means = s.means.astype(np.float64)
    p = means @ R.T + t
    M = quat_to_rotmat(s.quats.astype(np.float64)) * s.scales.astype(np.float64)[:, None, :]
    cov_c = R @ (M @ M.transpose(0, 2, 1)) @ R.T
    x, y, z = p.T
    lim = lambda a, b: (a, b)  # noqa: E731
    tx, ty = 0.5 * K.width / K.fx, 0.5 * K.height / K.fy
    xn, xp = lim((K.cx + 0.5) / K.fx + 0.3 * tx, (K.width - 0.5 - K.cx) / K.fx + 0.3 * tx)
    yn, yp = lim((K.cy + 0.5) / K.fy + 0.3 * ty, (K.height - 0.5 - K.cy) / K.fy + 0.3 * ty)
    xc, yc = np.clip(x / z, -xn, xp) * z, np.clip(y / z, -yn, yp) * z
    J = np.zeros((len(z), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = K.fx / z, -K.fx * xc / z**2
    J[:, 1, 1], J[:, 1, 2] = K.fy / z, -K.fy * yc / z**2
    cov2 = J @ cov_c @ J.transpose(0, 2, 1) + eps2d * np.eye(2)
    uv = np.stack([K.fx * x / z + K.cx, K.fy * y / z + K.cy], axis=1)
    d = means - world_from_cam[:3, 3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = s.sh.shape[1]
    colour = np.maximum(np.einsum("nk,nkc->nc", sh_basis(d, k), s.sh.astype(np.float64)) + 0.5, 0.0)
    return uv, cov2, z, colour


def reference_render(s: GaussianSplats, K: Intrinsics, world_from_cam: np.ndarray, background, near=0.01):
    """The obvious per-pixel compositing: every Gaussian in depth order, every pixel, no tiles."""
    uv, cov2, z, colour = reference_project(s, K, world_from_cam)
    conic = np.linalg.inv(cov2)
    order = np.argsort(z, kind="stable")
    order = order[z[order] > near]
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    T = np.ones(u.shape)
    out = np.zeros(u.shape + (3,))
    dep = np.zeros(u.shape)
    done = np.zeros(u.shape, bool)
    for g in order:
        dx, dy = uv[g, 0] - u, uv[g, 1] - v
        m2 = conic[g, 0, 0] * dx * dx + 2 * conic[g, 0, 1] * dx * dy + conic[g, 1, 1] * dy * dy
        alpha = np.minimum(0.99, s.opacities[g] * np.exp(-0.5 * m2))
        use = ~done & (m2 <= 9.0) & (alpha >= 1 / 255)
        stop = use & (T * (1 - alpha) < 1e-4)
        done |= stop
        use &= ~stop
        w = np.where(use, alpha * T, 0.0)
        out += w[..., None] * colour[g]
        dep += w * z[g]
        T = np.where(use, T * (1 - alpha), T)
    return out + T[..., None] * np.asarray(background), dep, 1 - T


def random_scene(seed: int, n: int = 250, degree: int = 3, spread: float = 1.0) -> GaussianSplats:
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    means = rng.normal(size=(n, 3)) * spread
    scales = np.exp(rng.uniform(-3.5, -1.2, size=(n, 3)))
    return GaussianSplats(means, rng.normal(size=(n, 4)), scales, rng.uniform(0.05, 1.0, n),
                          rng.normal(size=(n, k, 3)) * 0.4)


CAM = Intrinsics(90.0, 95.0, 41.3, 29.8, 83, 61)  # not a multiple of the tile size, principal point off centre


def view(seed: int) -> np.ndarray:
    rng = np.random.default_rng(100 + seed)
    eye = rng.normal(size=3)
    eye = 4.0 * eye / np.linalg.norm(eye)
    return look_at(eye, rng.normal(size=3) * 0.3, up=(0.0, 0.0, 1.0))


# --------------------------------------------------------------------------- the kernel against the reference


@pytest.mark.parametrize("seed,degree", [(0, 0), (1, 1), (2, 2), (3, 3), (4, 3)])
def test_numba_kernel_matches_per_pixel_reference(seed, degree):
    s = random_scene(seed, degree=degree)
    bg = (0.2, 0.5, 0.9)
    T = view(seed)
    m = GaussianMap(s, GaussianRenderConfig(background=bg, backend="numba", depth_alpha_min=0.0))
    r = m.render_full(CAM, T)
    ref_rgb, ref_wdepth, ref_alpha = reference_render(s, CAM, T, bg)
    assert r.rgb.shape == (CAM.height, CAM.width, 3) and r.rgb.dtype == np.float32
    np.testing.assert_allclose(r.alpha, ref_alpha, atol=1e-4)
    np.testing.assert_allclose(r.rgb, np.clip(ref_rgb, 0, 1), atol=1e-4)
    ok = ref_alpha > 1e-3
    np.testing.assert_allclose(r.depth[ok], (ref_wdepth[ok] / ref_alpha[ok]), rtol=1e-4)
    # The scene is not trivial: partly covered, several Gaussians per pixel, the background shows.
    assert 0.2 < (ref_alpha > 0.5).mean() < 0.98
    assert r.n_intersections > r.n_visible > 50


def test_saturating_opaque_scene_stops_at_transmittance_limit():
    """Opaque Gaussians stacked on the axis: compositing must stop early exactly as the reference does."""
    rng = np.random.default_rng(7)
    n = 60
    means = np.column_stack([rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), np.linspace(2, 4, n)])
    s = GaussianSplats(means, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.3), np.full(n, 0.97),
                       rng.uniform(-1, 1, (n, 1, 3)))
    T = np.eye(4)
    r = GaussianMap(s, GaussianRenderConfig(backend="numba")).render_full(CAM, T)
    ref_rgb, _, ref_alpha = reference_render(s, CAM, T, (0, 0, 0))
    np.testing.assert_allclose(r.rgb, np.clip(ref_rgb, 0, 1), atol=1e-4)
    assert ref_alpha.max() > 0.9998  # the 1e-4 stop was reached


def test_pixel_centres_are_opencv():
    """A small round Gaussian whose mean projects to pixel (17, 23) peaks there, symmetrically."""
    K = Intrinsics(100.0, 100.0, 30.2, 20.7, 64, 48)
    u, v, z = 17.0, 23.0, 3.0
    p = np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    s = GaussianSplats(p[None], [[1, 0, 0, 0]], [[0.02, 0.02, 0.02]], [0.9], [[[1.0, 1.0, 1.0]]])
    img = GaussianMap(s).render(K, np.eye(4))[..., 0]
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    assert (ix, iy) == (17, 23)
    assert img[23, 16] == pytest.approx(img[23, 18], abs=1e-6)
    assert img[22, 17] == pytest.approx(img[24, 17], abs=1e-6)
    # A half-pixel shift of the convention would break the symmetry.
    s2 = GaussianSplats((p + [0.5 / K.fx * z, 0, 0])[None], [[1, 0, 0, 0]], [[0.02] * 3], [0.9], [[[1.0] * 3]])
    img2 = GaussianMap(s2).render(K, np.eye(4))[..., 0]
    assert img2[23, 17] == pytest.approx(img2[23, 18], abs=1e-6) and img2[23, 16] < img2[23, 17] - 0.05


def test_depth_of_an_opaque_plane():
    """Dense flat Gaussians on the plane z = 5: the expected depth is 5 everywhere they cover."""
    g = np.linspace(-3, 3, 61)
    X, Y = np.meshgrid(g, g)
    n = X.size
    means = np.column_stack([X.ravel(), Y.ravel(), np.full(n, 5.0)])
    scales = np.column_stack([np.full(n, 0.08), np.full(n, 0.08), np.full(n, 1e-4)])
    s = GaussianSplats(means, np.tile([1.0, 0, 0, 0], (n, 1)), scales, np.full(n, 0.95), np.zeros((n, 1, 3)))
    m = GaussianMap(s)
    d = m.render_depth(CAM, np.eye(4))
    assert np.isfinite(d).all()
    np.testing.assert_allclose(d, 5.0, rtol=1e-4)
    r = m.render_full(CAM, np.eye(4))
    assert r.alpha.min() > 0.995
    # Looking away: nothing is in front, depth is +inf and the image is the background.
    away = look_at(np.zeros(3), np.array([0, 0, -1.0]), up=(0, 1.0, 0))
    r2 = GaussianMap(s, GaussianRenderConfig(background=(0.1, 0.2, 0.3))).render_full(CAM, away)
    assert np.isinf(r2.depth).all() and r2.n_visible == 0
    np.testing.assert_allclose(r2.rgb, np.broadcast_to([0.1, 0.2, 0.3], r2.rgb.shape), atol=1e-6)


def test_bad_inputs_are_typed_errors():
    s = random_scene(0, n=10)
    m = GaussianMap(s)
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(InvalidPoseError):
        m.render(CAM, bad)
    with pytest.raises(InvalidInputError):
        m.render((1, 2, 3), np.eye(4))
    with pytest.raises(InvalidInputError):
        GaussianMap(s, GaussianRenderConfig(background=(2.0, 0, 0)))
    with pytest.raises(InvalidInputError):
        GaussianSplats(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 1, 3)))
    with pytest.raises(InvalidInputError):
        GaussianSplats(np.zeros((2, 3)), [[1, 0, 0, 0]] * 2, [[1, 1, -1]] * 2, [0.5, 0.5], np.zeros((2, 1, 3)))
    with pytest.raises(InvalidInputError):
        GaussianSplats(np.full((2, 3), np.inf), [[1, 0, 0, 0]] * 2, [[1, 1, 1]] * 2, [0.5, 0.5], np.zeros((2, 1, 3)))


def test_threads_give_the_same_image():
    s = random_scene(5, n=400)
    T = view(5)
    a = GaussianMap(s, GaussianRenderConfig(threads=1)).render(CAM, T)
    b = GaussianMap(s, GaussianRenderConfig(threads=2)).render(CAM, T)
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- against gsplat's torch reference

torch = pytest.importorskip("torch")


def _gsplat_impl():
    try:
        from gsplat.cuda import _torch_impl
    except Exception as e:  # gsplat not installed (it is a dev extra)
        pytest.skip(f"gsplat's torch reference is not importable: {e}")
    return _torch_impl


def _kernel_project(s: GaussianSplats, K: Intrinsics, T: np.ndarray):
    n = len(s)
    out = dict(xy=np.zeros((n, 2)), depth=np.zeros(n), conic=np.zeros((n, 3)), rgb=np.zeros((n, 3)),
               box=np.zeros((n, 4), np.int64), n_tiles=np.zeros(n, np.int64))
    kern.preprocess(s.means, s.quats, s.scales, s.opacities, s.sh, s.sh_degree, invert(T), K.fx, K.fy, K.cx, K.cy,
                    K.width, K.height, 0.01, 1e10, 0.3, out["xy"], out["depth"], out["conic"], out["rgb"], out["box"],
                    out["n_tiles"])
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projection_and_covariance_match_gsplat(seed):
    ti = _gsplat_impl()
    s = random_scene(seed, n=300, spread=2.0)  # spread 2: many Gaussians beyond the view, exercising the clamp
    T = view(seed)
    ours = _kernel_project(s, CAM, T)
    t = lambda a: torch.from_numpy(np.asarray(a, np.float64))  # noqa: E731
    covars, _ = ti._quat_scale_to_covar_preci(t(s.quats), t(s.scales), compute_preci=False)
    # The same 3-D covariance as the textbook R S S^T R^T.
    M = quat_to_rotmat(s.quats.astype(np.float64)) * s.scales.astype(np.float64)[:, None, :]
    np.testing.assert_allclose(covars.numpy(), M @ M.transpose(0, 2, 1), rtol=1e-10, atol=1e-14)
    # gsplat's pixel centres are at +0.5: give it the principal point shifted by half a pixel.
    Kg = np.array([[CAM.fx, 0, CAM.cx + 0.5], [0, CAM.fy, CAM.cy + 0.5], [0, 0, 1]])
    radii, means2d, depths, conics, _ = ti._fully_fused_projection(
        t(s.means), covars, t(invert(T))[None], t(Kg)[None], CAM.width, CAM.height, eps2d=0.3)
    valid = (ours["n_tiles"] > 0)
    g_valid = (radii[0] > 0).all(-1).numpy()
    assert valid.sum() > 100 and (valid <= g_valid).all()  # ours culls with a tighter (3-sigma) box
    np.testing.assert_allclose(ours["xy"][valid], means2d[0].numpy()[valid] - 0.5, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours["depth"][valid], depths[0].numpy()[valid], rtol=1e-12)
    g_conic = conics[0].numpy()[valid]
    np.testing.assert_allclose(ours["conic"][valid], g_conic, rtol=1e-7, atol=1e-12)
    # And the reference renderer's projection agrees with both.
    uv, cov2, z, _ = reference_project(s, CAM, T)
    np.testing.assert_allclose(np.linalg.inv(cov2)[valid][:, [0, 0, 1], [0, 1, 1]], g_conic, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colour_matches_gsplat(degree):
    ti = _gsplat_impl()
    s = random_scene(10 + degree, n=300, degree=degree)
    T = view(degree)
    ours = _kernel_project(s, CAM, T)
    valid = ours["n_tiles"] > 0
    dirs = torch.from_numpy(s.means.astype(np.float64) - T[:3, 3])
    g = ti._spherical_harmonics(degree, dirs, torch.from_numpy(s.sh.astype(np.float64)))
    g_rgb = torch.clamp_min(g + 0.5, 0.0).numpy()
    np.testing.assert_allclose(ours["rgb"][valid], g_rgb[valid], rtol=1e-6, atol=1e-6)
    _, _, _, ref = reference_project(s, CAM, T)
    np.testing.assert_allclose(ref, g_rgb, rtol=1e-6, atol=1e-6)


# --------------------------------------------------------------------------- the render as a linear map (colour fit)


@pytest.mark.parametrize("seed", [0, 4])
def test_compositing_weights_reproduce_the_render(seed):
    """render = sum_g w c_g + (1 - sum w) background, with the kernel's own skip and stop rules."""
    s = random_scene(seed, degree=0)
    bg = np.array([0.2, 0.5, 0.9])
    T = view(seed)
    m = GaussianMap(s, GaussianRenderConfig(background=tuple(bg), backend="numba"))
    r = m.render_full(CAM, T)
    pix, gid, w = m.compositing_weights(CAM, T)
    P = CAM.width * CAM.height
    col = np.maximum(0.5 + 0.28209479177387814 * s.sh[:, 0].astype(np.float64), 0.0)
    out = np.zeros((P, 3))
    np.add.at(out, pix, w[:, None] * col[gid])
    sw = np.bincount(pix, w, minlength=P)
    out += (1.0 - sw)[:, None] * bg
    np.testing.assert_allclose(np.clip(out, 0, 1).reshape(r.rgb.shape), r.rgb, atol=1e-5)
    np.testing.assert_allclose(sw.reshape(r.alpha.shape), r.alpha, atol=1e-5)
    assert (w > 0).all() and len(w) > P  # several Gaussians per pixel


def test_colour_fit_recovers_colours_from_renders():
    """Colours scrambled, then fitted to renders of the true colours at a few poses: the renders match again."""
    from verf.maps.gaussians_from_mesh import fit_colours

    s = random_scene(2, degree=0)
    s.opacities[:] = np.clip(s.opacities, 0.3, 1.0)
    bg = (0.3, 0.3, 0.3)
    true = GaussianMap(s, GaussianRenderConfig(background=bg))
    rng = np.random.default_rng(0)
    sh = s.sh.copy()
    sh[:, 0] += rng.normal(0, 0.4, sh[:, 0].shape)
    wrong = GaussianMap(GaussianSplats(s.means, s.quats, s.scales, s.opacities, sh), GaussianRenderConfig(background=bg))
    poses = np.stack([view(k) for k in range(6)])
    fitted, info = fit_colours(wrong, poses, lambda T: true.render(CAM, T), CAM, iterations=300, damp=1e-3)
    fm = GaussianMap(fitted, GaussianRenderConfig(background=bg))
    for k in (0, 3):
        before = np.abs(wrong.render(CAM, poses[k]) - true.render(CAM, poses[k])).mean()
        after = np.abs(fm.render(CAM, poses[k]) - true.render(CAM, poses[k])).mean()
        assert after < 0.2 * before
    assert all(a < 0.3 * b for a, b in zip(info["residual_rms_after"], info["residual_rms_before"]))


def test_view_dependent_fit_lowers_the_error_of_view_dependent_targets():
    """Targets rendered from SH-1 colours, started from their DC only: each pass lowers the error, and the
    fitted SH-1 renders them closely."""
    from verf.maps.gaussians_from_mesh import fit_view_dependent

    s = random_scene(5, degree=1)
    s.opacities[:] = np.clip(s.opacities, 0.3, 1.0)
    bg = (0.3, 0.3, 0.3)
    true = GaussianMap(s, GaussianRenderConfig(background=bg))
    dc = GaussianMap(GaussianSplats(s.means, s.quats, s.scales, s.opacities, s.sh[:, :1]), GaussianRenderConfig(background=bg))
    poses = np.stack([view(k) for k in range(8)])
    fitted, info = fit_view_dependent(dc, poses, lambda T: true.render(CAM, T), CAM, passes=6, damp=1e-3)
    rms = info["residual_rms"]
    assert all(b <= a + 1e-9 for a, b in zip(rms, rms[1:])) and rms[-1] < 0.5 * rms[0]
    assert fitted.sh.shape[1] == 4
