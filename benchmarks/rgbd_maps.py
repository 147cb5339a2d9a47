"""A Gaussian map fused from an RGB-D run, and how well verf verifies against it: results/rgbd_maps.json.

    .venv/bin/python benchmarks/rgbd_maps.py [--folder runs/rgbd_maps/room] [--n-tests 100] [--workers 1]
        [--refine-minutes 3] [--out benchmarks/results/rgbd_maps.json] [--run FOLDER/..] [--no-evaluate]

1. Exports the built-in room as a TUM RGB-D folder (``verf scene-export room FOLDER --format tum-rgbd``: all
   120 frames, Kinect-like noisy depth with holes, motion blur and exposure drift, exact poses), unless FOLDER
   already holds one.
2. Fuses the map as ``verf map-fit FOLDER map.ply`` does (``verf.maps.rgbd_fusion.fuse_rgbd``, default settings,
   every 8th frame held out), then refines it against the training photos for ``--refine-minutes`` (the default
   ``RGBDFusionConfig.refine_minutes``; 0: off), timed, records the held-out PSNR before and after the
   refinement, and checks the written map (``verf.evaluation.map_check.check_map``: held-out PSNR).
3. Runs ``verf evaluate --dataset FOLDER --map map.ply --sensor-views held-out --n-tests N --variants translation
   --methods disparity verf-pnp verf-light verf-fused verf-fused-safe`` through the Python API.

The fusion's time on a 700-frame run is extrapolated from the stages' times here: loading grows with the frames,
the fusion and the colour fit are bounded by the keyframe and fit-view counts (and grow with the pixel count),
the refinement by its minutes, and the closing map-check grows with the held-out frames and the pixel count.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
METHODS = ("disparity", "verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, default=ROOT / "runs" / "rgbd_maps" / "room")
    ap.add_argument("--n-tests", type=int, default=100)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--epsilon", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine-minutes", type=float, default=None,
                    help="refinement budget after the fusion (default: RGBDFusionConfig's; 0: off)")
    ap.add_argument("--out", type=Path, default=RESULTS / "rgbd_maps.json", help="the results file to write")
    ap.add_argument("--run", type=Path, default=None,
                    help="folder for map.ply, map_check/ and evaluate/ (default: the folder above --folder)")
    ap.add_argument("--no-evaluate", action="store_true", help="stop after the map-check (no verf evaluate)")
    args = ap.parse_args(argv)

    from verf.datasets import load_dataset
    from verf.datasets.evaluation import photo_source
    from verf.datasets.tum_rgbd import is_tum_rgbd_dir
    from verf.evaluation import EvaluateConfig, evaluate
    from verf.evaluation.map_check import check_map
    from verf.evaluation.provenance import loaded_sources, write_results
    from verf.evaluation.runner import MonitorSet
    from verf.maps.rgbd_fusion import RGBDFusionConfig, fuse_rgbd
    from verf.cli import FIT_CHECK_MAX_SIDE, FIT_CHECK_MAX_VIEWS
    from verf.scenes import build_scene
    from verf.scenes.export import export_tum_rgbd

    folder = args.folder
    t = time.perf_counter()
    if not is_tum_rgbd_dir(folder):
        export_tum_rgbd(build_scene("room"), folder)
    export_s = time.perf_counter() - t
    run = args.run or folder.parent
    map_path = run / "map.ply"

    t0 = time.perf_counter()
    ds = load_dataset(folder)
    load_s = time.perf_counter() - t0
    cfg = RGBDFusionConfig()
    if args.refine_minutes is not None:
        cfg = dataclasses.replace(cfg, refine_minutes=args.refine_minutes)
    report = fuse_rgbd(ds, cfg, map_path)
    fit_s = time.perf_counter() - t0
    t = time.perf_counter()
    # as map-fit closes: at most 640 px, the reliability probes at 24 held-out views at most
    check = check_map(map_path, folder, out=run / "map_check", epsilon=args.epsilon, max_side=FIT_CHECK_MAX_SIDE,
                      max_views=FIT_CHECK_MAX_VIEWS)
    check_s = time.perf_counter() - t
    psnr = [q["psnr"] for q in check["per_view"]]

    # a 700-frame run at 640x480: loading x700/N, fusion and fit x(pixels), both bounded in frames
    h, w = ds.image_size
    px = 640 * 480 / (h * w)
    sec = report.seconds
    fusion_s = sum(sec.get(k, 0.0) for k in ("keyframes", "fuse", "filter", "splats"))
    fit_colour_s = sec.get("colour_fit", 0.0) + sec.get("view_dependent", 0.0)
    est_700 = load_s * 700 / len(ds) * px + fusion_s * px + fit_colour_s * px + sec.get("write", 0.0)
    refine_s = sec.get("refine", 0.0)  # bounded by its minutes, whatever the frame count
    held_700 = (sec.get("heldout_psnr", 0.0) + sec.get("heldout_psnr_after_refine", 0.0)) * 700 / len(ds) * px
    # the closing check: PSNR at every held-out frame, the reliability probes at FIT_CHECK_MAX_VIEWS of them at most
    held_now, held_then = len(check["views"]), len(range(0, 700, 8))
    psnr_view_s = sec.get("heldout_psnr", 0.0) / max(held_now, 1)
    probe_view_s = max(check_s / max(len(check["reliability_views"]), 1) - psnr_view_s, 0.0)
    check_700 = (psnr_view_s * held_then + probe_view_s * min(held_then, FIT_CHECK_MAX_VIEWS)) * px
    total_700 = est_700 + refine_s + held_700 + check_700

    variant = None
    if not args.no_evaluate:
        src, views = photo_source(folder, map_path, "held-out", args.epsilon)
        config = EvaluateConfig(n_tests=args.n_tests, seed=args.seed, variants=("translation",),
                                workers=args.workers, monitors=MonitorSet(methods=METHODS))
        t = time.perf_counter()
        res = evaluate(src, config, run / "evaluate", command="benchmarks/rgbd_maps.py (verf evaluate --dataset "
                       f"{folder} --map {map_path} --sensor-views held-out --n-tests {args.n_tests} --variants "
                       f"translation --methods {' '.join(METHODS)})", overwrite=True, view_indices=views)
        eval_s = time.perf_counter() - t
        variant = res["variants"]["translation"]

    out = {
        "what": "the exported room as a TUM RGB-D run (120 frames, 504x378, Kinect-like depth): a Gaussian map fused "
                "from its depth and poses by verf map-fit (rgbd-fusion), its held-out PSNR, and verf evaluate on the "
                "held-out frames against it",
        "dataset": {"folder": str(folder), "frames": len(ds), "size": [w, h], "held_out": [int(i) for i in
                                                                                            ds.held_out_indices()],
                    "export_seconds": export_s},
        "machine": {"cpus": os.cpu_count(), "note": "2 cores shared with other jobs"},
        "map_fit": {
            "config": dataclasses.asdict(cfg),
            "seconds_total": fit_s, "seconds_load": load_s, "seconds_stages": sec,
            "n_gaussians": report.n_gaussians, "voxel_size_m": report.voxel_size, "keyframes": len(report.keyframes),
            "voxels": report.voxels,
            "heldout_psnr_db": report.heldout_psnr,
            "estimated_seconds_700_frames_640x480": est_700,
            "refine": {k: report.refine.get(k) for k in ("ran", "why_not", "minutes", "seconds", "steps",
                                                         "heldout_psnr_before", "heldout_psnr_after",
                                                         "train_psnr_last_steps", "n_gaussians")},
            "refine_seconds": refine_s,
            "heldout_psnr_db_before_refine": report.refine.get("heldout_psnr_before"),
            "estimated_seconds_700_frames_640x480_with_refine_and_check": total_700,
        },
        "map_check": {"seconds": check_s, "heldout_psnr_db_mean": float(np.mean(psnr)),
                      "heldout_psnr_db": psnr, "ssim_mean": float(np.mean([q["ssim"] for q in check["per_view"]])),
                      "reliability_pass_fraction": check["reliability_pass_fraction"],
                      "sentence": check["sentence"]},
        "evaluate": None if variant is None else {
            "seconds": eval_s, "n_tests": args.n_tests, "epsilon_m": args.epsilon, "workers": args.workers,
            "methods": list(METHODS), "summary": variant["summary"], "table_markdown": variant["table_markdown"],
            "run_folder": str(run / "evaluate")},
    }
    written = write_results(args.out, out, loaded_sources(), script=__file__)  # the verf code it ran
    if variant is not None:
        print(variant["table_markdown"])
    print(json.dumps({k: written["map_fit"][k] for k in (
        "seconds_total", "n_gaussians", "heldout_psnr_db_before_refine", "heldout_psnr_db", "refine_seconds",
        "estimated_seconds_700_frames_640x480", "estimated_seconds_700_frames_640x480_with_refine_and_check")},
        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
