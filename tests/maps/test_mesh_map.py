import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.errors import MapLoadError
from verf.maps.mesh import MeshMap, TexturedMesh, load_mesh, save_mesh
from verf.poses import look_at
from verf.scenes.textures import detail_texture


def plane_mesh(normal_tilt: float = 0.4, z0: float = 3.0) -> TexturedMesh:
    """A big plane z = z0 + tilt * x, seen by a camera at the origin looking along +z."""
    s = 50.0
    xy = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    V = np.column_stack([xy, z0 + normal_tilt * xy[:, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    tex = detail_texture(64, np.random.default_rng(0))
    return TexturedMesh(V, F, np.full((2, 3), 0.5), tex)


CAM = Intrinsics(300.0, 310.0, 61.3, 47.8, 128, 96)
EYE = np.eye(4)  # OpenCV camera at the origin looking along world +z


def test_depth_is_exact_and_pixel_centres_follow_opencv():
    tilt, z0 = 0.4, 3.0
    depth = MeshMap(plane_mesh(tilt, z0)).render_depth(CAM, EYE)
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    x = (u - CAM.cx) / CAM.fx
    # Ray (x, y, 1) * d meets z = z0 + tilt * x d  ->  d = z0 / (1 - tilt x).
    expected = z0 / (1 - tilt * x)
    np.testing.assert_allclose(depth, expected, rtol=2e-5)
    # A half-pixel shift of the pixel grid would be visible: it changes depth by ~tilt*z0/(2 fx) relatively.
    shifted = z0 / (1 - tilt * (x + 0.5 / CAM.fx))
    assert np.abs(depth - shifted).max() > 10 * np.abs(depth - expected).max()


def test_render_contract_and_misses():
    m = MeshMap(plane_mesh())
    img = m.render(CAM, EYE)
    assert img.shape == (96, 128, 3) and img.dtype == np.float32
    assert 0.0 <= img.min() and img.max() <= 1.0
    back = m.render(CAM, look_at([0, 0, 0], [0, 0, -1.0], up=(0, 1.0, 0)))  # looking away: all sky
    np.testing.assert_allclose(back, np.broadcast_to(np.float32(m.mesh.background), back.shape), atol=1e-6)
    assert np.isinf(m.render_depth(CAM, look_at([0, 0, 0], [0, 0, -1.0], up=(0, 1.0, 0)))).all()


def test_save_load_round_trip(tmp_path):
    m = plane_mesh()
    save_mesh(m, tmp_path / "m.npz")
    again = load_mesh(tmp_path / "m.npz")
    a, b = MeshMap(m).render(CAM, EYE), MeshMap(again).render(CAM, EYE)
    np.testing.assert_allclose(a, b, atol=2e-3)  # texture is stored as float16


def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(MapLoadError, match="not found"):
        load_mesh(tmp_path / "nope.npz")
    save_mesh(plane_mesh(), tmp_path / "m.npz")
    data = (tmp_path / "m.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(MapLoadError, match="truncated or corrupt"):
        load_mesh(tmp_path / "cut.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(MapLoadError, match="not a verf mesh map"):
        load_mesh(tmp_path / "other.npz")


# --- issue 7, fuzz root cause 8: mesh contents are validated at load and at construction ---------------------------


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(dst, **arrays)


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(layers=np.array([[0.0, 1.0, 0.0, 0.0, 0.0]])), "texels_per_unit"),
        (dict(layers=np.array([[np.inf, 1.0, 0.0, 0.0, 0.0]])), "NaN or infinite"),
        (dict(layers=np.array([[1.0, 1.0, 0.0, 0.0]])), r"\(L, 5\)"),
        (dict(texture=np.zeros((0, 0, 3), np.float16)), "square"),
        (dict(texture=np.zeros((8, 8, 4), np.float16)), "square"),
        (dict(texture=np.zeros((8, 6, 3), np.float16)), "square"),
        (dict(background=np.array([0.5, 0.5])), "background"),
        (dict(background=np.array([0.5, 0.5, 3.0])), "background"),
        (dict(face_texture_offset=np.zeros((2, 3))), "face_texture_offset"),
        (dict(face_texture_offset=np.zeros((5, 2))), "face_texture_offset"),
        (dict(face_albedo=np.zeros((3, 3))), "face_albedo"),
        (dict(face_albedo=np.zeros(6)), "face_albedo"),
        (dict(vertices=np.full((4, 3), np.nan)), "vertices"),
        (dict(faces=np.array([[0, 1, 9], [0, 2, 3]])), "do not exist"),
        (dict(faces=np.array([[0, 1, 2.5], [0, 2, 3]])), "integer"),
        (dict(light_dir=np.zeros(3)), "light_dir"),
        (dict(ambient=np.array([0.1, 0.2])), "ambient"),
        (dict(ambient=np.array(7.0)), "ambient"),
        (dict(texture_contrast=np.array("x")), "texture_contrast"),
        (dict(name=np.array(3.0)), "name"),
    ],
)
def test_invalid_contents_are_refused_at_load(tmp_path, changes, match):
    save_mesh(plane_mesh(), tmp_path / "m.npz")
    _rewrite(tmp_path / "m.npz", tmp_path / "bad.npz", **changes)
    with pytest.raises(MapLoadError, match=match):
        load_mesh(tmp_path / "bad.npz")


def test_a_map_without_texture_layers_loads_and_renders(tmp_path):
    """Zero layers is a valid map (flat albedo); the renderer got a 1-D layer table from it (a numba TypingError)."""
    save_mesh(plane_mesh(), tmp_path / "m.npz")
    _rewrite(tmp_path / "m.npz", tmp_path / "flat.npz", layers=np.zeros((0, 5)))
    m = load_mesh(tmp_path / "flat.npz")
    assert len(m.layers) == 0
    img = MeshMap(m).render(CAM, EYE)
    assert img.shape == (CAM.height, CAM.width, 3) and np.all(np.isfinite(img))


def test_missing_field_is_named(tmp_path):
    save_mesh(plane_mesh(), tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "background"}
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(MapLoadError, match="lacks background"):
        load_mesh(tmp_path / "bad.npz")


def test_invalid_contents_are_refused_at_construction():
    from verf.errors import InvalidInputError
    from verf.maps.mesh import TextureLayer

    m = plane_mesh()
    ok = dict(vertices=m.vertices, faces=m.faces, face_albedo=m.face_albedo, texture=m.texture)
    for kw, match in [
        (dict(layers=(TextureLayer(0.0),)), "texels_per_unit"),
        (dict(layers=(TextureLayer("200"),)), "real number"),
        (dict(background=(0.5, 0.5)), "background"),
        (dict(face_albedo=np.zeros((2, 3), complex)), "real numbers"),
        (dict(texture=np.zeros((8, 8, 4))), "square"),
    ]:
        with pytest.raises(InvalidInputError, match=match):
            TexturedMesh(**(ok | kw))
    with pytest.raises(InvalidInputError, match="TexturedMesh"):
        MeshMap("not a mesh")


def test_ray_cache_is_bounded_lru():
    from verf.maps.mesh import RAY_CACHE_SIZE

    m = MeshMap(plane_mesh())
    cams = [Intrinsics(300.0 + i, 310.0, 31.3, 23.8, 64, 48) for i in range(3 * RAY_CACHE_SIZE)]
    m.render(cams[0], EYE)
    for K in cams[1:]:
        m.render(K, EYE)
        m.render(cams[0], EYE)  # the most recently used one stays
    assert len(m._ray_cache) == RAY_CACHE_SIZE
    assert cams[0] in m._ray_cache and cams[1] not in m._ray_cache
    # A cached ray grid gives the same render as a fresh one.
    np.testing.assert_array_equal(m.render(cams[-1], EYE), MeshMap(plane_mesh()).render(cams[-1], EYE))


def test_render_with_depth_is_render_and_render_depth_from_one_cast():
    m = MeshMap(plane_mesh())
    rgb, depth = m.render_with_depth(CAM, EYE)
    assert np.array_equal(rgb, m.render(CAM, EYE)) and np.array_equal(depth, m.render_depth(CAM, EYE))
