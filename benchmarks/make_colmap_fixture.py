"""Make tests/fixtures/colmap_fern/sparse/0: a COLMAP model that COLMAP itself wrote, from fern's 20 photos.

Runs pycolmap's SIFT feature extraction, exhaustive matching and incremental mapping on the CPU on
``shared/data/llff/fern/images_8`` (504x378, one shared SIMPLE_RADIAL camera), then writes the
largest model in COLMAP's binary format (cameras.bin, images.bin, points3D.bin, and rigs.bin /
frames.bin as COLMAP 3.12+ writes them) and a summary to ``made_by.json`` beside ``sparse/``. The
images are not copied: the tests read them from the shared data folder and skip when it is absent.

    .venv/bin/python benchmarks/make_colmap_fixture.py [--images DIR] [--out DIR]

Single-threaded with fixed seeds (COLMAP's RANSAC uses its own seeded generator when ``num_threads``
is 1): reruns with pycolmap 4.2.1 wrote byte-identical model files. About 15-25 s on two cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_IMAGES = ROOT.parent / "shared" / "data" / "llff" / "fern" / "images_8"
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "colmap_fern" / "sparse" / "0"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, default=DEFAULT_IMAGES, help="fern's images_8 folder")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="model folder to write")
    ap.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model of the one shared camera")
    args = ap.parse_args()
    if not args.images.is_dir():
        print(f"image folder {args.images} not found", file=sys.stderr)
        return 1
    pycolmap.set_random_seed(0)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        db = tmp / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = args.camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = 1
        extraction.sift.max_num_features = 2048
        pycolmap.extract_features(
            db, args.images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
            extraction_options=extraction, device=pycolmap.Device.cpu,
        )
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = 1
        opts.random_seed = 0
        models = pycolmap.incremental_mapping(db, args.images, tmp / "sparse", options=opts)
        if not models:
            print("incremental mapping made no model", file=sys.stderr)
            return 1
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        if args.out.exists():
            shutil.rmtree(args.out)
        args.out.mkdir(parents=True)
        rec.write_binary(str(args.out))
    elapsed = time.perf_counter() - t0
    cam = next(iter(rec.cameras.values()))
    summary = {
        "pycolmap": pycolmap.__version__,
        "registered_images": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        "camera": {"model": cam.model.name, "width": cam.width, "height": cam.height,
                   "params": np.asarray(cam.params).round(6).tolist()},
        "seconds": round(elapsed, 1),
    }
    summary["command"] = "python benchmarks/make_colmap_fixture.py"
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out == DEFAULT_OUT:
        (DEFAULT_OUT.parents[1] / "made_by.json").write_text(text + "\n")  # beside sparse/, not in the model
    print(f"wrote {sorted(p.name for p in args.out.iterdir())} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
