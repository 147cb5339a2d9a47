"""The CPU 3DGS fit: a short fit of the built-in tiny scene's renders, resume, the INRIA .ply it writes, and its
pieces (SSIM gradient, densification, initialisation)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from verf.datasets.base import PosedImages
from verf.maps.gaussian_fit import (
    GaussianFitConfig,
    _Adam,
    _densify,
    fit_gaussians,
    heldout_psnr,
    info_path,
    init_params,
    load_fit_info,
    psnr,
    random_points,
    splats_from_params,
    ssim_and_grad,
    state_path,
)


@pytest.fixture(scope="module")
def tiny() -> PosedImages:
    """The tiny room's mesh-map renders at 96 x 72 as a posed image set, near/far from its depth renders."""
    from verf.scenes import build_scene

    s = build_scene("tiny")
    K = s.intrinsics.scaled(96, 72)
    images = [np.asarray(s.map.render(K, T), np.float32) for T in s.views]
    depths = [s.map.render_depth(K, T) for T in s.views]
    nf = np.array([[np.percentile(d[np.isfinite(d)], 1) * 0.8, np.percentile(d[np.isfinite(d)], 99) * 1.2]
                   for d in depths])
    return PosedImages("tiny", images, [K] * len(images), s.views, "m", near_far=nf)


def small_config(**kw) -> GaussianFitConfig:
    base = dict(minutes=None, steps=120, init_gaussians=800, max_gaussians=6000, max_side=96, downscales=(2, 1),
                downscale_at=(0.3,), sh_degree=1, sh_degree_at=(0.5,), densify_from=0.1, densify_every=20,
                checkpoint_every_s=1e9, threads=2)
    base.update(kw)
    return GaussianFitConfig(**base)


def test_short_fit_improves_on_its_start_and_writes_an_inria_ply(tiny, tmp_path):
    from verf.io import load_map
    from verf.maps.gaussians import GaussianMap

    out = tmp_path / "tiny.ply"
    cfg = small_config()
    first = fit_gaussians(tiny, small_config(steps=60), out, progress=False)
    assert first.steps == 60 and out.is_file() and state_path(out).is_file()
    rep = fit_gaussians(tiny, cfg, out, progress=False, resume=True)
    assert rep.resumed_from_step == 60 and rep.steps == 120
    assert "random points" in rep.init and "near/far" in rep.init
    info = load_fit_info(out)
    assert info["steps"] == 120 and all(i % 8 != 0 for i in info["train_indices"])  # held-out views never trained
    m = load_map(str(out))
    assert isinstance(m, GaussianMap) and len(m) == rep.n_gaussians and m.splats.sh_degree == 1
    header = out.read_bytes()[:2000].decode("ascii", "replace")
    for name in ("f_dc_0", "f_rest_8", "opacity", "scale_2", "rot_3"):
        assert f"property float {name}" in header
    train, held = tiny.train_indices(), tiny.held_out_indices()
    start = splats_from_params(init_params(*random_points(tiny, train, cfg.init_gaussians, np.random.default_rng(0)),
                                           cfg))
    before, after = heldout_psnr(start, tiny, train), heldout_psnr(m.splats, tiny, train)
    assert after > before + 3.0, (before, after)
    assert heldout_psnr(m.splats, tiny, held) > heldout_psnr(start, tiny, held) + 0.5


def test_fit_starts_from_the_capture_points(tiny, tmp_path):
    rng = np.random.default_rng(1)
    pts, cols = random_points(tiny, tiny.train_indices(), 500, rng)
    out = tmp_path / "pts.ply"
    rep = fit_gaussians(tiny, small_config(steps=5, densify_from=1.0), out, progress=False, points=pts,
                        point_colors=cols)
    assert rep.init == "500 of the capture's 3D points" and rep.n_gaussians == 500
    assert json.loads(info_path(out).read_text())["n_gaussians"] == 500


def test_ssim_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(20, 23, 3))
    y = np.clip(x + rng.normal(size=x.shape) * 0.2, 0, 1)
    s, g = ssim_and_grad(x, y)
    assert 0.3 < s < 1.0
    eps = 1e-6
    for idx in [(0, 0, 0), (10, 11, 1), (19, 22, 2), (5, 17, 0)]:
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        fd = (ssim_and_grad(xp, y)[0] - ssim_and_grad(xm, y)[0]) / (2 * eps)
        assert g[idx] == pytest.approx(fd, rel=1e-5, abs=1e-9)
    assert ssim_and_grad(y, y)[0] == pytest.approx(1.0)
    assert psnr(y, y) == float("inf")


def test_densify_clones_small_splits_large_within_budget_and_prunes():
    cfg = small_config(init_gaussians=5, max_gaussians=7, grad_threshold=1e-3, percent_dense=0.1, prune_opacity=0.05)
    n = 5
    p = dict(means=np.zeros((n, 3)), quats=np.tile([1.0, 0, 0, 0], (n, 1)),
             log_scales=np.log([[0.01] * 3, [0.5] * 3, [0.01] * 3, [0.5] * 3, [0.01] * 3]),
             logits=np.array([2.0, 2.0, 2.0, 2.0, -6.0]), sh=np.zeros((n, 4, 3)))
    for i in range(n):
        p["means"][i, 0] = i
    adam = _Adam(p)
    acc = np.array([0.01, 0.02, 0.0, 0.005, 0.0])  # 0, 1, 3 above the threshold; budget room for 2
    cnt = np.ones(n)
    acc2, cnt2 = _densify(adam, acc, cnt, extent=1.0, config=cfg, rng=np.random.default_rng(0))
    m = adam.p["means"]
    # 1 (largest gradient, large) is split into two halves, 0 (small) is cloned, 3 gets no room; 4 is pruned.
    assert len(m) == 6 and len(acc2) == len(cnt2) == 6 and not acc2.any()
    assert sorted(np.round(m[:, 0]).astype(int).tolist()).count(0) == 2
    assert np.sum(np.isclose(np.exp(adam.p["log_scales"]).max(1), 0.5 / 1.6)) == 2  # the halves of 1
    assert np.sum(np.isclose(np.exp(adam.p["log_scales"]).max(1), 0.5)) == 1  # 3, kept as it was
    assert 4 not in np.round(m[:, 0]).astype(int).tolist()
    assert adam.m["means"].shape == m.shape and adam.t["means"].shape == (6,)


def test_config_refuses_no_budget():
    from verf.errors import InvalidInputError

    with pytest.raises(InvalidInputError):
        GaussianFitConfig(minutes=None, steps=None)
    with pytest.raises(InvalidInputError):
        GaussianFitConfig(downscales=(4, 2, 1), downscale_at=(0.5,))


def test_map_fit_command_fits_gaussians_when_auto_sees_a_capture_that_is_not_forward_facing(tiny, tmp_path, capsys):
    """`verf map-fit DIR OUT.ply` on a transforms.json of the tiny room (cameras all around): auto says gaussians
    and why, --steps is the budget, --gaussians.* reach the fit."""
    from verf.cli import main
    from verf.io import load_map, write_image
    from verf.maps.gaussian_fit import choose_representation

    rep, why = choose_representation(tiny)
    assert rep == "gaussians" and "deg" in why
    K = tiny.intrinsics[0]
    frames = []
    (tmp_path / "images").mkdir()
    for i, (img, T) in enumerate(zip(tiny.images, tiny.world_from_cam)):
        write_image(tmp_path / "images" / f"{i:04d}.png", img)
        frames.append({"file_path": f"images/{i:04d}.png", "transform_matrix": (T @ np.diag([1, -1, -1, 1.0])).tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps({
        "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx + 0.5, "cy": K.cy + 0.5, "w": K.width, "h": K.height, "frames": frames}))
    out = tmp_path / "map.ply"
    rc = main(["map-fit", str(tmp_path), str(out), "--steps", "12", "--minutes", "None", "--no-held-out",
               "--gaussians.init-gaussians", "300", "--gaussians.max-side", "48", "--gaussians.sh-degree", "0"])
    err = capsys.readouterr().err
    assert rc == 0 and "representation: gaussians" in err
    assert load_fit_info(out)["steps"] == 12 and len(load_map(str(out))) == 300
    # a path whose ending names another format is refused before the fit: auto's choice, then an explicit one
    # (before the dataset is read), and nothing is written
    for argv, said in ((["map-fit", str(tmp_path), str(tmp_path / "m.pt"), "--steps", "1"],
                        "m.pt: auto chose gaussians (" ),
                       (["map-fit", str(tmp_path / "no-such"), str(tmp_path / "m.ply"), "--representation", "mpi"],
                        "m.ply: --representation mpi writes a .pt or .pth file; name OUT m.pt; for Gaussians")):
        assert main(argv) == 1
        assert said in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists() and not (tmp_path / "m.ply").exists()
    # --resume on another capture's views is refused (the fit records its frames by name), before any step
    other = tmp_path / "other"
    (other / "shots").mkdir(parents=True)
    for i, img in enumerate(tiny.images):
        write_image(other / "shots" / f"shot{i:04d}.png", img)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    for f in meta["frames"]:
        f["file_path"] = f["file_path"].replace("images/", "shots/shot")
    (other / "transforms.json").write_text(json.dumps(meta))
    before = out.read_bytes()
    assert main(["map-fit", str(other), str(out), "--resume", "--steps", "1", "--no-held-out",
                 "--representation", "gaussians"]) == 1
    assert "was fitted on other views than this dataset's training views (0 of" in capsys.readouterr().err
    assert out.read_bytes() == before


def _cuda() -> bool:
    from verf.maps.gaussians import gsplat_cuda_available

    return gsplat_cuda_available()


@pytest.mark.skipif(not _cuda(), reason="needs torch with CUDA and gsplat")
def test_gsplat_backend_fits_and_writes_the_same_kind_of_ply(tiny, tmp_path):
    from verf.io import load_map

    out = tmp_path / "cuda.ply"
    cfg = small_config(steps=300, backend="gsplat", densify_from=0.1, densify_until=0.6, densify_every=50)
    rep = fit_gaussians(tiny, cfg, out, progress=False)
    assert rep.steps == 300 and load_fit_info(out)["steps"] == 300
    m = load_map(str(out))
    train = tiny.train_indices()
    start = splats_from_params(init_params(*random_points(tiny, train, cfg.init_gaussians, np.random.default_rng(0)),
                                           cfg))
    assert heldout_psnr(m.splats, tiny, train) > heldout_psnr(start, tiny, train) + 3.0


def test_gsplat_path_glue_runs_on_the_cpu_with_a_torch_stand_in_for_the_cuda_rasteriser(tiny, tmp_path, monkeypatch):
    """The CUDA path's parameters, optimisers, DefaultStrategy calls and output, with gsplat.rasterization
    replaced by gsplat's pure-torch projection and SH and a dense compositor (no tiles, no early stop)."""
    gsplat = pytest.importorskip("gsplat")  # a dev extra
    ti = pytest.importorskip("gsplat.cuda._torch_impl")
    import torch

    from verf.maps import gaussian_fit as gf

    def fake_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
                           sh_degree=None, backgrounds=None, packed=False, **kw):
        covars, _ = ti._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
        radii, means2d, depths, conics, _ = ti._fully_fused_projection(means, covars, viewmats, Ks, width, height)
        centre = torch.linalg.inv(viewmats[0])[:3, 3]
        rgb = torch.clamp_min(ti._spherical_harmonics(sh_degree, means - centre, colors) + 0.5, 0.0)
        u, v = torch.meshgrid(torch.arange(width) + 0.5, torch.arange(height) + 0.5, indexing="xy")
        T = torch.ones(u.shape)
        img = torch.zeros(u.shape + (3,))
        for g in torch.argsort(depths[0].detach()).tolist():
            if not (radii[0, g] > 0).all():
                continue
            dx, dy = means2d[0, g, 0] - u, means2d[0, g, 1] - v
            c = conics[0, g]
            a = torch.clamp_max(opacities[g] * torch.exp(-0.5 * (c[0] * dx * dx + 2 * c[1] * dx * dy + c[2] * dy * dy)),
                                0.99)
            img = img + (a * T)[..., None] * rgb[g]
            T = T * (1 - a)
        img = img + T[..., None] * backgrounds[0]
        info = {"means2d": means2d, "radii": radii, "width": width, "height": height, "n_cameras": 1,
                "gaussian_ids": None}
        return img[None], (1 - T)[None, ..., None], info

    monkeypatch.setattr(gsplat, "rasterization", fake_rasterization)
    monkeypatch.setattr(gf, "_use_gsplat", lambda config: True)
    real = gf._fit_gsplat
    monkeypatch.setattr(gf, "_fit_gsplat", lambda *a, **k: real(*a, **k, device="cpu"))
    out = tmp_path / "glue.ply"
    cfg = small_config(steps=25, init_gaussians=80, max_side=24, backend="gsplat", densify_from=0.2,
                       densify_until=0.9, densify_every=10, grad_threshold=1e-5)
    rep = fit_gaussians(tiny, cfg, out, progress=False)
    assert rep.steps == 25 and np.isfinite(rep.train_psnr)
    assert rep.n_gaussians != 80  # the strategy cloned, split or pruned
    from verf.io import load_map

    assert len(load_map(str(out))) == rep.n_gaussians == len(np.load(state_path(out))["p_means"])
    assert load_fit_info(out)["steps"] == 25
