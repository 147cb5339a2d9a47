"""3D Gaussian maps fitted on the CPU (``verf map-fit --representation gaussians``), and how verf verifies with them.

    .venv/bin/python benchmarks/gaussian_fit.py fit fox|fern|horns|room     (one at a time, on a quiet machine)
    .venv/bin/python benchmarks/gaussian_fit.py evaluate fox|fern|horns     (after the fits; an LLFF scene needs
                                                                            runs/bad-maps/NAME, its MPI's run)
    .venv/bin/python benchmarks/gaussian_fit.py collect               (writes results/gaussian_fit.json)

``fit`` runs the command a user runs, ``verf map-fit DATASET runs/gaussian_fit/NAME/map.ply ...``, timed from the
shell's view (loading, fitting, writing and the closing ``verf map-check`` included), and records it with the
provenance of the fitting code in ``runs/gaussian_fit/NAME/results.json``:

- fox: ``../shared/data/instant_ngp/fox`` (50 photos around the object, 1080x1920), ``--minutes 27`` and the
  default representation (auto picks Gaussians: the capture is not forward-facing); the issue's bar is 30 minutes.
- fern, a development scene, and horns, a test scene (``../shared/data/llff/NAME``, 504x378):
  ``--representation gaussians --minutes 10``, the time budget of their MPIs (``runs/maps/NAME.pt``,
  ``verf map-fit ... --minutes 10``). Horns was fitted and evaluated once, after every setting was fixed.
- room: the built-in room exported as a COLMAP model of its renders (``verf scene-export room ... --format colmap``),
  ``--representation gaussians --minutes 6``.

Every 8th view is held out of every fit. ``evaluate`` runs ``verf evaluate --dataset ... --map NAME/map.ply
--sensor-views held-out`` (seed 0, 200 tests per variant, the default methods) into ``runs/gaussian_fit/NAME/evaluate``:
for the fox with ``--max-side 504 --epsilon 0.1`` (the photos shrunk to LLFF's size; 0.1 units is about 3 % of the
camera's distance to the fox, as LLFF's 0.05 is of its nearest depth); for an LLFF scene exactly as
``benchmarks/bad_maps.py`` evaluates its MPI, so the two tables are paired test by test. ``collect`` measures the
held-out PSNR of every map at the photos' full loaded size (Gaussians and the scene's MPI on the same views) and writes
``results/gaussian_fit.json`` with the fits, the tables, and McNemar's test between the Gaussian map and the MPI.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
RUNS = ROOT / "runs" / "gaussian_fit"
DATA = Path(os.environ.get("VERF_SHARED_DATA", ROOT.parent / "shared" / "data"))
LLFF = ("fern", "horns")
"""LLFF scenes fitted as Gaussians beside their MPIs: ``runs/maps/NAME.pt``, evaluated by bad_maps.py into
``runs/bad-maps/NAME``."""
METHODS = ("disparity", "verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")
FIT_CODE = ("verf/__init__.py", "verf/errors.py", "verf/camera.py", "verf/poses.py", "verf/io.py",
            "verf/config_checks.py", "verf/progress.py", "verf/datasets/base.py", "verf/datasets/detect.py",
            "verf/datasets/transforms_json.py", "verf/datasets/llff.py", "verf/datasets/colmap.py",
            "verf/maps/gaussian_fit.py", "verf/maps/_splat_kernel.py", "verf/maps/_splat_backward.py",
            "verf/maps/gaussians.py")
"""The code a Gaussian fit runs: the readers, the fit and its rasteriser (recorded with each fit; the collected
file is current only while it is). ``verf map-fit`` in verf/cli.py only passes its options on."""
EVAL = {"fox": dict(epsilon=0.1, max_side=504), **{n: dict(epsilon=0.05, max_side=None) for n in LLFF}}


def fit_spec(name: str) -> tuple[list[str], Path]:
    """(the verf map-fit command line, the dataset it fits)."""
    out = RUNS / name / "map.ply"
    if name == "fox":
        data = DATA / "instant_ngp" / "fox"
        return ["verf", "map-fit", str(data), str(out), "--minutes", "27", "--overwrite"], data
    if name in LLFF:
        data = DATA / "llff" / name
        return ["verf", "map-fit", str(data), str(out), "--representation", "gaussians", "--minutes", "10", "--overwrite"], data
    if name == "room":
        data = RUNS / "room" / "colmap"
        return ["verf", "map-fit", str(data), str(out), "--representation", "gaussians", "--minutes", "6", "--overwrite"], data
    raise SystemExit(f"unknown fit {name!r}: fox, {', '.join(LLFF)} or room")


def fit(name: str) -> None:
    from verf.evaluation.provenance import provenance

    cmd, data = fit_spec(name)
    folder = RUNS / name
    folder.mkdir(parents=True, exist_ok=True)
    if name == "room" and not data.exists():
        subprocess.run(["verf", "scene-export", "room", str(data), "--format", "colmap"], check=True)
    record = {"command": shlex.join(cmd), "provenance_at_start": provenance(FIT_CODE)}
    t0 = time.perf_counter()
    with open(folder / "fit.log", "w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    record.update(wall_s=time.perf_counter() - t0, returncode=rc, dataset=str(data))
    # the record a collected file checks: the fit code must be what it was when the fit started
    record["provenance"] = record.pop("provenance_at_start")
    (folder / "results.json").write_text(json.dumps(record, indent=1))
    print(f"{name}: rc {rc}, {record['wall_s']:.0f} s, {folder}")


def evaluate(name: str) -> None:
    from verf.datasets.evaluation import photo_source
    from verf.evaluation import EvaluateConfig, MonitorSet, evaluate as run

    _, data = fit_spec(name)
    e = EVAL[name]
    src, views = photo_source(data, RUNS / name / "map.ply", "held-out", e["epsilon"], e["max_side"])
    cfg = EvaluateConfig(n_tests=200, seed=0, variants=("translation", "rotation"), monitors=MonitorSet(methods=METHODS))
    extra = "" if e["max_side"] is None else f" --max-side {e['max_side']}"
    run(src, cfg, RUNS / name / "evaluate", overwrite=True, view_indices=views,
        command=f"verf evaluate --dataset {data} --map {RUNS / name / 'map.ply'} --sensor-views held-out "
                f"--epsilon {e['epsilon']}{extra} --n-tests 200 --methods {' '.join(METHODS)}")


def _psnr_at(scene_map, ds, views) -> list[float]:
    from verf.maps.gaussian_fit import psnr

    return [psnr(scene_map.render(ds.intrinsics[i], ds.world_from_cam[i]), ds.images[i]) for i in views]


def _table(folder: Path) -> dict:
    from verf.evaluation.report import summarise_rows
    from verf.evaluation.runner import TestResult

    r = json.loads((folder / "results.json").read_text())
    out = {}
    for variant, v in r["variants"].items():
        rows = [TestResult.from_row(row, v["methods"]) for row in v["rows"]]
        out[variant] = {"table_markdown": v.get("table_markdown"), "summary": {
            m: {k: s[k] for k in ("n", "accuracy", "accuracy_ci", "false_accept_rate", "false_accept_rate_ci",
                                  "coverage", "worst_accepted")} for m, s in summarise_rows(rows).items()},
            "correct": {m: [t.methods[m].accepted == t.label for t in rows] for m in v["methods"]}}
    return out


def collect() -> None:
    from verf.datasets import load_dataset
    from verf.evaluation.metrics import mcnemar
    from verf.evaluation.provenance import input_provenance, loaded_sources, write_results
    from verf.io import load_map

    fits, inputs = {}, []
    for name in ("fox", *LLFF, "room"):
        folder = RUNS / name
        if not (folder / "results.json").is_file():
            print(f"{name}: no fit in {folder}; skipped")
            continue
        run = json.loads((folder / "results.json").read_text())
        info = json.loads((folder / "map.ply.fit.json").read_text())
        ds = load_dataset(run["dataset"])
        held = [i for i in range(len(ds)) if i not in set(info["train_indices"])]
        m = load_map(str(folder / "map.ply"))
        entry = {"command": run["command"], "wall_s": run["wall_s"], "fit_seconds": info["seconds"],
                 "steps": info["steps"], "n_gaussians": info["n_gaussians"], "init": info["init"],
                 "image_size": list(ds.image_size[::-1]), "held_out_views": held,
                 "heldout_psnr_db": _psnr_at(m, ds, held)}
        entry["heldout_psnr_db_mean"] = float(np.mean(entry["heldout_psnr_db"]))
        inputs.append(input_provenance(folder))
        mpi_map, mpi_eval = ROOT / "runs" / "maps" / f"{name}.pt", ROOT / "runs" / "bad-maps" / name
        if name in LLFF and mpi_map.is_file():
            mpi_psnr = _psnr_at(load_map(str(mpi_map)), ds, held)
            entry["mpi"] = {"map": str(mpi_map.relative_to(ROOT)),
                            "fit": f"verf map-fit ../shared/data/llff/{name} runs/maps/{name}.pt --minutes 10",
                            "heldout_psnr_db": mpi_psnr, "heldout_psnr_db_mean": float(np.mean(mpi_psnr))}
        if (folder / "evaluate" / "results.json").is_file():
            entry["evaluate"] = _table(folder / "evaluate")
            inputs.append(input_provenance(folder / "evaluate"))
            if name in LLFF and (mpi_eval / "results.json").is_file():
                mpi = _table(mpi_eval)
                inputs.append(input_provenance(mpi_eval))
                paired = {}
                for variant, g in entry["evaluate"].items():
                    paired[variant] = {}
                    for meth, ok_g in g["correct"].items():
                        ok_m = mpi[variant]["correct"][meth]
                        paired[variant][meth] = {
                            "gaussians_accuracy": g["summary"][meth]["accuracy"],
                            "mpi_accuracy": mpi[variant]["summary"][meth]["accuracy"],
                            "difference_points": 100 * (g["summary"][meth]["accuracy"]
                                                        - mpi[variant]["summary"][meth]["accuracy"]),
                            **mcnemar(ok_m, ok_g)}  # a: the MPI, b: the Gaussians
                entry["vs_mpi"] = {"mpi_run": str(mpi_eval.relative_to(ROOT)), "tables": paired}
            for v in entry["evaluate"].values():
                v.pop("correct")
        fits[name] = entry
        print(name, {k: entry[k] for k in ("wall_s", "n_gaussians", "heldout_psnr_db_mean")})
    out = {"what": "3D Gaussian maps fitted on this machine's CPU by verf map-fit, their held-out PSNR at the photos' "
                   "loaded size, and verf evaluate against them on the held-out views",
           "command": f"python benchmarks/gaussian_fit.py fit NAME (fox, {', '.join(LLFF)}, room); "
                      f"python benchmarks/gaussian_fit.py evaluate NAME (fox, {', '.join(LLFF)}); "
                      "python benchmarks/gaussian_fit.py collect",
           "machine": _machine(), "fits": fits}
    write_results(RESULTS / "gaussian_fit.json", out, (*loaded_sources(), *FIT_CODE), script=__file__, inputs=inputs)
    print(f"wrote {RESULTS / 'gaussian_fit.json'}")


def _machine() -> dict:
    from verf.evaluation.machine import machine_info

    return machine_info()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("step", choices=("fit", "evaluate", "collect"))
    ap.add_argument("names", nargs="*")
    args = ap.parse_args(argv)
    if args.step == "collect":
        collect()
    for name in args.names:
        (fit if args.step == "fit" else evaluate)(name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
