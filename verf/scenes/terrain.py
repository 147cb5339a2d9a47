"""An aerial terrain scene in metres, seen from 0.2 to 8 km, like the paper's rocket ascent."""

from __future__ import annotations

import numpy as np

from verf.camera import Intrinsics
from verf.maps.mesh import MeshMap, TextureLayer
from verf.poses import axis_angle, look_at
from verf.scenes.base import MeshBuilder, Scene
from verf.scenes.textures import blur_periodic, detail_texture, fractal_noise

TERRAIN_EPSILON_M = 40.0


def heightfield(n: int, extent: float, rng: np.random.Generator) -> np.ndarray:
    """Heights (n, n) in metres over a square of side ``extent``: ridges and valleys with ~1.5 km relief."""
    big = fractal_noise(n, rng, channels=1, beta=2.4, max_freq=0.08)[..., 0]
    mid = fractal_noise(n, rng, channels=1, beta=1.6, max_freq=0.25, min_freq=0.02)[..., 0]
    ridges = 1.0 - np.abs(fractal_noise(n, rng, channels=1, beta=2.0, max_freq=0.12)[..., 0])
    h = 420.0 * big + 60.0 * mid + 180.0 * ridges ** 2
    return (h - h.min()).astype(np.float64)


def _terrain_mesh(b: MeshBuilder, h: np.ndarray, extent: float) -> tuple[np.ndarray, np.ndarray]:
    n = h.shape[0]
    xs = np.linspace(-extent / 2, extent / 2, n)
    X, Y = np.meshgrid(xs, xs)
    V = np.stack([X.ravel(), Y.ravel(), h.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, bb, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, bb, c], 1), np.stack([bb, d, c], 1)])
    # Colour by height and slope: green valleys, brown slopes, grey rock, snow on the peaks.
    zc = V[F, 2].mean(axis=1)
    rel = (zc - zc.min()) / (np.ptp(zc) + 1e-9)
    tri = V[F]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    slope = 1.0 - np.abs(nrm[:, 2]) / np.linalg.norm(nrm, axis=1)
    green, brown, rock, snow = (np.array(c) for c in ((0.30, 0.42, 0.22), (0.50, 0.40, 0.28), (0.55, 0.53, 0.50), (0.92, 0.92, 0.95)))
    w_snow = np.clip((rel - 0.8) / 0.1, 0, 1)[:, None]
    w_rock = np.clip(slope * 4.0, 0, 1)[:, None]
    w_brown = np.clip((rel - 0.3) / 0.3, 0, 1)[:, None]
    col = green * (1 - w_brown) + brown * w_brown
    col = col * (1 - w_rock) + rock * w_rock
    col = col * (1 - w_snow) + snow * w_snow
    b.add(V, F, None, per_face_albedo=col)
    b.offset[-1][:] = 0.0  # one continuous texture over the whole ground
    return X, Y


def _buildings(b: MeshBuilder, h: np.ndarray, extent: float, rng: np.random.Generator, count: int) -> None:
    """Villages: small boxes the map never saw (unmodelled detail of the real world)."""
    n = h.shape[0]
    for _ in range(count):
        x, y = rng.uniform(-extent / 4, extent / 4, 2)
        i = int(round((y + extent / 2) / extent * (n - 1)))
        j = int(round((x + extent / 2) / extent * (n - 1)))
        size = rng.uniform([8, 8, 5], [30, 25, 15])
        b.add_box((x, y, h[i, j] + size[2] / 2 - 2), size, rng.uniform(0.4, 0.9, 3), yaw=rng.uniform(0, np.pi))


def ground_height(h: np.ndarray, extent: float, x: float, y: float) -> float:
    n = h.shape[0]
    fj = (x + extent / 2) / extent * (n - 1)
    fi = (y + extent / 2) / extent * (n - 1)
    i0, j0 = int(np.clip(np.floor(fi), 0, n - 2)), int(np.clip(np.floor(fj), 0, n - 2))
    di, dj = fi - i0, fj - j0
    return float((1 - di) * ((1 - dj) * h[i0, j0] + dj * h[i0, j0 + 1]) + di * ((1 - dj) * h[i0 + 1, j0] + dj * h[i0 + 1, j0 + 1]))


def ascent_trajectory(h: np.ndarray, extent: float, n_views: int, rng: np.random.Generator,
                      altitudes: tuple[float, float] = (200.0, 8000.0)) -> tuple[np.ndarray, np.ndarray]:
    """A camera in a capsule window during ascent: altitude log-spaced 0.2-8 km above the ground below,
    drifting downrange, looking down 25 deg off nadir with a slow roll."""
    alts = np.geomspace(altitudes[0], altitudes[1], n_views)
    views, agl = [], []
    for k, a in enumerate(alts):
        x = -2000.0 + 0.6 * a + 300.0 * np.sin(k / 9.0)
        y = 1500.0 - 0.3 * a
        z = ground_height(h, extent, x, y) + a
        eye = np.array([x, y, z])
        heading = 0.4 + 0.3 * np.sin(k / 17.0)
        off_nadir = np.radians(25.0 + rng.uniform(-3, 3))
        look = np.array([np.cos(heading) * np.sin(off_nadir), np.sin(heading) * np.sin(off_nadir), -np.cos(off_nadir)])
        T = look_at(eye, eye + look, up=(np.cos(heading), np.sin(heading), 0.0))
        T[:3, :3] = T[:3, :3] @ axis_angle(np.array([0, 0, 1.0]), np.radians(rng.uniform(-5, 5)))
        views.append(T)
        agl.append(a)
    return np.stack(views), np.asarray(agl)


def make_terrain(seed: int = 0, n_views: int = 140, grid: int = 769, extent: float = 50000.0, texture_size: int = 1024) -> Scene:
    """The aerial scene: 50 x 50 km of terrain, epsilon 40 m."""
    rng = np.random.default_rng(seed)
    h = heightfield(grid, extent, rng)
    tex = detail_texture(texture_size, rng)
    # Texels from 0.5 m to 2 km: every altitude sees detail, far ones fade out like mip-maps.
    layers = tuple(
        TextureLayer(1.0 / texel, w, tuple(rng.uniform(0, texture_size, 2)), float(rng.uniform(0, 360)))
        for texel, w in ((0.5, 0.9), (2.0, 0.9), (8.0, 0.9), (32.0, 0.9), (128.0, 0.8), (512.0, 0.7), (2048.0, 0.6))
    )
    world_b, map_b = MeshBuilder(np.random.default_rng(seed + 1)), MeshBuilder(np.random.default_rng(seed + 1))
    _terrain_mesh(world_b, h, extent)
    _terrain_mesh(map_b, h, extent)
    _buildings(world_b, h, extent, np.random.default_rng(seed + 3), 400)
    common = dict(layers=layers, light_dir=(0.4, 0.3, 0.85), ambient=0.35, background=(0.55, 0.68, 0.9))
    world = world_b.build(tex, name="terrain-world", **common)
    mapm = map_b.build(blur_periodic(tex, 0.8), name="terrain-map", **common)
    views, agl = ascent_trajectory(h, extent, n_views, rng)
    intr = Intrinsics(fx=420.0, fy=420.0, cx=253.1, cy=187.6, width=504, height=378)
    return Scene(
        name="terrain", intrinsics=intr, epsilon=TERRAIN_EPSILON_M, units="m", views=views, map=MeshMap(mapm),
        world=MeshMap(world), view_altitudes=agl,
        description="50 x 50 km of ridged terrain, ascent from 0.2 to 8 km above ground, 25 deg off nadir",
    )
