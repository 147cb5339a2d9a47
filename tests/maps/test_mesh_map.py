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
