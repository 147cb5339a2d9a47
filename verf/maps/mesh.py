"""A textured triangle-mesh map, ray cast with Intel Embree (``embreex``).

Why Embree: it installs from PyPI as a wheel, needs no display or GPU, and casts a
504x378 image in about 25 ms on one core here; it returns the triangle and the
barycentric hit directly, so the render is exact (no rasterisation approximations).
open3d's ray caster was faster (18 ms) but needs a system library (libusb) that a
clean machine lacks; OpenCV 5's ``triangleRasterize`` only shades vertex colours.

Texture is attached to the world surface: each face projects its hit point onto
one world plane (its dominant normal axis) and samples a tiling texture at
several scales ("layers"). A layer whose texels are smaller than the pixel
footprint fades to its mean, like mip-mapping, so far surfaces do not alias.
Shading is Lambertian with one fixed world light, so the scene looks the same
from every pose, as a static real scene does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from verf.camera import Intrinsics, pixel_grid
from verf.errors import InvalidInputError, MapLoadError
from verf.poses import check_pose


@dataclass(frozen=True)
class TextureLayer:
    """One scale of the surface texture."""

    texels_per_unit: float
    """Texture samples per world unit (e.g. per metre)."""
    weight: float = 1.0
    """Contrast of this layer."""
    offset: tuple[float, float] = (0.0, 0.0)
    """Texel offset, so layers of the same tile do not line up."""
    rotation_deg: float = 0.0
    """Rotation of the texture coordinates, again to decorrelate layers."""


@dataclass
class TexturedMesh:
    """Geometry and appearance of a static scene, in world units."""

    vertices: np.ndarray  # (V, 3) float64, world
    faces: np.ndarray  # (F, 3) int, counter-clockwise is irrelevant (no culling)
    face_albedo: np.ndarray  # (F, 3) float32 in [0, 1], base colour of each face
    texture: np.ndarray  # (T, T, 3) float32, zero-mean tiling detail texture
    layers: tuple[TextureLayer, ...] = (TextureLayer(200.0),)
    face_texture_offset: np.ndarray | None = None  # (F, 2) texel offsets per face (decorrelates objects)
    light_dir: tuple[float, float, float] = (0.3, -0.4, 0.85)
    """Direction towards the light, world."""
    ambient: float = 0.45
    background: tuple[float, float, float] = (0.55, 0.65, 0.8)
    """Colour of rays that hit nothing (sky)."""
    texture_contrast: float = 1.0
    name: str = "mesh"

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise InvalidInputError(f"vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise InvalidInputError(f"faces must be (F, 3) with F >= 1, got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise InvalidInputError("faces index vertices that do not exist")
        self.face_albedo = np.asarray(self.face_albedo, dtype=np.float32).reshape(len(self.faces), 3)
        self.texture = np.asarray(self.texture, dtype=np.float32)
        if self.face_texture_offset is None:
            self.face_texture_offset = np.zeros((len(self.faces), 2))


def _sample_points(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture samples at N points -> (N, C). cv2.remap wants 2-D maps under 32k rows."""
    n, w = u.size, 1024
    rows = -(-n // w)
    mu = np.zeros(rows * w, np.float32)
    mv = np.zeros(rows * w, np.float32)
    mu[:n], mv[:n] = u, v
    out = cv2.remap(texture, mu.reshape(rows, w), mv.reshape(rows, w), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * w, -1)[:n]


def _face_geometry(mesh: TexturedMesh) -> tuple[np.ndarray, np.ndarray]:
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    axis = np.argmax(np.abs(n), axis=1)
    return n, axis


class MeshMap:
    """SceneMap over a :class:`TexturedMesh`: ``render`` RGB, ``render_depth`` z-depth."""

    def __init__(self, mesh: TexturedMesh):
        self.mesh = mesh
        self._normals, self._axis = _face_geometry(mesh)
        light = np.asarray(mesh.light_dir, dtype=np.float64)
        light /= np.linalg.norm(light)
        shade = np.abs(self._normals @ light)  # two-sided
        self._face_colour = (mesh.face_albedo * (mesh.ambient + (1 - mesh.ambient) * shade[:, None])).astype(np.float32)
        self._scene = None
        self._scene_pid = None
        self._ray_cache: dict[Intrinsics, np.ndarray] = {}
        tex = mesh.texture
        self._tex_size = tex.shape[0]
        # Pre-blurred copy per layer is unnecessary: layers fade by footprint instead.
        self._tex = np.ascontiguousarray(tex)

    # Embree scenes are not fork-safe: build one per process, lazily.
    def _embree(self):
        if self._scene is None or self._scene_pid != os.getpid():
            import embreex.rtcore_scene as rtcs
            from embreex.mesh_construction import TriangleMesh

            scene = rtcs.EmbreeScene()
            TriangleMesh(scene, self.mesh.vertices[self.mesh.faces].astype(np.float32))
            self._scene, self._scene_pid = scene, os.getpid()
        return self._scene

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_scene"] = None
        state["_scene_pid"] = None
        return state

    def _rays_cam(self, intrinsics: Intrinsics) -> np.ndarray:
        rays = self._ray_cache.get(intrinsics)
        if rays is None:
            u, v = pixel_grid(intrinsics)
            rays = np.stack(
                [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], axis=-1
            ).reshape(-1, 3)
            self._ray_cache[intrinsics] = rays
        return rays

    def _cast(self, intrinsics: Intrinsics, world_from_cam: np.ndarray):
        T = check_pose(world_from_cam, "world_from_cam")
        rays_cam = self._rays_cam(intrinsics)
        d = rays_cam @ T[:3, :3].T  # z-component 1 in the camera: tfar is z-depth
        o = np.broadcast_to(T[:3, 3], d.shape)
        res = self._embree().run(
            np.ascontiguousarray(o, dtype=np.float32), np.ascontiguousarray(d, dtype=np.float32), output=1
        )
        prim = res["primID"]
        depth = res["tfar"].astype(np.float64)
        hit = prim >= 0
        depth[~hit] = np.inf
        return T, d, prim, depth, hit

    def render_depth(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        _, _, _, depth, _ = self._cast(intrinsics, world_from_cam)
        return depth.reshape(intrinsics.shape).astype(np.float32)

    def render(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
        T, d, prim, depth, hit = self._cast(intrinsics, world_from_cam)
        m = self.mesh
        out = np.empty((d.shape[0], 3), dtype=np.float32)
        out[~hit] = np.asarray(m.background, dtype=np.float32)
        idx = np.nonzero(hit)[0]
        if idx.size:
            f = prim[idx]
            p = T[:3, 3] + d[idx] * depth[idx, None]
            ax = self._axis[f]
            # Planar coordinates on the face's dominant world plane.
            a = np.where(ax == 0, p[:, 1], p[:, 0])
            b = np.where(ax == 2, p[:, 1], p[:, 2])
            footprint = depth[idx] * np.linalg.norm(d[idx], axis=1) / intrinsics.fx  # world units per pixel
            # Foreshortening: a grazing surface has a larger footprint along one axis.
            cos_inc = np.abs(np.einsum("ij,ij->i", self._normals[f], d[idx])) / np.linalg.norm(d[idx], axis=1)
            footprint = np.maximum(footprint / np.maximum(cos_inc, 0.2), 1e-12)
            detail = np.zeros((idx.size, 3), dtype=np.float32)
            off = m.face_texture_offset[f]
            for layer in m.layers:
                c, s = np.cos(np.radians(layer.rotation_deg)), np.sin(np.radians(layer.rotation_deg))
                ua = (c * a - s * b) * layer.texels_per_unit + layer.offset[0] + off[:, 0]
                vb = (s * a + c * b) * layer.texels_per_unit + layer.offset[1] + off[:, 1]
                ua = np.mod(ua, self._tex_size).astype(np.float32)
                vb = np.mod(vb, self._tex_size).astype(np.float32)
                sample = _sample_points(self._tex, ua, vb)
                texel = 1.0 / layer.texels_per_unit
                # Fully visible when a texel spans >= 2 pixels, gone below 0.7 pixel.
                alpha = np.clip((texel / footprint - 0.7) / 1.3, 0.0, 1.0).astype(np.float32)
                detail += (layer.weight * alpha)[:, None] * sample
            colour = self._face_colour[f] * (1.0 + m.texture_contrast * detail)
            out[idx] = colour
        return np.clip(out, 0.0, 1.0).reshape(intrinsics.height, intrinsics.width, 3)


def save_mesh(mesh: TexturedMesh, path: str | os.PathLike) -> None:
    """Save a mesh map as .npz (no pickled objects), atomically."""
    path = os.fspath(path)
    tmp = path + ".tmp.npz"
    layers = np.array([[l.texels_per_unit, l.weight, l.offset[0], l.offset[1], l.rotation_deg] for l in mesh.layers])
    np.savez_compressed(
        tmp,
        format=np.array("verf-mesh-v1"),
        vertices=mesh.vertices,
        faces=mesh.faces,
        face_albedo=mesh.face_albedo,
        texture=mesh.texture.astype(np.float16),
        layers=layers,
        face_texture_offset=mesh.face_texture_offset,
        light_dir=np.asarray(mesh.light_dir),
        ambient=np.array(mesh.ambient),
        background=np.asarray(mesh.background),
        texture_contrast=np.array(mesh.texture_contrast),
        name=np.array(mesh.name),
    )
    os.replace(tmp, path)


def load_mesh(path: str | os.PathLike) -> TexturedMesh:
    """Load a mesh saved by :func:`save_mesh`; MapLoadError if missing, corrupt or foreign."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MapLoadError(f"mesh map file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != "verf-mesh-v1":
                raise MapLoadError(f"{path} is not a verf mesh map (no 'verf-mesh-v1' format tag)")
            layers = tuple(TextureLayer(float(r[0]), float(r[1]), (float(r[2]), float(r[3])), float(r[4])) for r in z["layers"])
            return TexturedMesh(
                vertices=z["vertices"],
                faces=z["faces"],
                face_albedo=z["face_albedo"],
                texture=z["texture"].astype(np.float32),
                layers=layers,
                face_texture_offset=z["face_texture_offset"],
                light_dir=tuple(z["light_dir"].tolist()),
                ambient=float(z["ambient"]),
                background=tuple(z["background"].tolist()),
                texture_contrast=float(z["texture_contrast"]),
                name=str(z["name"]),
            )
    except MapLoadError:
        raise
    except Exception as e:  # zipfile.BadZipFile, ValueError, KeyError, EOFError ...
        raise MapLoadError(f"cannot read mesh map {path}: the file is truncated or corrupt ({type(e).__name__}: {e})") from None
