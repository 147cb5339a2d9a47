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
- ``gaussians-jitter``: the scene's mesh converted to a Gaussian-splat map (``verf evaluate --map gaussians``,
  :func:`verf.maps.gaussians_from_mesh.cached_scene_splat_map`) with every Gaussian's mean moved by seeded normal
  noise of 0.3 epsilon per axis (:func:`jitter_means`), the splat counterpart of ``mesh-jitter``: a map wrong by
  less than the tolerance, whose surfaces turn to a speckle of disks off their planes.
- ``gaussians-holes``: the same converted map with whole regions pruned (:func:`punch_holes`): the Gaussians'
  bounding box is cut into cubic cells of 8 epsilon (40 cm in the room) and a seeded 30 % of the cells that hold
  Gaussians are emptied, so the background shows through, as in a splat capture with unreconstructed regions.

Fitted maps are cached in ``~/.cache/verf/bad_maps`` (``VERF_CACHE_DIR`` moves ``~/.cache/verf``): a fit takes a few minutes. The
Gaussian bad maps are cached there too (as INRIA ``.ply``, by a key holding the conversion and the settings); the
conversion they start from is cached where ``cached_scene_splat_map`` keeps it and takes several minutes once.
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
from verf.maps.gaussians import GaussianSplats
from verf.maps.mesh import MeshMap
from verf.scenes.base import Scene

BAD_MAPS = {
    "mesh-degraded": "the scene's mesh, vertices jittered by epsilon and texture blurred by 4 texels",
    "mesh-jitter": "the scene's mesh, vertices jittered by 0.3 epsilon and texture blurred by 1 texel: a map wrong by "
                   "less than the tolerance, which biases the measured offset rather than breaking the match",
    "mpi": "an MPI fitted to the map's renders at every view (the room circles a table: one MPI cannot hold it)",
    "mpi-arc": "an MPI fitted to one 45-degree arc of the views, checked on that arc",
    "gaussians-jitter": "the scene's mesh converted to Gaussians, every mean jittered by 0.3 epsilon per axis: the splat "
                        "map wrong by less than the tolerance (the counterpart of mesh-jitter)",
    "gaussians-holes": "the scene's mesh converted to Gaussians, with 30 % of the occupied 8-epsilon cubic cells "
                       "emptied: holes the background shows through",
}

GAUSSIAN_JITTER_EPSILONS = 0.3
"""gaussians-jitter: standard deviation of the per-axis noise on each mean, in epsilons (as mesh-jitter's vertices)."""
GAUSSIAN_HOLE_CELL_EPSILONS = 8.0
"""gaussians-holes: side of the cubic cells, in epsilons (40 cm in the room: 35-65 px wide at the 2.5-4.4 m median
depth of the trajectory's views, 160 px at 1 m)."""
GAUSSIAN_HOLE_FRACTION = 0.3
"""gaussians-holes: fraction of the cells holding Gaussians that are emptied."""
GAUSSIAN_BAD_SEED = 0

MPI_FIT_STEPS = 300
"""The bad MPIs' budget in steps (not minutes, so a busy machine makes the same map)."""


def cache_dir() -> Path:
    from verf.cache import cache_root

    return cache_root() / "bad_maps"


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


def jitter_means(splats: GaussianSplats, sigma: float, seed: int = 0) -> GaussianSplats:
    """The splats with every mean moved by seeded normal noise of standard deviation ``sigma`` per axis (scene
    units); shapes, orientations, opacities and colours unchanged."""
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InvalidInputError(f"jitter sigma must be finite and >= 0, got {sigma}")
    rng = np.random.default_rng(seed)
    means = splats.means.astype(np.float64) + rng.normal(0.0, float(sigma), splats.means.shape)
    return GaussianSplats(means, splats.quats, splats.scales, splats.opacities, splats.sh, name=f"{splats.name}-jitter")


def hole_cells(means: np.ndarray, cell: float) -> np.ndarray:
    """The integer cubic cell (of side ``cell``, from the means' bounding-box corner) each mean lies in, (N, 3)."""
    m = np.asarray(means, np.float64)
    return np.floor((m - m.min(0)) / float(cell)).astype(np.int64)


def hole_keep_mask(means: np.ndarray, cell: float, fraction: float, seed: int = 0) -> np.ndarray:
    """Which means to keep when ``round(fraction * occupied cells)`` of the occupied cubic cells, drawn with the
    seed, are emptied (True: keep)."""
    if not (np.isfinite(cell) and cell > 0):
        raise InvalidInputError(f"hole cell size must be > 0, got {cell}")
    if not (0.0 <= fraction <= 1.0):
        raise InvalidInputError(f"hole fraction must lie in [0, 1], got {fraction}")
    cells, inverse = np.unique(hole_cells(means, cell), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    rng = np.random.default_rng(seed)
    emptied = np.zeros(len(cells), bool)
    emptied[rng.permutation(len(cells))[: int(round(fraction * len(cells)))]] = True
    return ~emptied[inverse]


def punch_holes(splats: GaussianSplats, cell: float, fraction: float, seed: int = 0) -> GaussianSplats:
    """The splats less every Gaussian whose mean lies in an emptied cell (:func:`hole_keep_mask`); the others are
    kept untouched and in order."""
    keep = hole_keep_mask(splats.means, cell, fraction, seed)
    if not keep.any():
        raise InvalidInputError("the holes emptied every Gaussian (fraction too high?)")
    out = splats.subset(np.flatnonzero(keep))
    out.name = f"{splats.name}-holes"
    return out


def _gaussian_render_config(scene: Scene, threads: int):
    """The render settings of the scene's converted splat map (as :func:`cached_scene_splat_map` sets them)."""
    from verf.maps.gaussians import GaussianRenderConfig
    from verf.maps.gaussians_from_mesh import default_config

    return GaussianRenderConfig(background=tuple(float(x) for x in scene.map.mesh.background),
                                near=1e-3 * default_config(scene).max_spacing, threads=threads)


def gaussian_bad_map(scene: Scene, bad: str, threads: int = 1):
    """``gaussians-jitter`` or ``gaussians-holes`` of the scene, cached as an INRIA ``.ply`` in :func:`cache_dir` by
    a key holding the scene's conversion (its settings and mesh) and the bad map's settings. ``threads``: numba
    threads of the renders (1, as the converted map: the evaluation runs one worker process per core)."""
    from verf.maps.gaussians import GaussianMap, load_ply, save_ply
    from verf.maps.gaussians_from_mesh import cached_scene_splat_map, conversion_identity

    if bad == "gaussians-jitter":
        settings = ("jitter", GAUSSIAN_JITTER_EPSILONS * scene.epsilon, GAUSSIAN_BAD_SEED)
    elif bad == "gaussians-holes":
        settings = ("holes", GAUSSIAN_HOLE_CELL_EPSILONS * scene.epsilon, GAUSSIAN_HOLE_FRACTION, GAUSSIAN_BAD_SEED)
    else:
        raise InvalidInputError(f"unknown Gaussian bad map {bad!r}")
    key = hashlib.sha256(repr((conversion_identity(scene), settings)).encode()).hexdigest()[:12]
    path = cache_dir() / f"{scene.name}-{bad}-{key}.ply"
    rc = _gaussian_render_config(scene, threads)
    if path.is_file():
        return GaussianMap(load_ply(path), rc)
    base = cached_scene_splat_map(scene, threads=threads).splats
    if settings[0] == "jitter":
        splats = jitter_means(base, settings[1], seed=settings[2])
    else:
        splats = punch_holes(base, settings[1], settings[2], seed=settings[3])
    path.parent.mkdir(parents=True, exist_ok=True)
    save_ply(splats, path)  # atomic (a temporary file, then a rename)
    return GaussianMap(load_ply(path), rc)  # what later runs load, exactly


def bad_map(scene: Scene, bad: str, progress: bool = True):
    """(the scene to check at, the bad map) for a name of BAD_MAPS."""
    if bad == "mesh-degraded":
        return scene, degraded_mesh_map(scene)
    if bad == "mesh-jitter":
        return scene, degraded_mesh_map(scene, jitter=0.3 * scene.epsilon, blur_texels=1.0)
    if bad in ("mpi", "mpi-arc"):
        return scene_for_bad_map(scene, bad), fitted_mpi_map(scene, bad, progress)
    if bad in ("gaussians-jitter", "gaussians-holes"):
        return scene, gaussian_bad_map(scene, bad)
    raise InvalidInputError(f"unknown bad map {bad!r}; choose from {', '.join(BAD_MAPS)}")
