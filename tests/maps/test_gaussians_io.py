"""Gaussian-splat files: INRIA .ply and .splat round trips, bad files, the real files, the map registry."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.errors import MapLoadError
from verf.io import load_map
from verf.maps import detect_map_format, load_map_file
from verf.maps.gaussians import (GaussianMap, GaussianRenderConfig, GaussianSplats, load_ply, load_splat, save_ply, save_splat)
from verf.poses import look_at


def small_splats(n=50, degree=3, seed=0) -> GaussianSplats:
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    return GaussianSplats(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), np.exp(rng.uniform(-3, -1, (n, 3))),
                          rng.uniform(0.05, 0.95, n), rng.normal(size=(n, k, 3)) * 0.3)


def write_inria_ply(path: Path, s: GaussianSplats, byte_order="<", text=False, drop=(), nan_row=None):
    """An INRIA-layout PLY written with plyfile (the same library the reference trainer uses)."""
    from plyfile import PlyData, PlyElement

    n, k = len(s), s.sh.shape[1] - 1
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(3 * k)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    rest = s.sh[:, 1:].transpose(0, 2, 1).reshape(n, 3 * k)  # channel-major, as the reference trainer
    logit = np.log(s.opacities / (1 - s.opacities))
    cols = np.concatenate([s.means, np.zeros((n, 3)), s.sh[:, 0], rest, logit[:, None], np.log(s.scales),
                           s.quats * 3.0], axis=1)  # quaternions stored unnormalised
    if nan_row is not None:
        cols[nan_row, 0] = np.nan
    keep = [i for i, nm in enumerate(names) if nm not in drop]
    arr = np.empty(n, dtype=[(names[i], "f4") for i in keep])
    for i in keep:
        arr[names[i]] = cols[:, i]
    PlyData([PlyElement.describe(arr, "vertex")], text=text, byte_order=byte_order).write(str(path))


def assert_same(a: GaussianSplats, b: GaussianSplats, atol=1e-5):
    np.testing.assert_allclose(a.means, b.means, atol=atol)
    np.testing.assert_allclose(a.scales, b.scales, rtol=1e-5)
    np.testing.assert_allclose(a.opacities, b.opacities, atol=1e-5)
    np.testing.assert_allclose(np.abs((a.quats * b.quats).sum(1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(a.sh, b.sh, atol=atol)


@pytest.mark.parametrize("byte_order,text", [("<", False), (">", False), ("=", True)])
def test_inria_ply_loads_in_every_encoding(tmp_path, byte_order, text):
    s = small_splats()
    p = tmp_path / "point_cloud.ply"
    write_inria_ply(p, s, byte_order=byte_order, text=text)
    got = load_ply(p)
    assert len(got) == 50 and got.sh_degree == 3
    assert_same(got, s)
    np.testing.assert_allclose(np.linalg.norm(got.quats, axis=1), 1.0, atol=1e-6)


def test_save_ply_round_trip_and_sh_layout(tmp_path):
    s = small_splats(degree=2)
    p = tmp_path / "m.ply"
    save_ply(s, p)
    assert_same(load_ply(p), s)
    # The SH rest is channel-major in the file: f_rest_0.. are R's coefficients 1..K-1.
    from plyfile import PlyData

    v = PlyData.read(str(p))["vertex"]
    np.testing.assert_allclose(v["f_rest_0"], s.sh[:, 1, 0], atol=1e-6)
    np.testing.assert_allclose(v["f_rest_8"], s.sh[:, 1, 1], atol=1e-6)  # 8 = (K - 1) for degree 2: G starts


def test_splat_round_trip(tmp_path):
    s = small_splats(degree=0)
    p = tmp_path / "m.splat"
    save_splat(s, p)
    assert p.stat().st_size == 32 * len(s)
    got = load_splat(p)
    np.testing.assert_allclose(got.means, s.means, atol=1e-6)
    np.testing.assert_allclose(got.scales, s.scales, rtol=1e-6)
    np.testing.assert_allclose(got.opacities, s.opacities, atol=1 / 255)
    np.testing.assert_allclose(got.rgb_dc, s.rgb_dc, atol=1 / 255)
    assert np.abs((got.quats * s.quats).sum(1)).min() > 0.99  # 8-bit quaternions


def test_bad_ply_files_are_typed_errors(tmp_path):
    s = small_splats()
    good = tmp_path / "good.ply"
    write_inria_ply(good, s)
    raw = good.read_bytes()
    (tmp_path / "trunc.ply").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(MapLoadError, match="truncated"):
        load_ply(tmp_path / "trunc.ply")
    write_inria_ply(tmp_path / "noop.ply", s, drop=("opacity",))
    with pytest.raises(MapLoadError, match="missing PLY properties.*opacity"):
        load_ply(tmp_path / "noop.ply")
    write_inria_ply(tmp_path / "nan.ply", s, nan_row=3)
    with pytest.raises(MapLoadError, match="NaN or inf"):
        load_ply(tmp_path / "nan.ply")
    assert len(load_ply(tmp_path / "nan.ply", drop_nonfinite=True)) == len(s) - 1
    # A header claiming 10^9 Gaussians is refused before anything is allocated.
    huge = raw.replace(b"element vertex 50", b"element vertex 1000000000", 1)
    (tmp_path / "huge.ply").write_bytes(huge)
    with pytest.raises(MapLoadError, match="1,000,000,000"):
        load_ply(tmp_path / "huge.ply")
    zero = raw.replace(b"element vertex 50", b"element vertex 0", 1)
    (tmp_path / "zero.ply").write_bytes(zero)
    with pytest.raises(MapLoadError, match="zero Gaussians"):
        load_ply(tmp_path / "zero.ply")
    (tmp_path / "notply.ply").write_bytes(b"solid ascii stl\n")
    with pytest.raises(MapLoadError):
        load_map(str(tmp_path / "notply.ply"))
    # The huge claim is refused quickly even without a limit from the file size (ASCII).
    write_inria_ply(tmp_path / "a.ply", s, text=True)
    t = (tmp_path / "a.ply").read_bytes().replace(b"element vertex 50", b"element vertex 1000000000", 1)
    (tmp_path / "ahuge.ply").write_bytes(t)
    with pytest.raises(MapLoadError):
        load_ply(tmp_path / "ahuge.ply", max_gaussians=10**10)


def test_bad_splat_files(tmp_path):
    (tmp_path / "empty.splat").write_bytes(b"")
    with pytest.raises(MapLoadError, match="empty"):
        load_splat(tmp_path / "empty.splat")
    (tmp_path / "odd.splat").write_bytes(b"\0" * 33)
    with pytest.raises(MapLoadError, match="32-byte"):
        load_map(str(tmp_path / "odd.splat"))
    with pytest.raises(MapLoadError, match="not found"):
        load_map(str(tmp_path / "missing.ply"))


def test_registry_uses_content_and_suffix(tmp_path):
    s = small_splats()
    save_ply(s, tmp_path / "m.ply")
    save_splat(s, tmp_path / "m.splat")
    assert detect_map_format(tmp_path / "m.ply").name == "gaussians-ply"
    assert detect_map_format(tmp_path / "m.splat").name == "gaussians-splat"
    # A PLY saved under a wrong suffix is still found by its magic bytes.
    (tmp_path / "m.bin").write_bytes((tmp_path / "m.ply").read_bytes())
    assert detect_map_format(tmp_path / "m.bin").name == "gaussians-ply"
    assert isinstance(load_map_file(tmp_path / "m.bin"), GaussianMap)
    (tmp_path / "m.xyz").write_text("hello")
    with pytest.raises(MapLoadError, match="unknown map format"):
        load_map(str(tmp_path / "m.xyz"))
    # A mesh map .npz is told from a .pt by its zip members, whatever its name.
    from verf.maps.mesh import MeshMap, TexturedMesh, save_mesh

    mesh = TexturedMesh(np.eye(3), np.array([[0, 1, 2]]), np.full((1, 3), 0.5), np.zeros((8, 8, 3)))
    save_mesh(mesh, tmp_path / "mesh.npz")
    assert detect_map_format(tmp_path / "mesh.npz").name == "mesh"
    assert isinstance(load_map(str(tmp_path / "mesh.npz")), MeshMap)


# --------------------------------------------------------------------------- the real files


def shared_data_dir():
    """../shared/data beside the checkout (or $VERF_SHARED_DATA); None when absent (tests skip)."""
    import os

    env = os.environ.get("VERF_SHARED_DATA")
    p = Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"
    return p if p.is_dir() else None


REAL = shared_data_dir()
GS = None if REAL is None else REAL / "gaussian_splatting"
needs_real = pytest.mark.skipif(GS is None or not (GS / "point_cloud_iter7000.ply").is_file(),
                                reason="shared data (gaussian_splatting/) not present")
K = Intrinsics(300.0, 300.0, 125.3, 94.1, 252, 189)


def ring_views(s: GaussianSplats, radius: float, n: int = 4) -> list[np.ndarray]:
    c = np.median(s.means.astype(np.float64), axis=0)
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(look_at(c + radius * np.array([np.sin(a), 0.0, -np.cos(a)]), c, up=(0.0, -1.0, 0.0)))
    return out


@needs_real
@pytest.mark.parametrize("name,count,degree", [("point_cloud_iter7000.ply", 9080, 3), ("model.splat", 22764, 0)])
def test_real_files_load_and_render_plausibly(name, count, degree):
    m = load_map(str(GS / name))
    assert isinstance(m, GaussianMap) and len(m) == count and m.splats.sh_degree == degree
    c = np.median(m.splats.means, axis=0)
    assert np.allclose(c, [21, -27 if degree == 3 else -48, 334 if degree == 3 else 421], atol=5)
    for T in ring_views(m.splats, 500.0):
        r = m.render_full(K, T)
        assert np.isfinite(r.rgb).all() and r.rgb.min() >= 0 and r.rgb.max() <= 1
        assert (r.alpha > 0.5).mean() > 0.9  # the views from around the centroid are covered
        assert 0.3 < r.rgb.mean() < 0.85 and r.rgb.std() > 0.03  # an indoor scene, not flat, not saturated
        finite = np.isfinite(r.depth)
        assert finite.mean() > 0.9 and (r.depth[finite] > 0).all()


@needs_real
def test_cli_check_with_a_real_ply(tmp_path):
    """`verf check IMAGE POSE INTRINSICS EPS map.ply` runs end to end on the real file."""
    m = load_map(str(GS / "point_cloud_iter7000.ply"))
    T = ring_views(m.splats, 500.0)[0]
    from verf.io import write_image

    write_image(tmp_path / "photo.png", m.render(K, T))
    E = T.copy()
    E[:3, 3] += [3.0, 0.0, 0.0]
    (tmp_path / "pose.json").write_text(json.dumps({"world_from_cam": E.tolist()}))
    (tmp_path / "K.json").write_text(json.dumps(K.to_dict()))
    exe = Path(sys.executable).parent / "verf"
    out = subprocess.run([str(exe), "check", str(tmp_path / "photo.png"), str(tmp_path / "pose.json"),
                          str(tmp_path / "K.json"), "20", str(GS / "point_cloud_iter7000.ply"), "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode in (0, 2), out.stderr[-2000:]
    assert "confidence" in out.stdout


def test_mesh_to_splats_covers_the_mesh_with_its_colours():
    """A textured plane converted to flat Gaussians renders like the mesh: covered, same depth, same mean colour."""
    from verf.maps.gaussians_from_mesh import MeshToSplatsConfig, mesh_to_splats
    from verf.maps.mesh import MeshMap, TexturedMesh
    from verf.scenes.textures import detail_texture

    V = np.array([[-1.0, -1.0, 3.0], [1.0, -1.0, 3.0], [1.0, 1.0, 3.5], [-1.0, 1.0, 3.5]])
    mesh = TexturedMesh(V, np.array([[0, 1, 2], [0, 2, 3]]), np.full((2, 3), 0.6), detail_texture(64, np.random.default_rng(0)))
    mm = MeshMap(mesh)
    K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    cfg = MeshToSplatsConfig(pixels_per_gaussian=2.0, min_spacing=0.01, max_spacing=0.2)
    s = mesh_to_splats(mm, np.eye(4)[None], K, cfg)
    assert 300 < len(s) < 100_000  # spacing 2 px at 3 m: 0.08 m over 2 x 2 m
    # Every Gaussian lies on the plane and is flat along its normal.
    n = np.cross(V[1] - V[0], V[2] - V[0])
    n /= np.linalg.norm(n)
    np.testing.assert_allclose((s.means - V[0]) @ n, 0.0, atol=1e-5)
    assert (s.scales.min(1) < 0.1 * s.scales.max(1)).all()
    gm = GaussianMap(s, GaussianRenderConfig(background=mesh.background))
    r = gm.render_full(K, np.eye(4))
    d_mesh = mm.render_depth(K, np.eye(4))
    inside = np.isfinite(d_mesh)
    inner = inside & np.roll(inside, 3, 0) & np.roll(inside, -3, 0) & np.roll(inside, 3, 1) & np.roll(inside, -3, 1)
    assert r.alpha[inner].min() > 0.99
    np.testing.assert_allclose(r.depth[inner], d_mesh[inner], rtol=0.01)
    rgb_mesh = mm.render(K, np.eye(4))
    assert np.abs(r.rgb[inner].mean(0) - rgb_mesh[inner].mean(0)).max() < 0.03
