"""The backward pass of the numba splat rasteriser: against central finite differences (float64) and against
torch.autograd through gsplat's pure-torch projection and SH functions with a dense torch compositor."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from verf.camera import Intrinsics  # noqa: E402
from verf.maps import _splat_backward as sb  # noqa: E402
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats  # noqa: E402
from verf.poses import invert, look_at  # noqa: E402

K = Intrinsics(30.0, 32.0, 15.3, 11.7, 32, 24)  # two tiles by two, cut; principal point off centre
BG = (0.2, 0.5, 0.9)
NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh")


def scene(seed: int, n: int = 30, degree: int = 3, spread: float = 0.7):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(n, 3)) * spread, rng.normal(size=(n, 4)), rng.uniform(-2.5, -1.0, size=(n, 3)),
            rng.uniform(-2.0, 3.0, size=n), rng.normal(size=(n, (degree + 1) ** 2, 3)) * 0.4]


def camera(seed: int) -> sb.Camera:
    rng = np.random.default_rng(50 + seed)
    eye = rng.normal(size=3)
    eye = 3.5 * eye / np.linalg.norm(eye)
    return sb.Camera.from_intrinsics(K, look_at(eye, rng.normal(size=3) * 0.2, up=(0.0, 0.0, 1.0)))


def analytic(params, degree, cam, weights, chunks=2):
    tp = [torch.tensor(p, requires_grad=True) for p in params]
    r = sb.render(*tp, degree, cam, BG, chunks=chunks)
    (r.image * torch.from_numpy(weights)).sum().backward()
    return r, [t.grad.numpy().copy() for t in tp]


def loss_value(params, degree, cam, weights) -> float:
    with torch.no_grad():
        r = sb.render(*[torch.from_numpy(p) for p in params], degree, cam, BG)
    return float((r.image.numpy() * weights).sum())


def check_finite_differences(params, degree, cam, per_group=40, seed=0, eps=1e-6):
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(cam.height, cam.width, 3))
    _, grads = analytic(params, degree, cam, weights)
    errors = {}
    for k, (name, p) in enumerate(zip(NAMES, params)):
        flat = rng.choice(p.size, size=min(per_group, p.size), replace=False)
        fd, an = [], []
        for f in flat:
            idx = np.unravel_index(f, p.shape)
            plus = [q.copy() for q in params]
            minus = [q.copy() for q in params]
            plus[k][idx] += eps
            minus[k][idx] -= eps
            fd.append((loss_value(plus, degree, cam, weights) - loss_value(minus, degree, cam, weights)) / (2 * eps))
            an.append(grads[k][idx])
        fd, an = np.array(fd), np.array(an)
        assert np.linalg.norm(fd) > 1e-3, f"{name}: the sampled gradients are all ~0, the test scene is degenerate"
        errors[name] = float(np.linalg.norm(an - fd) / np.linalg.norm(fd))
    return errors


@pytest.mark.parametrize("seed,degree", [(0, 3), (1, 0), (2, 1)])
def test_gradients_match_central_finite_differences(seed, degree):
    params = scene(seed, degree=degree)
    cam = camera(seed)
    errors = check_finite_differences(params, degree, cam, seed=seed)
    assert all(e <= 1e-3 for e in errors.values()), errors


def test_gradients_through_the_transmittance_stop_and_the_opacity_clamp():
    """Opaque Gaussians stacked along the view axis: pixels stop at T < 1e-4 and alpha hits the 0.99 clamp."""
    rng = np.random.default_rng(7)
    n = 24
    means = np.column_stack([rng.normal(0, 0.08, n), rng.normal(0, 0.08, n), np.linspace(2.0, 3.0, n)])
    params = [means, rng.normal(size=(n, 4)), np.log(rng.uniform(0.15, 0.3, size=(n, 3))),
              rng.uniform(2.0, 6.0, n), rng.normal(size=(n, 4, 3)) * 0.4]
    cam = sb.Camera.from_intrinsics(K, np.eye(4))
    with torch.no_grad():
        r = sb.render(*[torch.from_numpy(p) for p in params], 1, cam, BG)
    assert r.alpha.max() > 0.9998  # T near 1e-4 under 24 opaque layers: the stop was reached
    assert (1 / (1 + np.exp(-params[3])) * 1.0 > 0.99).any()  # some Gaussians saturate at their centre
    errors = check_finite_differences(params, 1, cam, seed=3)
    assert all(e <= 1e-3 for e in errors.values()), errors


def test_training_render_is_the_map_render():
    """The differentiable render is the image GaussianMap renders (same kernel rules), float32 aside."""
    params = scene(4, n=50)
    means, quats, ls, ol, sh = params
    cam = camera(4)
    s = GaussianSplats(means, quats, np.exp(ls), 1 / (1 + np.exp(-ol)), sh)
    world_from_cam = invert(cam.cam_from_world)
    ref = GaussianMap(s, GaussianRenderConfig(background=BG, backend="numba")).render_full(K, world_from_cam)
    p32 = [s.means, s.quats, np.log(s.scales), np.log(s.opacities / (1 - s.opacities)), s.sh]
    with torch.no_grad():
        r = sb.render(*[torch.from_numpy(np.asarray(p, np.float64)) for p in p32], 3, cam, BG)
    np.testing.assert_allclose(np.clip(r.image.numpy(), 0, 1), ref.rgb, atol=2e-5)
    np.testing.assert_allclose(r.alpha, ref.alpha, atol=2e-5)
    assert 0.1 < r.alpha.mean() < 0.95


def test_thread_count_does_not_change_the_gradients():
    import numba

    params = scene(5, n=40)
    cam = camera(5)
    w = np.random.default_rng(0).normal(size=(cam.height, cam.width, 3))
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        _, g1 = analytic(params, 3, cam, w)
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        _, g2 = analytic(params, 3, cam, w)
    finally:
        numba.set_num_threads(old)
    for a, b in zip(g1, g2):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- against gsplat's torch functions


def _gsplat_impl():
    try:
        from gsplat.cuda import _torch_impl
    except Exception as e:  # gsplat is a dev extra
        pytest.skip(f"gsplat's torch reference is not importable: {e}")
    return _torch_impl


def gsplat_render(tp, degree, cam: sb.Camera, near=0.01):
    """gsplat's projection, covariance and SH in torch, composited densely per pixel in depth order with the
    reference rules (3 sigma, alpha >= 1/255, clamp 0.99, stop before T < 1e-4; the rules' decisions are
    piecewise constant, so they are taken without gradient). gsplat's pixel centres are at +0.5."""
    ti = _gsplat_impl()
    means, quats, ls, ol, sh = tp
    covars, _ = ti._quat_scale_to_covar_preci(quats, torch.exp(ls), compute_preci=False)
    Kg = torch.tensor([[cam.fx, 0, cam.cx + 0.5], [0, cam.fy, cam.cy + 0.5], [0, 0, 1]], dtype=torch.float64)
    view = torch.from_numpy(cam.cam_from_world)
    _, means2d, depths, conics, _ = ti._fully_fused_projection(means, covars, view[None], Kg[None], cam.width,
                                                               cam.height, eps2d=0.3)
    xy, conic, z = means2d[0] - 0.5, conics[0], depths[0]
    centre = torch.from_numpy(invert(cam.cam_from_world)[:3, 3])
    colour = torch.clamp_min(ti._spherical_harmonics(degree, means - centre, sh) + 0.5, 0.0)
    opac = torch.sigmoid(ol)
    u, v = torch.meshgrid(torch.arange(cam.width, dtype=torch.float64), torch.arange(cam.height, dtype=torch.float64),
                          indexing="xy")
    T = torch.ones(u.shape, dtype=torch.float64)
    out = torch.zeros(u.shape + (3,), dtype=torch.float64)
    done = torch.zeros(u.shape, dtype=torch.bool)
    for g in torch.argsort(z.detach(), stable=True).tolist():
        if not z[g] > near:
            continue
        dx, dy = xy[g, 0] - u, xy[g, 1] - v
        m2 = conic[g, 0] * dx * dx + 2 * conic[g, 1] * dx * dy + conic[g, 2] * dy * dy
        alpha = torch.clamp_max(opac[g] * torch.exp(-0.5 * m2), 0.99)
        with torch.no_grad():
            use = ~done & (m2 <= 9.0) & (alpha >= 1 / 255)
            stop = use & (T * (1 - alpha) < 1e-4)
            done |= stop
            use &= ~stop
        a = torch.where(use, alpha, torch.zeros_like(alpha))
        out = out + (a * T)[..., None] * colour[g]
        T = T * (1 - a)
    return out + T[..., None] * torch.tensor(BG, dtype=torch.float64)


@pytest.mark.parametrize("seed,degree", [(0, 3), (3, 2)])
def test_gradients_match_autograd_through_gsplat_torch_functions(seed, degree):
    params = scene(10 + seed, n=40, degree=degree, spread=1.2)  # spread: some beyond the view (Jacobian clamp)
    cam = camera(seed)
    w = np.random.default_rng(seed).normal(size=(cam.height, cam.width, 3))
    r, ours = analytic(params, degree, cam, w)
    tp = [torch.tensor(p, requires_grad=True) for p in params]
    img = gsplat_render(tp, degree, cam)
    np.testing.assert_allclose(r.image.detach().numpy(), img.detach().numpy(), atol=1e-9)
    (img * torch.from_numpy(w)).sum().backward()
    for name, a, t in zip(NAMES, ours, tp):
        ref = t.grad.numpy()
        assert np.linalg.norm(ref) > 1e-3, name
        rel = np.linalg.norm(a - ref) / np.linalg.norm(ref)
        assert rel <= 1e-3, (name, rel)
        np.testing.assert_allclose(a, ref, atol=1e-3 * np.abs(ref).max())


def test_numpy_api_gives_the_torch_gradients():
    params = scene(6, n=30, degree=2)
    cam = camera(6)
    w = np.random.default_rng(1).normal(size=(cam.height, cam.width, 3))
    r, grads = analytic(params, 2, cam, w)
    img, out, state = sb.forward(*params, 2, cam, BG)
    np.testing.assert_array_equal(img, r.image.detach().numpy())
    for a, b in zip(sb.backward(state, w), grads):
        np.testing.assert_array_equal(a, b)
    assert out.xy_grad.shape == (30, 2) and out.visible.sum() > 10 and (out.radii[out.visible] > 0).all()
