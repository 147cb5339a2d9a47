"""Choosing the learned map's settings on a validation split that is neither train nor held-out.

Held-out views (index % 8 == 0) are the monitors' sensor images and are never used to choose
anything. The validation views are index % 8 == 4 (``PosedImages.validation_indices``). Each
candidate setting is fitted on the remaining views for a fixed number of steps (a step budget,
so a busy machine cannot favour one setting), and scored by its mean PSNR on the validation
views. The candidates are the defaults of ``MPIFitConfig`` and one change each. A change is chosen
only when its mean gain over the defaults, across the scenes, is at least ``--margin`` dB (0.1 dB:
short fits rank settings within about that much of each other by chance); otherwise the defaults
stay. Each scene's own best is reported too. The maps the
benchmarks use are then fitted with the chosen settings on all non-held-out views.

    .venv/bin/python benchmarks/studies/mpi_settings.py --scenes fern --steps 250
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from verf.evaluation.machine import machine_info
from verf.maps.mpi import load_mpi
from verf.maps.mpi_fit import MPIFitConfig, fit_mpi, psnr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from map_quality import load_scene, shared_data  # noqa: E402

CANDIDATES = {
    "default": {},
    "color_groups=2": {"color_groups": 2},
    "color_groups=32": {"color_groups": 32},
    "tv_weight=0.005": {"tv_weight": 0.005},
    "tv_weight=0.15": {"tv_weight": 0.15},
    "lr=0.1": {"lr": 0.1},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["fern"])
    ap.add_argument("--steps", type=int, default=250, help="fitting steps per candidate")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--margin", type=float, default=0.1, help="dB a change must gain over the defaults to be chosen")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "mpi_settings.json")
    ap.add_argument("--rescore", action="store_true", help="only re-decide from the fits stored in --out")
    ap.add_argument("--update", action="store_true", help="add these scenes to the ones stored in --out")
    args = ap.parse_args()
    from verf.evaluation.provenance import MAPS, provenance, relative_paths, write_results
    deps = MAPS + ("verf/datasets",)
    if args.rescore:  # nothing measured anew: the stored provenance stays (stale if this script changed since)
        res = json.loads(args.out.read_text())
        choose(res, args.margin)
        res["rescored"] = f"chosen again with --margin {args.margin}"
        args.out.write_text(json.dumps(relative_paths(res), indent=1))
        return
    torch.set_num_threads(args.threads)
    res = {"command": "python benchmarks/studies/mpi_settings.py " + " ".join(sys.argv[1:]), "machine": machine_info(),
           "protocol": "fit on views with index % 8 not in (0, 4); PSNR on index % 8 == 4; held-out views unused",
           "steps": args.steps, "scenes": {}}
    if args.update and args.out.is_file():
        before = json.loads(args.out.read_text())
        if before.get("steps") != args.steps:
            raise SystemExit(f"--update needs the same --steps as the stored run ({before.get('steps')})")
        if (before.get("provenance") or {}).get("source_sha256") != provenance(deps, __file__)["source_sha256"]:
            raise SystemExit(f"{args.out} was measured on other code: run every scene again, without --update")
        res["scenes"] = before["scenes"]
        res["command"] = before["command"] + "; then " + res["command"]
    for name in args.scenes:
        ds = load_scene(name, args.data or shared_data())
        val = ds.validation_indices()
        train = np.setdiff1d(ds.train_indices(), val)
        rows = {}
        for cand, change in CANDIDATES.items():
            cfg = replace(MPIFitConfig(steps=args.steps, minutes=None), **change)
            t0 = time.time()
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "map.pt"
                fit_mpi(ds, cfg, path, train_indices=train, progress=False)
                mpi = load_mpi(path)
                scores = [psnr(mpi.render(ds.intrinsics[i], ds.world_from_cam[i]), ds.images[i]) for i in val]
            rows[cand] = {"change": change, "validation_psnr": float(np.mean(scores)),
                          "per_view": [round(float(p), 3) for p in scores], "wall_s": round(time.time() - t0, 1)}
            print(name, cand, f"{rows[cand]['validation_psnr']:.2f} dB", flush=True)
        res["scenes"][name] = {"train_views": train.tolist(), "validation_views": val.tolist(), "candidates": rows}
        choose(res, args.margin)
        write_results(args.out, res, deps, script=__file__, indent=1)  # each scene as it finishes
    res["defaults"] = asdict(MPIFitConfig())
    write_results(args.out, res, deps, script=__file__, indent=1)
    print("written", args.out)


def choose(res: dict, margin: float) -> None:
    """Per scene the best candidate and the chosen one (a change only when it gains ``margin`` dB); overall, the
    most frequent choice."""
    res["margin_db"] = margin
    for name, sc in res["scenes"].items():
        rows = sc["candidates"]
        best = max(rows, key=lambda k: rows[k]["validation_psnr"])
        gain = rows[best]["validation_psnr"] - rows["default"]["validation_psnr"]
        sc.update(best=best, gain_over_default_db=gain, chosen=best if gain >= margin else "default")
        print(name, "best:", best, f"(+{gain:.2f} dB)", "chosen:", sc["chosen"], flush=True)
    # over the scenes: the change with the largest mean gain over the defaults, if that gain reaches the margin
    names = list(next(iter(res["scenes"].values()))["candidates"])
    gains = {c: float(np.mean([sc["candidates"][c]["validation_psnr"] - sc["candidates"]["default"]["validation_psnr"]
                               for sc in res["scenes"].values()])) for c in names if c != "default"}
    best = max(gains, key=gains.get)
    res["mean_gain_over_default_db"] = gains
    res["chosen"] = best if gains[best] >= margin else "default"
    print("over the scenes:", {k: round(v, 2) for k, v in gains.items()}, "chosen:", res["chosen"], flush=True)


if __name__ == "__main__":
    main()
