"""``verf map-check MAP DATASET``: can this map support verification, and how far from its views?

Three answers, each measured on the dataset's own photos and poses:

1. **Image quality**: PSNR and SSIM of the map's render against each held-out photo (every 8th view;
   every view when the map was fitted on all of them).
2. **Reliability around the views**: at each view, and at poses 1 and 2 epsilon away in random
   directions, VERF-PnP checks the photo against the map with the map-reliability gate off and records its
   signals (``verf.monitors.reliability``); the fraction of checks the gate would let through, per
   distance, is how far from these views the map supports a verdict.
3. **The capture's geometry**: how far the cameras' viewing directions spread. A multiplane image holds a
   forward-facing capture only; a capture that circles its subject (the instant-ngp fox) needs 3D Gaussians.

It ends with one plain sentence, writes ``map_check.json`` and a figure, and ``verf map-fit`` runs it when a fit
finishes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from verf.datasets.options import DatasetOptions
from verf.errors import InvalidInputError
from verf.maps.gaussian_fit import FORWARD_FACING_DEG as MAX_FORWARD_FACING_DEG  # the one bound map-fit's auto uses
SUPPORT_FRACTION = 0.9
"""The map 'supports verification' at a distance where at least this fraction of checks pass its gate."""


@dataclass
class CaptureGeometry:
    max_view_angle_deg: float
    """Largest angle between a camera's optical axis and the mean axis."""
    forward_facing: bool

    def sentence(self) -> str | None:
        if self.forward_facing:
            return None
        return (f"this capture is not forward-facing enough for a multiplane image: its cameras look up to "
                f"{self.max_view_angle_deg:.0f} degrees away from their mean direction (an MPI holds up to about "
                f"{MAX_FORWARD_FACING_DEG:.0f}); fit 3D Gaussians instead")


def capture_geometry(world_from_cam: np.ndarray) -> CaptureGeometry:
    """How far the viewing directions of a capture spread (OpenCV cameras: the optical axis is +z)."""
    from verf.poses import view_spread_deg

    worst = view_spread_deg(world_from_cam)
    return CaptureGeometry(worst, worst <= MAX_FORWARD_FACING_DEG)


def image_quality(scene_map, dataset, views) -> list[dict]:
    """PSNR and SSIM of the map's render at each view against its photo."""
    from skimage.metrics import structural_similarity

    out = []
    for i in views:
        render = scene_map.render(dataset.intrinsics[i], dataset.world_from_cam[i])
        photo = dataset.images[i]
        mse = float(np.mean((render.astype(np.float64) - photo) ** 2))
        out.append({"view": int(i), "psnr": -10 * math.log10(max(mse, 1e-12)),
                    "ssim": float(structural_similarity(photo, render, channel_axis=2, data_range=1.0))})
    return out


def reliability_around(scene_map, dataset, views, epsilon: float, distances=(0.0, 1.0, 2.0), per_view: int = 2,
                       seed: int = 0) -> list[dict]:
    """Map-reliability signals of VERF-PnP's checks at each view and at poses ``distances`` epsilon away."""
    from dataclasses import replace

    from verf.monitors import PnPMonitorConfig, VerfPnP
    from verf.monitors.reliability import ReliabilityConfig, map_failure, map_hook_signals

    cfg = PnPMonitorConfig()
    bounds = cfg.reliability
    monitor = VerfPnP(replace(cfg, reliability=ReliabilityConfig(gate=False)))
    rng = np.random.default_rng(seed)
    rows = []
    for i in views:
        for d in distances:
            for _ in range(1 if d == 0 else per_view):
                T = np.array(dataset.world_from_cam[i], float)
                u = rng.normal(size=3)
                T[:3, 3] += d * epsilon * u / np.linalg.norm(u)
                v = monitor.check(dataset.images[i], T, dataset.intrinsics[i], epsilon, scene_map)
                signals = {**v.extras.get("reliability", {}), **map_hook_signals(scene_map, dataset.intrinsics[i], T)}
                why = v.reason if not v.verified else map_failure(signals, bounds)
                rows.append({"view": int(i), "distance_eps": float(d), "passes": why is None, "why": why,
                             **{k: float(x) for k, x in signals.items()}})
    return rows


def check_map(map_path: str | Path, dataset_path: str | Path, out: str | Path | None = None,
              epsilon: float = 0.05, distances=(0.0, 1.0, 2.0), per_view: int = 2, max_side: int | None = None,
              max_views: int | None = None, options: DatasetOptions = DatasetOptions()) -> dict:
    """Run the three checks; write ``map_check.json`` and ``map_check.png`` into ``out`` (default: beside the map).
    ``distances`` (epsilon) and ``per_view`` (random directions at each distance) set the poses around each view;
    ``max_side``: the photos are shrunk so that their long side is at most this (None: as loaded); ``max_views``: the
    reliability checks (five VERF-PnP checks a view) run at most at this many of the views, evenly spread over them
    (PSNR and SSIM at every view; None: all); ``options``: how the dataset is read (``--data.*``)."""
    if max_views is not None and (not isinstance(max_views, int) or max_views < 1):
        raise InvalidInputError(f"max_views must be a positive integer or None, got {max_views!r}")
    from verf.datasets.evaluation import seen_in_fitting, shrink
    from verf.datasets.options import read_dataset
    from verf.io import load_map

    ds = shrink(read_dataset(dataset_path, options), max_side)
    scene_map = load_map(str(map_path))
    held = [int(i) for i in ds.held_out_indices()]
    fitted = set(seen_in_fitting(ds, range(len(ds)), scene_map, map_path) or ())
    if fitted & set(held):  # fitted on them (--no-held-out): check the views it was not
        held = [i for i in range(len(ds)) if i not in fitted] or held
    views = held or list(range(len(ds.images)))
    geometry = capture_geometry(ds.world_from_cam)
    quality = image_quality(scene_map, ds, views)
    checked = views if max_views is None or len(views) <= max_views else \
        [views[int(k)] for k in np.linspace(0, len(views) - 1, max_views).round()]
    rel = reliability_around(scene_map, ds, checked, epsilon, distances, per_view)
    by_distance = {}
    for d in sorted({r["distance_eps"] for r in rel}):
        rs = [r for r in rel if r["distance_eps"] == d]
        by_distance[f"{d:g}"] = float(np.mean([r["passes"] for r in rs]))
    reach = None  # the farthest distance up to which every distance passes
    for d in sorted(by_distance, key=float):
        if by_distance[d] < SUPPORT_FRACTION:
            break
        reach = float(d)
    psnr = float(np.mean([q["psnr"] for q in quality]))
    wrong_representation = bool(geometry.sentence()) and type(scene_map).__name__ == "MPIMap"
    if wrong_representation:
        sentence = geometry.sentence()
    elif reach is None:
        sentence = (f"this map does not support verification at these views: only {100 * by_distance.get('0', 0):.0f} "
                    f"% of checks at the views themselves pass its reliability gate (held-out PSNR {psnr:.1f} dB)")
    else:
        sentence = (f"this map supports verification within {reach:g} epsilon ({reach * epsilon:g} "
                    f"{ds.units.split(' (')[0]}) of these views (held-out PSNR {psnr:.1f} dB)")
    result = {"map": str(map_path), "dataset": str(dataset_path), "epsilon": epsilon, "max_side": max_side,
              "image_size": list(ds.image_size[::-1]), "views": views, "reliability_views": checked,
              "heldout_psnr": psnr, "heldout_ssim": float(np.mean([q["ssim"] for q in quality])),
              "per_view": quality, "reliability_pass_fraction": by_distance,
              "capture": {"max_view_angle_deg": geometry.max_view_angle_deg,
                          "forward_facing": geometry.forward_facing}, "checks": rel,
              "supports_verification": reach is not None and not wrong_representation, "reach_epsilon": reach,
              "sentence": sentence}
    out = Path(out) if out is not None else Path(map_path).with_suffix("")
    out.mkdir(parents=True, exist_ok=True)
    from verf.monitors.base import strict_jsonable

    _plot(result, out / "map_check.png")  # first: a failed plot leaves no JSON that claims a finished check
    (out / "map_check.json").write_text(json.dumps(strict_jsonable(result), indent=2))
    return result


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    q = result["per_view"]
    a.bar([str(x["view"]) for x in q], [x["psnr"] for x in q], color="tab:blue")
    a.set_xlabel("held-out view")
    a.set_ylabel("PSNR (dB)")
    a.set_title(f"render against photo (mean {result['heldout_psnr']:.1f} dB)")
    d = list(result["reliability_pass_fraction"])
    b.plot([float(x) for x in d], [result["reliability_pass_fraction"][x] for x in d], "o-", color="tab:purple")
    b.axhline(SUPPORT_FRACTION, color="k", ls=":", lw=0.8)
    b.set_ylim(-0.02, 1.02)
    b.set_xlabel("distance from the view (epsilon)")
    b.set_ylabel("checks the map supports")
    b.set_title("map reliability around the views")
    fig.suptitle(result["sentence"], fontsize=8, wrap=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
