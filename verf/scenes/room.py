"""A room-scale scene in metres, like the paper's A1 quadruped circling a table."""

from __future__ import annotations

import numpy as np

from verf.camera import Intrinsics
from verf.maps.mesh import MeshMap, TextureLayer
from verf.poses import look_at
from verf.scenes.base import MeshBuilder, Scene
from verf.scenes.textures import blur_periodic, detail_texture

ROOM_EPSILON_M = 0.05


def _room_geometry(b: MeshBuilder, rng: np.random.Generator) -> None:
    hx, hy, hz = 4.0, 3.5, 2.8
    b.add_box((0, 0, -0.05), (2 * hx, 2 * hy, 0.1), (0.55, 0.45, 0.35))  # floor
    b.add_box((0, 0, hz + 0.05), (2 * hx, 2 * hy, 0.1), (0.8, 0.8, 0.78))  # ceiling
    b.add_box((hx + 0.05, 0, hz / 2), (0.1, 2 * hy, hz), (0.7, 0.65, 0.55))
    b.add_box((-hx - 0.05, 0, hz / 2), (0.1, 2 * hy, hz), (0.6, 0.68, 0.7))
    b.add_box((0, hy + 0.05, hz / 2), (2 * hx, 0.1, hz), (0.72, 0.6, 0.6))
    b.add_box((0, -hy - 0.05, hz / 2), (2 * hx, 0.1, hz), (0.6, 0.7, 0.6))
    # The table: top and four legs.
    b.add_box((0, 0, 0.72), (1.6, 0.9, 0.05), (0.6, 0.4, 0.25))
    for sx in (-0.72, 0.72):
        for sy in (-0.38, 0.38):
            b.add_box((sx, sy, 0.35), (0.06, 0.06, 0.7), (0.35, 0.25, 0.15))
    # Objects on the table: books, boxes, a monitor.
    for _ in range(9):
        size = rng.uniform([0.08, 0.08, 0.04], [0.35, 0.3, 0.35])
        c = (rng.uniform(-0.65, 0.65), rng.uniform(-0.33, 0.33), 0.745 + size[2] / 2)
        b.add_box(c, size, rng.uniform(0.2, 0.9, 3), yaw=rng.uniform(0, np.pi))
    # Furniture along the walls and objects on the floor for depth variation everywhere.
    for _ in range(14):
        size = rng.uniform([0.3, 0.3, 0.3], [1.2, 0.8, 1.8])
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(2.9, 3.3)
        c = (np.clip(r * np.cos(ang), -3.4, 3.4), np.clip(r * np.sin(ang), -2.9, 2.9), size[2] / 2)
        b.add_box(c, size, rng.uniform(0.2, 0.9, 3), yaw=ang)
    for _ in range(6):
        size = rng.uniform([0.1, 0.1, 0.1], [0.4, 0.4, 0.5])
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.8, 1.0)
        b.add_box((r * np.cos(ang) * 1.3, r * np.sin(ang), size[2] / 2), size, rng.uniform(0.2, 0.9, 3), yaw=ang)


def _clutter(b: MeshBuilder, rng: np.random.Generator) -> None:
    """Small things the map never saw: the sensor's unmodelled detail."""
    for _ in range(12):
        size = rng.uniform(0.02, 0.08, 3)
        c = (rng.uniform(-0.7, 0.7), rng.uniform(-0.4, 0.4), 0.745 + size[2] / 2)
        b.add_box(c, size, rng.uniform(0.1, 1.0, 3), yaw=rng.uniform(0, np.pi))


def room_trajectory(n_views: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A quadruped's camera circling the table: radius 1.4-2.2 m, height 0.35-0.6 m, looking at the table."""
    views = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views + rng.uniform(-0.05, 0.05)
        r = 1.8 + 0.4 * np.sin(3 * a) + rng.uniform(-0.05, 0.05)
        eye = np.array([1.15 * r * np.cos(a), 0.95 * r * np.sin(a), 0.47 + 0.12 * np.sin(2 * a)])
        target = np.array([0.3 * np.cos(a + 1.0), 0.3 * np.sin(a + 1.0), 0.75]) + rng.uniform(-0.15, 0.15, 3)
        T = look_at(eye, target, up=(0.0, 0.0, 1.0))
        T[:3, 3] *= scale
        views.append(T)
    return np.stack(views)


def make_room(seed: int = 0, n_views: int = 120, scale: float = 1.0, texture_size: int = 1024) -> Scene:
    """The room scene. ``scale`` multiplies all geometry (10 puts everything 10x farther), epsilon stays 0.05 m."""
    rng = np.random.default_rng(seed)
    tex = detail_texture(texture_size, rng)
    layers = (
        TextureLayer(250.0 / scale, 1.0, (0.0, 0.0), 0.0),
        TextureLayer(60.0 / scale, 0.9, (311.0, 97.0), 37.0),
        TextureLayer(15.0 / scale, 0.8, (53.0, 701.0), 71.0),
    )
    world_b = MeshBuilder(np.random.default_rng(seed + 1))
    geo_rng = np.random.default_rng(seed + 2)
    _room_geometry(world_b, geo_rng)
    map_b = MeshBuilder(np.random.default_rng(seed + 1))
    _room_geometry(map_b, np.random.default_rng(seed + 2))
    _clutter(world_b, np.random.default_rng(seed + 3))
    # The map's texture is a softened copy of the world's (a learned map blurs fine detail).
    map_tex = blur_periodic(tex, 0.8)
    common = dict(layers=layers, light_dir=(0.3, -0.4, 0.85), ambient=0.5, background=(0.5, 0.5, 0.5))
    world_mesh = world_b.build(tex, name="room-world", **common)
    map_mesh = map_b.build(map_tex, name="room-map", **common)
    for m in (world_mesh, map_mesh):
        m.vertices *= scale
    intr = Intrinsics(fx=400.0, fy=400.0, cx=250.3, cy=190.1, width=504, height=378)
    name = "room" if scale == 1.0 else f"room-x{scale:g}"
    return Scene(
        name=name, intrinsics=intr, epsilon=ROOM_EPSILON_M, units="m", views=room_trajectory(n_views, rng, scale),
        map=MeshMap(map_mesh), world=MeshMap(world_mesh),
        description=f"8 x 7 x 2.8 m room with a cluttered table, camera 0.35-0.6 m high circling it; geometry x{scale:g}",
    )
