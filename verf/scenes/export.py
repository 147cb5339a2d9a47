"""Built-in scenes written as real capture formats, with exact truth: a TUM RGB-D folder and a COLMAP model.

The readers (:func:`verf.datasets.load_tum_rgbd`, :func:`verf.datasets.load_colmap`) then see the files a
real recording or a real reconstruction has, while the poses, the intrinsics and the depth behind them are
known exactly (rebuild the scene with the same name and seed).

The exported depth looks like a structured-light sensor's (Kinect v1, the TUM RGB-D camera; its range
suits the rooms, not the terrain), because a fusion that only works on perfect depth will not survive a
real recording:

- axial noise that grows with the square of depth, sigma(z) = 1.2 mm + 1.9 mm (z - 0.4 m)^2 / m^2
  (Nguyen, Izadi and Lovell 2012, measured on a Kinect);
- quantisation of the disparity to 1/8 pixel with the Kinect's focal length x baseline (580 px x 7.5 cm),
  so the depth steps grow with z^2 (2.9 mm at 1 m, 26 mm at 3 m), then TUM's 1/5000 m in the PNG;
- missing pixels (0): at depth edges (both pixels of a jump of more than 4 % of the depth), on surfaces
  seen at grazing angles (cosine under 0.2: the pattern reflects away, as on shiny surfaces), on dark
  surfaces (with probability 0.6 where the clean colour is darker than 0.1), beyond the 0.4-8 m range,
  and 0.3 % at random (the room loses 15-20 % of its pixels, median error 6-18 mm at 2.5-4.3 m);
- depth stamped ``depth_offset_s`` (4 ms) after its colour frame, ground truth 1.5 ms after it; depth and
  truth are those at the colour frame's pose.
- optionally a lens (``distortion``, e.g. TUM freiburg1's): colour and the registered depth are rendered
  through it and ``intrinsics.json`` states k1 k2 p1 p2 k3, so the reader's undistortion is exercised.

The colour frames are the scene's sensor images (exposure, white balance, gamma, blur, noise, JPEG; see
:class:`verf.scenes.sensor.SensorModel`) plus a short motion blur along a random direction and an exposure
that drifts slowly from frame to frame, as an auto-exposure does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from verf.camera import Intrinsics, pixel_grid
from verf.datasets.tum_calibration import TUM_RGBD_INTRINSICS
from verf.datasets.tum_rgbd import DIST_KEYS
from verf.scenes.base import Scene

TUM_DEPTH_SCALE = 5000.0
"""TUM RGB-D depth PNGs: 5000 per metre."""
TUM_FR1_DISTORTION = tuple(TUM_RGBD_INTRINSICS["freiburg1"][k] for k in DIST_KEYS)
"""OpenCV k1, k2, p1, p2, k3 of the TUM RGB-D 'freiburg1' Kinect (the benchmark's published calibration)."""


@dataclass(frozen=True)
class DepthSensorModel:
    """A structured-light depth camera (defaults: Kinect v1, in metres)."""

    noise_base_m: float = 0.0012
    noise_quad_m: float = 0.0019
    """sigma(z) = noise_base_m + noise_quad_m * (z - noise_z0_m)^2, z in metres."""
    noise_z0_m: float = 0.4
    focal_baseline_px_m: float = 580.0 * 0.075
    """Focal length (px) x projector baseline (m) of the disparity that is quantised."""
    disparity_step_px: float = 1.0 / 8.0
    min_depth_m: float = 0.4
    max_depth_m: float = 8.0
    edge_jump: float = 0.04
    """A depth jump above this fraction of the depth between neighbouring pixels is an edge: no depth there."""
    grazing_cos: float = 0.2
    dark_level: float = 0.1
    dark_drop: float = 0.6
    random_drop: float = 0.003

    def __post_init__(self) -> None:
        from verf.config_checks import check_types

        check_types(self)

    def apply(self, depth: np.ndarray, colour: np.ndarray, K: Intrinsics, rng: np.random.Generator,
              unit_m: float = 1.0) -> np.ndarray:
        """True z-depth (H, W) in scene units (inf: nothing hit) and the clean colour -> sensor depth, 0 = missing.

        ``unit_m`` is metres per scene unit (the noise model is in metres)."""
        z = depth.astype(np.float64) * unit_m
        hit = np.isfinite(z) & (z > 0)
        zf = np.where(hit, z, 0.0)
        valid = hit & (zf >= self.min_depth_m) & (zf <= self.max_depth_m)
        # depth edges: a relative jump to any 4-neighbour
        jump = np.zeros_like(valid)
        big = np.where(hit, zf, 1e9)
        for axis in (0, 1):
            d = np.abs(np.diff(big, axis=axis)) > self.edge_jump * np.minimum(
                np.delete(big, -1, axis=axis), np.delete(big, 0, axis=axis))
            pad = [(0, 0), (0, 0)]
            pad[axis] = (0, 1)
            a = np.pad(d, pad)
            pad[axis] = (1, 0)
            jump |= a | np.pad(d, pad)
        # grazing incidence: normal from the back-projected depth
        u, v = pixel_grid(K)
        P = np.stack([(u - K.cx) / K.fx * zf, (v - K.cy) / K.fy * zf, zf], axis=-1)
        n = np.cross(_surface_diff(P, axis=1), _surface_diff(P, axis=0))
        ray = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
        cos = np.abs((n * ray).sum(-1)) / (np.linalg.norm(n, axis=-1) * np.linalg.norm(ray, axis=-1) + 1e-12)
        grazing = cos < self.grazing_cos
        dark = (colour.mean(axis=-1) < self.dark_level) & (rng.random(z.shape) < self.dark_drop)
        drop = rng.random(z.shape) < self.random_drop
        valid &= ~(jump | grazing | dark | drop)
        sigma = self.noise_base_m + self.noise_quad_m * (zf - self.noise_z0_m) ** 2
        noisy = zf + rng.normal(size=z.shape) * sigma
        disp = self.focal_baseline_px_m / np.maximum(noisy, 1e-3)
        disp = np.round(disp / self.disparity_step_px) * self.disparity_step_px
        out = self.focal_baseline_px_m / np.maximum(disp, 1e-6)
        return np.where(valid, out / unit_m, 0.0)


def _surface_diff(P: np.ndarray, axis: int) -> np.ndarray:
    """Per pixel, the one-sided difference of back-projected points along ``axis`` with the smaller depth change:
    the surface's tangent, not the jump across a depth edge (edges have their own mask)."""
    d = np.diff(P, axis=axis)
    pad_f = [(0, 0)] * 3
    pad_b = [(0, 0)] * 3
    pad_f[axis], pad_b[axis] = (0, 1), (1, 0)
    fwd = np.pad(d, pad_f, mode="edge")
    bwd = np.pad(d, pad_b, mode="edge")
    return np.where((np.abs(fwd[..., 2]) <= np.abs(bwd[..., 2]))[..., None], fwd, bwd)


def _motion_blur(image: np.ndarray, length_px: float, angle: float) -> np.ndarray:
    if length_px < 0.5:
        return image
    k = int(np.ceil(length_px)) * 2 + 1
    kernel = np.zeros((k, k), np.float32)
    c = k // 2
    for s in np.linspace(-length_px / 2, length_px / 2, 4 * k):
        kernel[int(round(c + s * np.sin(angle))), int(round(c + s * np.cos(angle)))] += 1
    return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def _colour_frame(scene: Scene, T: np.ndarray, t: float, rng: np.random.Generator, lens=None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(sensor colour frame, clean pinhole render: on the lens's wider canvas when ``lens`` is given) at a pose."""
    clean = scene.world.render(scene.intrinsics if lens is None else lens.canvas, T)
    img = _motion_blur(clean, rng.uniform(0.0, 2.5), rng.uniform(0, np.pi))
    img = np.clip(img * np.float32(1.0 + 0.12 * np.sin(2 * np.pi * t / 3.7)), 0.0, 1.0)  # drifting auto-exposure
    if lens is not None:
        img = lens.distort(img, cv2.INTER_LINEAR)
    return scene.sensor_model.apply(img, rng), clean


@dataclass(frozen=True)
class _Lens:
    """OpenCV radial-tangential distortion applied to pinhole renders: ``canvas`` is the pinhole camera (same
    focal lengths, a margin all round) whose render is resampled at each distorted pixel's undistorted position."""

    canvas: Intrinsics
    map_u: np.ndarray
    map_v: np.ndarray

    @classmethod
    def make(cls, K: Intrinsics, dist) -> "_Lens":
        u, v = pixel_grid(K)
        pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        und = cv2.undistortPoints(pts, K.K, np.asarray(dist, np.float64), None, K.K, criteria=criteria)
        und = und.reshape(K.height, K.width, 2)
        over = max(0.0, -float(und.min()), float(und[..., 0].max()) - (K.width - 1),
                   float(und[..., 1].max()) - (K.height - 1))
        m = int(np.ceil(over)) + 2
        canvas = Intrinsics(K.fx, K.fy, K.cx + m, K.cy + m, K.width + 2 * m, K.height + 2 * m)
        return cls(canvas, (und[..., 0] + m).astype(np.float32), (und[..., 1] + m).astype(np.float32))

    def distort(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        return cv2.remap(image, self.map_u, self.map_v, interpolation=interpolation, borderMode=cv2.BORDER_REPLICATE)


def export_tum_rgbd(scene: Scene, out: str | Path, n_frames: int | None = None, seed: int = 0, fps: float = 30.0,
                    depth_offset_s: float = 0.004, gt_offset_s: float = 0.0015, t0: float = 1700000000.0,
                    depth_model: DepthSensorModel = DepthSensorModel(),
                    distortion: tuple[float, float, float, float, float] | None = None) -> Path:
    """Write ``scene`` as a TUM RGB-D folder: rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt,
    intrinsics.json, map.npz (the scene's map) and export.json (what was written, epsilon, units).

    Frames are the scene's views (the first ``n_frames``, default all) at ``fps``; see the module docstring
    for the depth and colour models. ``distortion`` (OpenCV k1, k2, p1, p2, k3; e.g. :data:`TUM_FR1_DISTORTION`)
    puts a lens on the camera: colour and the registered depth (nearest neighbour) are rendered through it and
    intrinsics.json states it, as a real Kinect recording does. Returns the folder."""
    from verf.io import write_image
    from verf.maps.mesh import save_mesh
    from verf.monitoring.tum import write_tum

    out = Path(out)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    views = scene.views if n_frames is None else scene.views[: int(n_frames)]
    K = scene.intrinsics
    unit_m = 1.0  # the built-in scenes are in metres
    times = t0 + np.arange(len(views)) / fps
    rgb_lines = ["# color images", f"# exported from the built-in scene {scene.name}", "# timestamp filename"]
    depth_lines = ["# depth maps", f"# exported from the built-in scene {scene.name}", "# timestamp filename"]
    dist = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64).reshape(5)
    lens = _Lens.make(K, dist) if np.any(dist) else None
    for T, t in zip(views, times):
        colour, clean = _colour_frame(scene, T, t - t0, rng, lens)
        name = f"rgb/{t:.6f}.png"
        write_image(out / name, colour)
        rgb_lines.append(f"{t:.6f} {name}")
        Kd = K if lens is None else lens.canvas
        depth = depth_model.apply(scene.world.render_depth(Kd, T), clean, Kd, rng, unit_m)
        if lens is not None:
            depth = lens.distort(depth.astype(np.float32), cv2.INTER_NEAREST)
        png = np.clip(np.round(depth * unit_m * TUM_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        td = t + depth_offset_s
        dname = f"depth/{td:.6f}.png"
        if not cv2.imwrite(str(out / dname), png):
            raise OSError(f"could not write {out / dname}")
        depth_lines.append(f"{td:.6f} {dname}")
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    write_tum(out / "groundtruth.txt", times + gt_offset_s, views)
    cam = {**K.to_dict(), **dict(zip(("k1", "k2", "p1", "p2", "k3"), (float(x) for x in dist))),
           "depth_scale": TUM_DEPTH_SCALE / unit_m}
    (out / "intrinsics.json").write_text(json.dumps(cam, indent=2))
    save_mesh(scene.map.mesh, out / "map.npz")
    (out / "export.json").write_text(json.dumps({
        "scene": scene.name, "format": "tum_rgbd", "frames": len(views), "seed": seed, "fps": fps,
        "epsilon": scene.epsilon, "units": scene.units, "depth_offset_s": depth_offset_s, "gt_offset_s": gt_offset_s,
        "depth_model": depth_model.__dict__,
    }, indent=2))
    return out


def export_colmap(scene: Scene, out: str | Path, n_images: int | None = None, seed: int = 0,
                  n_points: int = 4000, text: bool = False) -> Path:
    """Write ``scene`` as a COLMAP scene folder: ``sparse/0`` (PINHOLE camera with the scene's off-centre
    principal point, exact poses, 3D points on the world's surface with their tracks) and ``images/``
    (sensor images), plus map.npz and export.json. Returns the folder."""
    from verf.datasets.colmap import write_colmap
    from verf.io import write_image
    from verf.maps.mesh import save_mesh

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    views = scene.views if n_images is None else scene.views[: int(n_images)]
    K = scene.intrinsics
    names = [f"view_{i:04d}.png" for i in range(len(views))]
    depths, cleans = [], []
    for name, T in zip(names, views):
        colour, clean = _colour_frame(scene, T, 0.0, rng)
        write_image(out / "images" / name, colour)
        depths.append(scene.world.render_depth(K, T))
        cleans.append(clean)
    # points: surface points seen at random pixels of random views, coloured by the clean render
    per_view = max(1, n_points // len(views))
    xyz, rgb = [], []
    for T, d, c in zip(views, depths, cleans):
        vv = rng.integers(0, K.height, per_view)
        uu = rng.integers(0, K.width, per_view)
        z = d[vv, uu].astype(np.float64)
        ok = np.isfinite(z)
        ray = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones(per_view)], axis=1)
        xyz.append((T[:3, :3] @ (ray[ok] * z[ok, None]).T).T + T[:3, 3])
        rgb.append(c[vv[ok], uu[ok]])
    xyz, rgb = np.concatenate(xyz), np.concatenate(rgb)
    # tracks: every view where the point is in the image and not hidden (its depth agrees with the render)
    observations: list[list[tuple[int, float, float]]] = [[] for _ in range(len(xyz))]
    for i, (T, d) in enumerate(zip(views, depths)):
        Xc = (xyz - T[:3, 3]) @ T[:3, :3]
        zc = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * Xc[:, 0] / zc + K.cx
            v = K.fy * Xc[:, 1] / zc + K.cy
        ui, vi = np.round(u).astype(np.int64, copy=False), np.round(v).astype(np.int64, copy=False)
        inside = (zc > 0) & (ui >= 0) & (ui < K.width) & (vi >= 0) & (vi < K.height)
        idx = np.nonzero(inside)[0]
        seen = idx[np.abs(d[vi[idx], ui[idx]] - zc[idx]) < 0.01 * zc[idx]]
        for j in seen:
            observations[j].append((i, float(u[j]), float(v[j])))
    write_colmap(out / "sparse" / "0", names, views, [K] * len(views), xyz, rgb, observations, text=text)
    save_mesh(scene.map.mesh, out / "map.npz")
    (out / "export.json").write_text(json.dumps({
        "scene": scene.name, "format": "colmap", "images": len(views), "points3D": len(xyz), "seed": seed,
        "epsilon": scene.epsilon, "units": scene.units,
    }, indent=2))
    return out
