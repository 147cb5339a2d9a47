"""How good is the learned map? Fit an MPI per LLFF scene and score it on the held-out views.

Protocol (docs/protocol.md): every 8th view (index % 8 == 0) is held out of fitting.
fern uses its LLFF ``images_8`` with the LLFF poses; fortress and horns use the
NeX images with the NeX calibration (data README). Per scene this reports the
fitting time, the time to render one ~504x378 image, the held-out PSNR, and
the DIS optical-flow magnitude between each held-out photo and the render at
its pose (median and 90th percentile over ``goodFeaturesToTrack`` corners of
the render): a map that is sharp but geometrically off shows up in the flow.

    python benchmarks/map_quality.py --minutes 20            # the full run: ~1 h of CPU
    python benchmarks/map_quality.py --scenes fern --minutes 2 --threads 1   # a smoke test
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import torch

from verf.datasets import PosedImages, load_llff, load_nex
from verf.maps.mpi import MPIMap, load_mpi
from verf.maps.mpi_fit import MPIFitConfig, fit_mpi, psnr

SCENES = ("fern", "fortress", "horns")
REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    env = os.environ.get("VERF_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def load_scene(name: str, data: Path) -> PosedImages:
    """fern: LLFF images_8 + poses_bounds; others: images_nex + NeX calibration, ~504 wide."""
    scene_dir = data / "llff" / name
    return load_llff(scene_dir, factor=8) if (scene_dir / "images_8").is_dir() else load_nex(scene_dir, 504)


def to_gray(image: np.ndarray) -> np.ndarray:
    """float32 RGB (H, W, 3) in [0, 1] -> uint8 grayscale (H, W)."""
    return cv2.cvtColor((np.clip(image, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)


def flow_at_corners(render: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """DIS flow (MEDIUM preset) from the render to the photo, magnitudes at the render's corners (px)."""
    g_render, g_photo = to_gray(render), to_gray(photo)
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(g_render, g_photo, None)
    corners = cv2.goodFeaturesToTrack(g_render, maxCorners=1000, qualityLevel=0.01, minDistance=7, blockSize=7)
    if corners is None:
        return np.zeros(0)
    uv = np.round(corners.reshape(-1, 2)).astype(int)
    return np.linalg.norm(flow[uv[:, 1], uv[:, 0]], axis=1)


def score(mpi: MPIMap, ds: PosedImages) -> dict:
    """Held-out PSNR, render time and flow statistics of a fitted map."""
    psnrs, times, mags = [], [], []
    for i in ds.held_out_indices():
        t = time.perf_counter()
        render = mpi.render(ds.intrinsics[i], ds.world_from_cam[i])
        times.append(time.perf_counter() - t)
        psnrs.append(psnr(render, ds.images[i]))
        mags.append(flow_at_corners(render, ds.images[i]))
    m = np.concatenate(mags) if mags else np.zeros(0)
    return {
        "heldout_indices": ds.held_out_indices().tolist(),
        "heldout_psnr_per_view": [round(p, 3) for p in psnrs],
        "heldout_psnr": float(np.mean(psnrs)),
        "render_s_median": float(np.median(times)),
        "render_size": list(ds.intrinsics[0].shape[::-1]),
        "flow_px_median": float(np.median(m)) if m.size else None,
        "flow_px_p90": float(np.percentile(m, 90)) if m.size else None,
        "flow_points": int(m.size),
    }


def machine(threads: int) -> dict:
    cpu = platform.processor()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "torch_threads": threads,
        "torch": torch.__version__,
        "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu",
        "python": platform.python_version(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    p.add_argument("--minutes", type=float, default=20.0, help="fitting budget per scene (wall clock)")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "maps", help="folder for <scene>.pt")
    p.add_argument("--results", type=Path, default=REPO / "benchmarks" / "results" / "map_quality.json")
    p.add_argument("--data", type=Path, default=None, help="shared/data folder (default: $VERF_SHARED_DATA or ../shared/data)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--resume", action="store_true", help="continue maps already in --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    data = args.data or shared_data()
    config = MPIFitConfig(minutes=args.minutes, seed=args.seed)
    results = {
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine(torch.get_num_threads()),
        "config": asdict(config),
        "protocol": "held-out views: index % 8 == 0; PSNR over the full image; DIS MEDIUM flow render->photo",
        "scenes": {},
    }
    for name in args.scenes:
        ds = load_scene(name, data)
        path = args.out / f"{name}.pt"
        print(f"[{name}] {len(ds)} views {ds.image_size[1]}x{ds.image_size[0]}, fitting {args.minutes} min -> {path}")
        report = fit_mpi(ds, config, path, progress=not args.no_progress, resume=args.resume)
        mpi = load_mpi(path)
        mpi.render(ds.intrinsics[0], ds.world_from_cam[0])  # warm-up before timing
        res = {
            "views": len(ds),
            "train_views": int(len(ds.train_indices())),
            "fit_s": round(report.seconds, 1),
            "fit_steps": report.steps,
            "train_psnr_last_batches": round(report.train_psnr, 3),
            "texture": [mpi.alpha.shape[-1], mpi.alpha.shape[-2]],
            "map": str(path),
            **score(mpi, ds),
        }
        results["scenes"][name] = res
        print(json.dumps({name: res}, indent=1))
    ps = [r["heldout_psnr"] for r in results["scenes"].values()]
    results["mean_heldout_psnr"] = float(np.mean(ps))
    from verf.evaluation.provenance import FLOW, MAPS, write_results
    write_results(args.results, results, MAPS + FLOW + ("verf/datasets",), script=__file__)
    print(f"mean held-out PSNR {results['mean_heldout_psnr']:.2f} dB over {list(results['scenes'])}; wrote {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
