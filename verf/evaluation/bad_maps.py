"""Bad maps of the built-in scenes, with exact truth: what a monitor must refuse to verify on.

A run-time monitor is deployed on maps of every quality. These sources keep the built-in scene's photos
and true poses and swap its map for a poor one, so that false accepts caused by the map can be counted
exactly (``verf evaluate --scene room --map BAD``):

- ``mesh-degraded``: the scene's own mesh with every vertex jittered by epsilon (1 sigma per axis) and its
  detail texture blurred by 4 texels: wrong geometry and wrong appearance, the way a coarse reconstruction
  is wrong. ``mesh-jitter``: the same by 0.3 epsilon and 1 texel, a map wrong by less than the tolerance,
  which biases the measured offset instead of breaking the match.
- ``mpi``: a multiplane image fitted with verf's own MPI fit to the map's renders at every view. The room's
  camera circles a table, which one MPI cannot represent, so it renders ghosted, doubled layers everywhere
  away from its reference view.
- ``mpi-arc``: the same, fitted to the views of one 45-degree arc of the circle only (every second one) and
  checked at the views of that arc: closer to what an MPI can hold, still poor off its reference view.

Fitted maps are cached in ``~/.cache/verf/bad_maps`` (``VERF_CACHE`` moves it): a fit takes a few minutes.
Choosing the monitors' map-reliability thresholds on these (and on LLFF fern and fortress with short
fits) is what docs/protocol.md allows: they are development sources.
"""

from __future__ import annotations

import copy
import hashlib
import os
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from verf.errors import InvalidInputError
from verf.maps.mesh import MeshMap
from verf.scenes.base import Scene

BAD_MAPS = {
    "mesh-degraded": "the scene's mesh, vertices jittered by epsilon and texture blurred by 4 texels",
    "mesh-jitter": "the scene's mesh, vertices jittered by 0.3 epsilon and texture blurred by 1 texel: a map wrong by "
                   "less than the tolerance, which biases the measured offset rather than breaking the match",
    "mpi": "an MPI fitted to the map's renders at every view (the room circles a table: one MPI cannot hold it)",
    "mpi-arc": "an MPI fitted to one 45-degree arc of the views, checked on that arc",
}

MPI_FIT_STEPS = 300
"""The bad MPIs' budget in steps (not minutes, so a busy machine makes the same map)."""


def cache_dir() -> Path:
    return Path(os.environ.get("VERF_CACHE", Path.home() / ".cache" / "verf")) / "bad_maps"


def degraded_mesh_map(scene: Scene, jitter: float | None = None, blur_texels: float = 4.0, seed: int = 0) -> MeshMap:
    """The scene's mesh map with jittered vertices (default: epsilon, 1 sigma per axis) and a blurred texture."""
    mesh = copy.copy(scene.map.mesh)
    rng = np.random.default_rng(seed)
    j = scene.epsilon if jitter is None else float(jitter)
    vertices = mesh.vertices + rng.normal(0.0, j, mesh.vertices.shape)
    texture = np.stack([cv2.GaussianBlur(np.ascontiguousarray(mesh.texture[..., c]), (0, 0), blur_texels)
                        for c in range(mesh.texture.shape[-1])], axis=-1).astype(np.float32)
    return MeshMap(replace(mesh, vertices=vertices, texture=texture, name=f"{mesh.name}-degraded"))


def _arc_views(scene: Scene) -> np.ndarray:
    n = len(scene.views)
    return np.arange(0, max(2, n // 8))  # the room's 120 views span 360 degrees: the first 15 span 45


def scene_for_bad_map(scene: Scene, bad: str) -> Scene:
    """The scene whose views the bad map is checked at (``mpi-arc``: the arc's views only)."""
    if bad != "mpi-arc":
        return scene
    s = copy.copy(scene)
    s.views = scene.views[_arc_views(scene)]
    s.view_altitudes = None if scene.view_altitudes is None else scene.view_altitudes[_arc_views(scene)]
    s.name = f"{scene.name}-mpi-arc"
    return s


def _renders_as_dataset(scene: Scene, views: np.ndarray):
    """The map's renders at the views, as a posed image set with near/far bounds from the map's depth."""
    from verf.datasets.base import PosedImages

    K = scene.intrinsics
    images, near_far = [], []
    for T in scene.views[views]:
        images.append(scene.map.render(K, T))
        d = scene.map.render_depth(K, T)
        d = d[np.isfinite(d) & (d > 0)]
        near_far.append([np.percentile(d, 1), np.percentile(d, 99)] if d.size else [0.1, 10.0])
    return PosedImages(name=f"{scene.name}-renders", images=images, intrinsics=[K] * len(images),
                       world_from_cam=scene.views[views], units=scene.units, near_far=np.asarray(near_far))


def fitted_mpi_map(scene: Scene, bad: str, progress: bool = True):
    """An MPI fitted to the scene's map renders (``mpi``: every view; ``mpi-arc``: every second view of the arc),
    cached by scene, variant and fit budget."""
    from verf.maps.mpi import load_mpi
    from verf.maps.mpi_fit import MPIFitConfig, fit_mpi

    views = np.arange(len(scene.views)) if bad == "mpi" else _arc_views(scene)[::2]
    key = hashlib.sha256(f"{scene.name}|{bad}|{len(scene.views)}|{MPI_FIT_STEPS}".encode()).hexdigest()[:12]
    path = cache_dir() / f"{scene.name}-{bad}-{key}.pt"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = _renders_as_dataset(scene, views)
        fit_mpi(data, MPIFitConfig(steps=MPI_FIT_STEPS, minutes=None), path.with_suffix(".tmp.pt"),
                train_indices=np.arange(len(views)), progress=progress)
        os.replace(path.with_suffix(".tmp.pt"), path)
    return load_mpi(path)


def bad_map(scene: Scene, bad: str, progress: bool = True):
    """(the scene to check at, the bad map) for a name of BAD_MAPS."""
    if bad == "mesh-degraded":
        return scene, degraded_mesh_map(scene)
    if bad == "mesh-jitter":
        return scene, degraded_mesh_map(scene, jitter=0.3 * scene.epsilon, blur_texels=1.0)
    if bad in ("mpi", "mpi-arc"):
        return scene_for_bad_map(scene, bad), fitted_mpi_map(scene, bad, progress)
    raise InvalidInputError(f"unknown bad map {bad!r}; choose from {', '.join(BAD_MAPS)}")
