"""Does the map support a verdict at the estimate? Signals every map gives, and the gate they feed.

A monitor compares the sensor image with the map's render. Where the map renders the scene badly (a
ghosted multiplane image seen from far off its reference view, a splat scene with holes, a radiance
field that never saw this corner) the comparison still produces numbers, and the monitors decide on
them with confidence. This module measures, on every frame, how well the map supports that comparison:

- ``appearance``: zero-mean normalised cross-correlation (ZNCC) of small grey patches of the render and
  the photo around each forward-backward-consistent match. ZNCC ignores gain and offset, so exposure and
  white balance do not lower it; ghosting, blur, wrong texture and wrong geometry do.
- ``support``: the fraction of the render's good features that are consistent *and* look alike
  (ZNCC >= ``agree_ncc``), and their spread over a 4x4 grid of the image (points in one corner cannot
  constrain a pose).
- ``pnp_support``: the fraction of the good features that end as inliers of the pose solved from the
  map's depth (``stereo.map_depth_pose``), when it was solved: a map whose geometry is wrong at the
  estimate leaves few.
- ``pnp_inliers``: the fraction of the points placed on the map's depth that are inliers of that pose.
  Where the map's geometry is noisy (surfaces moved by a fraction of epsilon, as a splat fit that did not
  converge leaves them) the points still match in flow and look alike, so the support stays, but they no
  longer fit one pose: on the development sources this fraction fell from 0.77-1.0 (10th percentile, good
  maps) to a median of 0.48 on Gaussians jittered by 0.3 epsilon, whose map-depth poses were 0.38 epsilon off
  (median), while the pose's own first-order uncertainty said 0.02.
- the map's own view of itself, when it has one: ``scene_map.reliability(intrinsics, world_from_cam)``
  (the optional hook of :class:`verf.maps.base.SceneMap`), a dict of figures; a ``"score"`` in [0, 1] is the
  fraction of the render the map vouches for. The MPI gives its distance from the reference view and from
  its training cameras in baselines; the Gaussians the fraction of pixels covered by opaque splats and of
  holes. ``verf map-check`` reports them. The monitors do not call the hook on every check: the Gaussians'
  costs a second render, and on the development sources the signals every map gives (the PnP support) kept
  every bad map from accepting an estimate 1.25 epsilon off (benchmarks/results/map_reliability.json), so no
  bound on the hook's figures could be chosen from data. A caller that wants it passes them to ``map_failure``.

``map_failure`` turns them into "cannot verify: the map is unreliable here (...)" with the figure that
failed. Every bound was chosen on development sources with known truth (the built-in room and terrain,
the room's bad maps, LLFF fern with a full and a short fit; ``benchmarks/map_reliability.py``, seed 1),
never on the tables they are scored on (seed 0). Only the PnP support and inlier fraction bind by default; the
others are measured and reported in every verdict's ``extras["reliability"]``, and a caller may bound them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from verf.config_checks import check_types
from verf.flow.classical import to_gray_u8
from verf.monitors.base import check_config

PATCH_RADIUS = 4
"""Patches of (2 r + 1)^2 = 81 pixels: big enough for a stable correlation, small enough to stay on one surface."""
GRID = 4
"""The spread is counted on a GRID x GRID grid of the image."""
AGREE_NCC = 0.5
"""A consistent match whose patches correlate at least this much (ZNCC) counts as agreeing in appearance."""


@dataclass(frozen=True)
class ReliabilityConfig:
    """When the map cannot support a verdict at the estimate (each bound None: not checked)."""

    min_median_ncc: float | None = None
    """Fewest median ZNCC of the render's and the photo's patches over the consistent matches. Not checked by default:
    on the development sources no bound on it refused a bad-map test that ``min_pnp_support`` let through without
    costing the good maps more than 1 % of their verified tests (benchmarks/results/map_reliability.json)."""
    min_support: float | None = None
    """Fewest good features that are consistent and agree in appearance, as a fraction of all good features (not
    checked by default, as ``min_median_ncc``)."""
    min_spread: float | None = None
    """Fewest grid cells holding an agreeing match, as a fraction of the cells holding a good feature (not checked by
    default, as ``min_median_ncc``)."""
    min_pnp_support: float | None = 0.25
    """Fewest good features that are inliers of the pose solved from the map's depth, as a fraction. Good maps give a
    median of 0.67-0.97; the ghosted real capture of issue 19 gave 0.09-0.20. Chosen with ``min_pnp_inliers``
    (below)."""
    min_pnp_inliers: float | None = 0.65
    """Fewest of the points placed on the map's depth that are inliers of the pose solved from them, as a fraction.
    0.25 and 0.65 (with ``min_pnp_support``): the strictest pair on a grid that cost the development sources' good
    maps at most 1 % of their verified tests and left the fewest bad-map estimates 1.25 epsilon off accepted (none)
    (benchmarks/map_reliability.py choose, seed 1; the figures are in benchmarks/results/map_reliability.json)."""
    min_map_score: float | None = 0.5
    """Fewest of the render the map itself vouches for (its ``reliability`` hook's ``score``), when a caller
    measured it (``verf map-check``)."""
    gate: bool = True
    """False: measure and report the signals (a verdict's extras["reliability"]), never refuse on them."""

    def __post_init__(self) -> None:
        check_types(self)
        check_config(self, fractions=tuple(k for k in ("min_support", "min_spread", "min_pnp_support",
                                                        "min_pnp_inliers", "min_map_score")
                                           if getattr(self, k) is not None))
        if self.min_median_ncc is not None and not -1.0 <= self.min_median_ncc <= 1.0:
            from verf.errors import InvalidInputError

            raise InvalidInputError(f"ReliabilityConfig.min_median_ncc must lie in [-1, 1], got {self.min_median_ncc}")


def patch_ncc(gray0: np.ndarray, pts0: np.ndarray, gray1: np.ndarray, pts1: np.ndarray,
              radius: int = PATCH_RADIUS) -> np.ndarray:
    """(N,) ZNCC of the (2r+1)^2 patches of two grey images around matched points (bilinear, sub-pixel); a patch
    without variance (a flat wall, a saturated sky) gives 0: it says nothing either way."""
    if len(pts0) == 0:
        return np.zeros(0)
    d = np.arange(-radius, radius + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d)
    offs = np.stack([dx.ravel(), dy.ravel()], axis=1)  # (P, 2)

    def sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
        xy = pts[:, None, :].astype(np.float32) + offs[None]  # (N, P, 2): one map row per point
        v = cv2.remap(gray, np.ascontiguousarray(xy[..., 0]), np.ascontiguousarray(xy[..., 1]), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REFLECT)
        return v.astype(np.float64)

    a, b = sample(gray0.astype(np.float32), pts0), sample(gray1.astype(np.float32), pts1)
    a -= a.mean(axis=1, keepdims=True)
    b -= b.mean(axis=1, keepdims=True)
    sa, sb = (a * a).sum(axis=1), (b * b).sum(axis=1)
    out = np.zeros(len(pts0))
    ok = (sa > 0.25 * a.shape[1]) & (sb > 0.25 * a.shape[1])  # both patches vary by more than half a grey level
    out[ok] = (a[ok] * b[ok]).sum(axis=1) / np.sqrt(sa[ok] * sb[ok])
    return out


def _cells(pts: np.ndarray, width: int, height: int) -> set[int]:
    if len(pts) == 0:
        return set()
    cx = np.clip((pts[:, 0] / width * GRID).astype(int), 0, GRID - 1)
    cy = np.clip((pts[:, 1] / height * GRID).astype(int), 0, GRID - 1)
    return set((cy * GRID + cx).tolist())


def appearance_signals(render: np.ndarray, sensor_gray: np.ndarray, features: np.ndarray, points: np.ndarray,
                       points_sensor: np.ndarray, width: int, height: int) -> tuple[dict, np.ndarray]:
    """The map-agnostic signals of one observation, ``ncc_median``, ``support`` and ``spread`` (see the module),
    and the per-point ZNCC."""
    ncc = patch_ncc(to_gray_u8(render), points, sensor_gray, points_sensor)
    n = max(len(features), 1)
    agree = ncc >= AGREE_NCC
    feature_cells = _cells(features, width, height)
    spread = len(_cells(points[agree], width, height)) / max(len(feature_cells), 1)
    return {"ncc_median": float(np.median(ncc)) if len(ncc) else 0.0, "support": float(agree.sum() / n),
            "spread": float(spread)}, ncc


def map_hook_signals(scene_map, intrinsics, world_from_cam: np.ndarray) -> dict:
    """The map's own ``reliability`` at the pose, as plain finite floats; {} for a map without the hook or one whose
    hook fails (the map-agnostic signals still decide)."""
    hook = getattr(scene_map, "reliability", None)
    if not callable(hook):
        return {}
    try:
        out = hook(intrinsics, world_from_cam)
    except Exception:  # a broken optional hook must not break a check: the other signals still hold
        return {}
    if not isinstance(out, dict):
        return {}
    return {f"map_{k}": float(v) for k, v in out.items()
            if isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(float(v))}


def map_failure(signals: dict, config: ReliabilityConfig) -> str | None:
    """Why the map cannot support a verdict here, with the figure that failed, or None."""
    checks = (
        ("ncc_median", config.min_median_ncc, "the render and the photo look alike by a median patch correlation of "
         "{v:.2f} at the matched points, at least {b:g} needed"),
        ("support", config.min_support, "only {p:.0f} % of the render's features match the photo in flow and "
         "appearance, at least {pb:.0f} % needed"),
        ("spread", config.min_spread, "the matches that agree cover {p:.0f} % of the image's textured area, at least "
         "{pb:.0f} % needed"),
        ("pnp_support", config.min_pnp_support, "only {p:.0f} % of the render's features fit one pose on the map's "
         "depth, at least {pb:.0f} % needed"),
        ("pnp_inliers", config.min_pnp_inliers, "only {p:.0f} % of the points placed on the map's depth fit the "
         "pose solved from them, at least {pb:.0f} % needed: the map's geometry is off here"),
        ("map_score", config.min_map_score, "the map vouches for only {p:.0f} % of its render here, at least {pb:.0f} "
         "% needed"),
    )
    for key, bound, text in checks:
        v = signals.get(key)
        if bound is None or v is None:
            continue
        if not v >= bound:
            return "cannot verify: the map is unreliable here (" + text.format(v=v, b=bound, p=100 * v, pb=100 * bound) + ")"
    return None


def pnp_support(n_features: int, depth) -> float | None:
    """Inliers of the map-depth pose over the good features, or None when no pose was solved."""
    if depth is None or depth.solution is None or n_features <= 0:
        return None  # no pose: the monitors say so in their own words
    return float(depth.solution.inliers.sum()) / n_features


def pnp_inliers(depth) -> float | None:
    """Inliers of the map-depth pose over the points it was solved from, or None when no pose was solved."""
    if depth is None or depth.solution is None or depth.n_valid <= 0:
        return None
    return float(depth.solution.inliers.sum()) / depth.n_valid


def assess(obs, depth, config: ReliabilityConfig) -> tuple[dict, str | None]:
    """The signals of an observation (``observe`` measured the map-agnostic ones) with the map-depth pose's support
    added when ``depth`` was solved, and why the map cannot support a verdict here (None: it can, or the gate is
    off)."""
    signals = dict(obs.extras.get("reliability", {}))
    for key, s in (("pnp_support", pnp_support(obs.n_features, depth)), ("pnp_inliers", pnp_inliers(depth))):
        if s is not None:
            signals[key] = s
    return signals, (map_failure(signals, config) if config.gate and signals else None)
