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
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from verf.camera import Intrinsics, pixel_grid, real_number
from verf.errors import InvalidInputError, MapLoadError, real_array
from verf.parallel import both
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
        """Validate every field (InvalidInputError naming it) and normalise dtypes; a mesh that passes renders."""
        self.vertices = real_array(self.vertices, "vertices")
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) < 3:
            raise InvalidInputError(f"vertices must be (V, 3) with V >= 3, got {self.vertices.shape}")
        if np.abs(self.vertices).max() > MAX_COORDINATE:
            raise InvalidInputError(f"vertices must lie within +-{MAX_COORDINATE:g} world units (Embree casts in float32)")
        faces = np.asarray(self.faces)
        if faces.dtype.kind == "f" and np.all(np.isfinite(faces)) and np.all(faces == np.round(faces)):
            faces = faces.astype(np.int64)
        if faces.dtype.kind not in "iu":
            raise InvalidInputError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
        self.faces = faces.astype(np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise InvalidInputError(f"faces must be (F, 3) with F >= 1, got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise InvalidInputError(
                f"faces index vertices that do not exist (indices {self.faces.min()}..{self.faces.max()}, "
                f"{len(self.vertices)} vertices)"
            )
        F = len(self.faces)
        self.face_albedo = real_array(self.face_albedo, "face_albedo").astype(np.float32)
        if self.face_albedo.shape != (F, 3):
            raise InvalidInputError(f"face_albedo must be (F, 3) = ({F}, 3), one RGB per face; got {self.face_albedo.shape}")
        if self.face_albedo.min() < 0.0 or self.face_albedo.max() > 1.0:
            raise InvalidInputError("face_albedo must lie in [0, 1]")
        self.texture = real_array(self.texture, "texture").astype(np.float32)
        t = self.texture.shape
        if self.texture.ndim != 3 or t[2] != 3 or t[0] != t[1] or t[0] < 2 or t[0] > 32767:
            raise InvalidInputError(f"texture must be a square (T, T, 3) RGB tile with 2 <= T <= 32767, got {t}")
        if np.abs(self.texture).max() > 1e3:
            raise InvalidInputError("texture is a zero-mean detail texture; its values must lie within +-1000")
        layers = tuple(self.layers)
        for i, layer in enumerate(layers):
            if not isinstance(layer, TextureLayer):
                raise InvalidInputError(f"layers[{i}] must be a TextureLayer, got {type(layer).__name__}")
            tpu = real_number(layer.texels_per_unit, f"layers[{i}].texels_per_unit")
            if not 1e-9 <= tpu <= 1e9:
                raise InvalidInputError(f"layers[{i}].texels_per_unit must be in [1e-9, 1e9] texels per unit, got {tpu!r}")
            real_number(layer.weight, f"layers[{i}].weight")
            real_number(layer.rotation_deg, f"layers[{i}].rotation_deg")
            off = real_array(layer.offset, f"layers[{i}].offset")
            if off.shape != (2,):
                raise InvalidInputError(f"layers[{i}].offset must be 2 numbers, got shape {off.shape}")
        self.layers = layers
        if self.face_texture_offset is None:
            self.face_texture_offset = np.zeros((F, 2))
        self.face_texture_offset = real_array(self.face_texture_offset, "face_texture_offset")
        if self.face_texture_offset.shape != (F, 2):
            raise InvalidInputError(
                f"face_texture_offset must be (F, 2) = ({F}, 2), got {self.face_texture_offset.shape}"
            )
        light = real_array(self.light_dir, "light_dir")
        if light.shape != (3,) or np.linalg.norm(light) < 1e-12 or not np.isfinite(np.linalg.norm(light)):
            raise InvalidInputError(f"light_dir must be a non-zero 3-vector, got {light.tolist()}")
        self.light_dir = tuple(float(x) for x in light)
        self.ambient = real_number(self.ambient, "ambient")
        if not 0.0 <= self.ambient <= 1.0:
            raise InvalidInputError(f"ambient must lie in [0, 1], got {self.ambient!r}")
        bg = real_array(self.background, "background")
        if bg.shape != (3,) or bg.min() < 0.0 or bg.max() > 1.0:
            raise InvalidInputError(f"background must be 3 numbers (RGB) in [0, 1], got {bg.tolist()}")
        self.background = tuple(float(x) for x in bg)
        self.texture_contrast = real_number(self.texture_contrast, "texture_contrast")
        if abs(self.texture_contrast) > 1e3:
            raise InvalidInputError(f"texture_contrast must lie within +-1000, got {self.texture_contrast!r}")
        if not isinstance(self.name, str):
            raise InvalidInputError(f"name must be a string, got {type(self.name).__name__}")


MAX_COORDINATE = 1e15
"""Largest |coordinate| of a mesh vertex, world units."""
RAY_CACHE_SIZE = 8
"""Camera ray grids a MeshMap keeps (least recently used evicted): about 1.1 MiB each at 252x189."""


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
        if not isinstance(mesh, TexturedMesh):
            raise InvalidInputError(f"MeshMap needs a TexturedMesh, got {type(mesh).__name__}")
        self.mesh = mesh
        self._normals, self._axis = _face_geometry(mesh)
        light = np.asarray(mesh.light_dir, dtype=np.float64)
        light /= np.linalg.norm(light)
        shade = np.abs(self._normals @ light)  # two-sided
        self._face_colour = (mesh.face_albedo * (mesh.ambient + (1 - mesh.ambient) * shade[:, None])).astype(np.float32)
        self._scene = None
        self._scene_pid = None
        self._ray_cache: OrderedDict[Intrinsics, np.ndarray] = OrderedDict()  # LRU, RAY_CACHE_SIZE entries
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
            while len(self._ray_cache) > RAY_CACHE_SIZE:
                self._ray_cache.popitem(last=False)
        else:
            self._ray_cache.move_to_end(intrinsics)
        return rays

    def _cast(self, intrinsics: Intrinsics, world_from_cam: np.ndarray):
        if not isinstance(intrinsics, Intrinsics):
            raise InvalidInputError(f"intrinsics must be a verf.Intrinsics, got {type(intrinsics).__name__}")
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
        return self._colour(intrinsics, *self._cast(intrinsics, world_from_cam))

    def render_with_depth(self, intrinsics: Intrinsics, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``render`` and ``render_depth`` from one ray cast."""
        cast = self._cast(intrinsics, world_from_cam)
        return self._colour(intrinsics, *cast), cast[3].reshape(intrinsics.shape).astype(np.float32)

    def _colour(self, intrinsics: Intrinsics, T, d, prim, depth, hit) -> np.ndarray:
        """The render from a ray cast (``_cast``)."""
        m = self.mesh
        out = np.empty((d.shape[0], 3), dtype=np.float32)
        out[~hit] = np.asarray(m.background, dtype=np.float32)
        idx = np.nonzero(hit)[0]
        if idx.size:
            layers = np.array([[l.texels_per_unit, l.weight, l.offset[0], l.offset[1], np.radians(l.rotation_deg)]
                               for l in m.layers], dtype=np.float64).reshape(-1, 5)  # (0, 5) for a map without layers
            args = (prim, np.ascontiguousarray(T[:3, 3], dtype=np.float64), d, depth, self._axis, self._normals,
                    np.ascontiguousarray(m.face_texture_offset, dtype=np.float64), layers, self._tex, self._face_colour,
                    float(m.texture_contrast), float(intrinsics.fx))
            # Every pixel is shaded on its own, so the two halves run at once on two cores (the kernel releases the
            # GIL), with the same result as one call.
            half = idx.size // 2
            first, second = both(lambda: _shade(out, idx[:half], *args), lambda: _shade(out, idx[half:], *args))
            first.get(), second.get()
        return out.reshape(intrinsics.height, intrinsics.width, 3)


@numba.njit(cache=True, nogil=True)
def _shade(out, idx, prim, origin, d, depth, axis, normals, face_offset, layers, tex, face_colour, contrast, fx):
    """Shade the hit pixels in place: face colour times (1 + texture detail), clipped to [0, 1].

    Texture lies on each face's dominant world plane, sampled bilinearly with wrap-around at
    several scales; a layer whose texels are smaller than the pixel footprint (foreshortened
    by the incidence angle) fades out, like mip-mapping. A compiled loop, because the same
    arithmetic in numpy makes a dozen full-image temporaries per layer (it was 60 % of a render).
    """
    size = tex.shape[0]
    for j in range(idx.size):
        i = idx[j]
        f = prim[i]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        t = depth[i]
        px, py, pz = origin[0] + dx * t, origin[1] + dy * t, origin[2] + dz * t
        ax = axis[f]
        a = py if ax == 0 else px
        b = py if ax == 2 else pz
        dn = np.sqrt(dx * dx + dy * dy + dz * dz)
        cos_inc = abs(normals[f, 0] * dx + normals[f, 1] * dy + normals[f, 2] * dz) / dn
        footprint = max(t * dn / fx / max(cos_inc, 0.2), 1e-12)  # world units per pixel
        r = g = bl = 0.0
        for k in range(layers.shape[0]):
            tpu, weight = layers[k, 0], layers[k, 1]
            c, s = np.cos(layers[k, 4]), np.sin(layers[k, 4])
            ua = np.float32(((c * a - s * b) * tpu + layers[k, 2] + face_offset[f, 0]) % size)
            vb = np.float32(((s * a + c * b) * tpu + layers[k, 3] + face_offset[f, 1]) % size)
            x0, y0 = int(np.floor(ua)), int(np.floor(vb))
            wx, wy = ua - x0, vb - y0
            x0, y0 = x0 % size, y0 % size
            x1, y1 = (x0 + 1) % size, (y0 + 1) % size
            # Fully visible when a texel spans >= 2 pixels, gone below 0.7 pixel.
            alpha = min(max(((1.0 / tpu) / footprint - 0.7) / 1.3, 0.0), 1.0) * weight
            w00, w01, w10, w11 = (1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy
            r += alpha * (w00 * tex[y0, x0, 0] + w01 * tex[y0, x1, 0] + w10 * tex[y1, x0, 0] + w11 * tex[y1, x1, 0])
            g += alpha * (w00 * tex[y0, x0, 1] + w01 * tex[y0, x1, 1] + w10 * tex[y1, x0, 1] + w11 * tex[y1, x1, 1])
            bl += alpha * (w00 * tex[y0, x0, 2] + w01 * tex[y0, x1, 2] + w10 * tex[y1, x0, 2] + w11 * tex[y1, x1, 2])
        out[i, 0] = min(max(face_colour[f, 0] * (1.0 + contrast * r), 0.0), 1.0)
        out[i, 1] = min(max(face_colour[f, 1] * (1.0 + contrast * g), 0.0), 1.0)
        out[i, 2] = min(max(face_colour[f, 2] * (1.0 + contrast * bl), 0.0), 1.0)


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
    """Load a mesh saved by :func:`save_mesh`; MapLoadError if missing, corrupt, foreign or with invalid contents."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MapLoadError(f"mesh map file not found: {path}")
    names = ("vertices", "faces", "face_albedo", "texture", "layers", "face_texture_offset", "light_dir", "ambient",
             "background", "texture_contrast", "name")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z or z["format"].dtype.kind not in "US" or str(z["format"]) != "verf-mesh-v1":
                raise MapLoadError(f"{path} is not a verf mesh map (no 'verf-mesh-v1' format tag)")
            missing = [k for k in names if k not in z]
            if missing:
                raise MapLoadError(f"mesh map {path} lacks {', '.join(missing)}; re-export it with save_mesh")
            arrays = {k: z[k] for k in names}
    except MapLoadError:
        raise
    except Exception as e:  # zipfile.BadZipFile, ValueError (pickled objects), EOFError, OSError ...
        raise MapLoadError(f"cannot read mesh map {path}: the file is truncated or corrupt ({type(e).__name__}: {e})") from None

    def scalar(key: str) -> float:
        a = arrays[key]
        if a.size != 1 or a.dtype.kind not in "iuf":
            raise InvalidInputError(f"{key} must be one number, got {a.dtype} of shape {a.shape}")
        return real_number(a.reshape(()).item(), key)

    try:
        layers_arr = real_array(arrays["layers"], "layers")
        if layers_arr.size == 0:
            layers_arr = layers_arr.reshape(0, 5)
        if layers_arr.ndim != 2 or layers_arr.shape[1] != 5:
            raise InvalidInputError(f"layers must be (L, 5) [texels_per_unit, weight, offset u, offset v, rotation_deg], "
                                    f"got {layers_arr.shape}")
        layers = tuple(TextureLayer(float(r[0]), float(r[1]), (float(r[2]), float(r[3])), float(r[4])) for r in layers_arr)
        if arrays["name"].dtype.kind not in "US" or arrays["name"].size != 1:
            raise InvalidInputError("name must be one string")
        return TexturedMesh(
            vertices=arrays["vertices"],
            faces=arrays["faces"],
            face_albedo=arrays["face_albedo"],
            texture=arrays["texture"],
            layers=layers,
            face_texture_offset=arrays["face_texture_offset"],
            light_dir=arrays["light_dir"],
            ambient=scalar("ambient"),
            background=arrays["background"],
            texture_contrast=scalar("texture_contrast"),
            name=str(arrays["name"].reshape(()).item()),
        )
    except InvalidInputError as e:
        raise MapLoadError(f"mesh map {path} holds invalid contents: {e}") from None
