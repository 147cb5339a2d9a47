"""A built-in scene: a map to check against, a richer "world" that takes the sensor
photos, a camera trajectory with exact poses, and the scene's epsilon."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from verf.camera import Intrinsics
from verf.maps.mesh import MeshMap, TexturedMesh
from verf.scenes.sensor import SensorModel


@dataclass
class Scene:
    name: str
    intrinsics: Intrinsics
    epsilon: float
    """The scene's position tolerance, in its units."""
    units: str
    views: np.ndarray  # (N, 4, 4) world_from_cam of the sensor images
    map: MeshMap
    """What the monitors render: the world without its small unmodelled detail, with a softer texture."""
    world: MeshMap
    """What the sensor photographs."""
    sensor_model: SensorModel = field(default_factory=SensorModel)
    view_altitudes: np.ndarray | None = None
    """Height above the ground below each view (terrain scenes), in scene units."""
    description: str = ""

    def sensor_image(self, world_from_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A photo of the world at a pose: the world's render, degraded by the sensor model."""
        return self.sensor_model.apply(self.world.render(self.intrinsics, world_from_cam), rng)


def box(centre, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned (then yawed about z) box: vertices (8, 3), faces (12, 3)."""
    c, s = np.asarray(centre, float), np.asarray(size, float) / 2.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    v = corners @ Rz.T + c
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


class MeshBuilder:
    """Accumulates boxes and grids into one mesh with per-face colour and texture offset."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.albedo: list[np.ndarray] = []
        self.offset: list[np.ndarray] = []
        self._nv = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, albedo, per_face_albedo: np.ndarray | None = None) -> None:
        self.v.append(vertices)
        self.f.append(faces + self._nv)
        self._nv += len(vertices)
        nf = len(faces)
        self.albedo.append(per_face_albedo if per_face_albedo is not None else np.tile(np.asarray(albedo, float), (nf, 1)))
        self.offset.append(np.tile(self.rng.uniform(0, 4096, 2), (nf, 1)))

    def add_box(self, centre, size, albedo, yaw: float = 0.0) -> None:
        self.add(*box(centre, size, yaw), albedo)

    def build(self, texture: np.ndarray, **kw) -> TexturedMesh:
        return TexturedMesh(
            vertices=np.concatenate(self.v), faces=np.concatenate(self.f), face_albedo=np.concatenate(self.albedo),
            texture=texture, face_texture_offset=np.concatenate(self.offset), **kw,
        )
