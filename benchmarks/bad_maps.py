"""Every monitor on bad maps with exact truth, beside the good maps they were made from.

    .venv/bin/python benchmarks/bad_maps.py run SOURCE... [--n-tests 200] [--runs runs/bad-maps]
    .venv/bin/python benchmarks/bad_maps.py collect [--runs runs/bad-maps]

SOURCEs as in benchmarks/map_reliability.py: ``room`` (good), ``room:NAME`` for a bad map NAME of
verf.evaluation.bad_maps (``room:mesh-degraded``, ``room:mesh-jitter``, ``room:mpi``, ``room:mpi-arc``,
``room:gaussians-jitter``, ``room:gaussians-holes``; the two Gaussian ones start from the room's mesh converted to
splats, cached after a conversion of several minutes), ``llff:NAME:MAP.pt`` (an LLFF scene's held-out views with the
MPI ``verf map-fit`` made with its defaults: good), ``llff:fern:SHORT.pt:fern-short`` (a short fit: bad). Seed 0: the
reliability bounds were chosen on seed 1, so these tests are not the ones the bounds were chosen on. LLFF horns and
flower are test scenes (docs/protocol.md): run once a round for the report, never to choose. The standard run
(every source of results/bad_maps.json; the MPIs by ``verf map-fit ../shared/data/llff/NAME runs/maps/NAME.pt``,
with ``--minutes 10`` for fern, horns and flower and the default 20 minutes for fortress; each .pt records its fit):

    .venv/bin/python benchmarks/bad_maps.py run room:mesh-degraded room:mesh-jitter room:mpi room:mpi-arc
        room:gaussians-jitter room:gaussians-holes llff:fern:runs/maps/fern-short.pt:fern-short room terrain
        llff:fern:runs/maps/fern.pt llff:fortress:runs/maps/fortress.pt llff:horns:runs/maps/horns.pt
        llff:flower:runs/maps/flower.pt --n-tests 200   (one line)

``collect`` writes results/bad_maps.json: per source and method the false-accept rate with its Wilson interval,
coverage, accepted tests per band of error and the largest error accepted, and the source's held-out PSNR (the
map's render against the photo at every sensor view used); and results/figures/bad_maps.png (false-accept rate and
coverage against held-out PSNR).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from map_reliability import _source  # noqa: E402  (one parser of source specs for both benchmarks)

RESULTS = Path(__file__).parent / "results"
METHODS = ("disparity", "verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")
DEPENDS = ["benchmarks/bad_maps.py", "benchmarks/map_reliability.py"]  # plus the code the tests ran (EVALUATION)


def heldout_psnr(src, views) -> float:
    """Mean PSNR of the map's render against the sensor photo at each sensor view (noise drawn with seed 0)."""
    out = []
    for v in (views if views is not None else range(len(src.views))):
        photo = src.sensor_image(v, np.random.default_rng([0, int(v)]))
        render = src.map.render(src.intrinsics_of(v), src.views[v])
        out.append(-10 * math.log10(max(float(np.mean((render.astype(np.float64) - photo) ** 2)), 1e-12)))
    return float(np.mean(out))


def run(args) -> None:
    from verf.evaluation import EvaluateConfig, MonitorSet, evaluate

    for spec in args.sources:
        src, views, kind = _source(spec)
        cfg = EvaluateConfig(n_tests=args.n_tests, seed=0, variants=tuple(args.variants),
                             monitors=MonitorSet(methods=METHODS))
        out = args.runs / src.name
        evaluate(src, cfg, out, command="python " + " ".join(sys.argv), overwrite=True, view_indices=views)
        sample = views if views is not None else list(range(0, len(src.views), max(1, len(src.views) // 12)))
        (out / "source.json").write_text(json.dumps({"spec": spec, "kind": kind, "heldout_psnr": heldout_psnr(src, sample)}))
        print(f"{spec}: {out}")


def collect(args) -> None:
    from verf.evaluation.provenance import input_provenance, loaded_sources, write_results
    from verf.evaluation.report import summarise_rows
    from verf.evaluation.runner import TestResult

    sources, folders = [], []
    for folder in sorted(p for p in args.runs.iterdir() if (p / "source.json").is_file()):
        meta = json.loads((folder / "source.json").read_text())
        r = json.loads((folder / "results.json").read_text())
        entry = {"source": folder.name, "spec": meta["spec"], "kind": meta["kind"], "heldout_psnr": meta["heldout_psnr"],
                 "command": r["command"], "machine": r["machine"], "variants": {}}
        for variant, v in r["variants"].items():
            summary = summarise_rows([TestResult.from_row(row, v["methods"]) for row in v["rows"]])
            entry["variants"][variant] = {m: {
                "tests": s["n"], "accuracy": s["accuracy"], "accuracy_ci": s["accuracy_ci"],
                "false_accept_rate": s["false_accept_rate"], "false_accept_rate_ci": s["false_accept_rate_ci"],
                "coverage": s["coverage"], "verified_accuracy": s["verified_accuracy"], "bands": s["bands"],
                "worst_accepted": s["worst_accepted"]} for m, s in summary.items()}
        sources.append(entry)
        folders.append(folder)
    out = {"command": "python benchmarks/bad_maps.py run SOURCE... && python benchmarks/bad_maps.py collect",
           "note": "seed 0, 200 tests per variant; reliability bounds chosen on seed 1 (map_reliability.json)",
           "sources": sources}
    # this process's own code (the summary of the rows) and, through the inputs, each run's code
    write_results(RESULTS / "bad_maps.json", out, (*loaded_sources(), *DEPENDS), script=__file__,
                  inputs=[input_provenance(f) for f in folders])
    _figure(sources, RESULTS / "figures" / "bad_maps.png")
    print(f"wrote {RESULTS / 'bad_maps.json'} ({len(sources)} sources)")


def _figure(sources: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from verf.evaluation.report import COLOURS, PRETTY

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
    for m in METHODS:
        for variant, marker in (("translation", "o"), ("rotation", "s")):
            pts = [(s["heldout_psnr"], s["variants"][variant][m]) for s in sources if variant in s["variants"]]
            if not pts:
                continue
            x = [p for p, _ in pts]
            a.scatter(x, [100 * q["false_accept_rate"] for _, q in pts], marker=marker, color=COLOURS.get(m, "k"),
                      label=PRETTY.get(m, m) if variant == "translation" else None, s=28, alpha=0.8)
            b.scatter(x, [100 * q["coverage"] for _, q in pts], marker=marker, color=COLOURS.get(m, "k"), s=28, alpha=0.8)
    a.axhline(2.0, color="k", ls=":", lw=0.8)
    a.set_ylabel("false-accept rate (%)")
    b.set_ylabel("coverage (%)")
    for ax in (a, b):
        ax.set_xlabel("held-out PSNR of the map (dB)")
    a.legend(fontsize=7)
    fig.suptitle("good and bad maps: circles translation, squares rotation variant", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("sources", nargs="+")
    r.add_argument("--n-tests", type=int, default=200)
    r.add_argument("--variants", nargs="+", default=["translation", "rotation"])
    r.add_argument("--runs", type=Path, default=Path("runs/bad-maps"))
    c = sub.add_parser("collect")
    c.add_argument("--runs", type=Path, default=Path("runs/bad-maps"))
    args = ap.parse_args()
    run(args) if args.cmd == "run" else collect(args)


if __name__ == "__main__":
    main()
