"""Paired A/B of flow settings: the same protocol tests, with the default and a cheaper flow.

``run`` evaluates one flow setting on one source (a built-in scene, or llff:NAME with its learned
map runs/maps/NAME.pt, held-out views); ``collect`` reads the run folders and writes the accuracy
per setting, source, variant and method, and the tests whose answer changed between settings, with
their error (a flip at 0.99 epsilon is a coin toss, one at 0.5 epsilon is not).

    .venv/bin/python benchmarks/studies/flow_settings_ab.py run base room --n-tests 200 --out runs/flow_ab/base-room
    (run folders are named SETTING-SOURCE; llff:fern -> base-fern)
    .venv/bin/python benchmarks/studies/flow_settings_ab.py collect runs/flow_ab

A ``verf evaluate`` run folder made with the same flow setting as the monitors' default serves as well (same
seed, same tests, same verdicts); the round-7 A/B (``--out benchmarks/results/flow_settings_ab_r7.json``) links
the 200-test evaluation folders of room, terrain and the three LLFF held-out scenes under these names.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

SETTINGS = {
    "base": "DIS medium for every flow (the default)",
    "s6g8-fast": "render <-> sensor: DIS medium with patch stride 6 and 8 descent iterations; render <-> render: DIS fast",
    "fast-fast": "DIS fast for every flow",
    "s4g16": "DIS medium with patch stride 4 and 16 descent iterations (the fast preset's) for every flow",
    "alpha10": "DIS medium with variational smoothness weight 10 (the preset's is 20) for every flow",
}


def flow_settings(name: str):
    from verf.flow import DISConfig
    from verf.monitors import FlowSettings

    return {
        "base": FlowSettings(backend=DISConfig(), render_backend=DISConfig()),
        "s6g8-fast": FlowSettings.cheaper(),
        "fast-fast": FlowSettings(backend=DISConfig("fast"), render_backend=DISConfig("fast")),
        "s4g16": FlowSettings(backend=DISConfig(patch_stride=4, gradient_descent_iterations=16),
                              render_backend=DISConfig(patch_stride=4, gradient_descent_iterations=16)),
        "alpha10": FlowSettings(backend=DISConfig(variational_alpha=10.0), render_backend=DISConfig(variational_alpha=10.0)),
    }[name]


def run(setting: str, source_name: str, n_tests: int, out: Path) -> None:
    from verf.evaluation import EvaluateConfig, MonitorSet, SceneSource, evaluate
    from verf.monitors import DisparityConfig, LightConfig, PnPMonitorConfig

    fs = flow_settings(setting)
    monitors = MonitorSet(light=LightConfig(flow=fs), pnp=PnPMonitorConfig(flow=fs), disparity=DisparityConfig(flow=fs),
                          methods=("disparity", "verf-pnp", "verf-light"))
    if source_name.startswith("llff:"):
        from verf.datasets.evaluation import photo_source

        name = source_name[5:]
        source, views = photo_source(Path("../shared/data/llff") / name, Path("runs/maps") / f"{name}.pt", "held-out", 0.05)
    else:
        from verf.scenes import build_scene

        source, views = SceneSource(build_scene(source_name)), None
    t0 = time.time()
    evaluate(source, EvaluateConfig(n_tests=n_tests, seed=0, monitors=monitors), out, overwrite=True, progress=False,
             view_indices=views, command=f"python benchmarks/studies/flow_settings_ab.py run {setting} {source_name} --n-tests {n_tests}")
    print(f"{setting} {source_name}: {time.time() - t0:.0f} s")


def collect(folder: Path, out: Path, note: str = "") -> None:
    from verf.evaluation.machine import machine_info

    runs = {}
    for d in sorted(p for p in folder.iterdir() if (p / "results.json").exists()):
        setting = max((s for s in SETTINGS if d.name.startswith(s + "-")), key=len, default=None)
        if setting is not None:  # folders are named SETTING-SOURCE
            runs[(setting, d.name[len(setting) + 1:])] = d
    table: dict = {}
    flips: list = []
    for (setting, source), d in runs.items():
        for variant in ("translation", "rotation"):
            path = d / f"results_{variant}.csv"
            if not path.exists():
                continue
            rows = list(csv.DictReader(path.open()))
            for m in ("disparity", "verf-pnp", "verf-light"):
                right = [(r[m + ".accepted"] == "True") == (r["label"] == "True") for r in rows]
                table.setdefault(source, {}).setdefault(variant, {}).setdefault(m, {})[setting] = {
                    "accuracy": sum(right) / len(rows), "n": len(rows)}
            if setting != "base" and ("base", source) in runs:
                base = {r["test"]: r for r in csv.DictReader((runs[("base", source)] / f"results_{variant}.csv").open())}
                for r in rows:
                    b = base[r["test"]]
                    for m in ("verf-pnp", "verf-light"):
                        ok_b = (b[m + ".accepted"] == "True") == (b["label"] == "True")
                        ok_n = (r[m + ".accepted"] == "True") == (r["label"] == "True")
                        if ok_b != ok_n:
                            flips.append({"setting": setting, "source": source, "variant": variant, "method": m,
                                          "test": int(r["test"]), "error_over_epsilon": float(r["error_over_epsilon"]),
                                          "now_right": ok_n})
    result = {"command": f"python benchmarks/studies/flow_settings_ab.py collect {folder}", "note": note, "machine": machine_info(),
              "settings": SETTINGS, "table": table, "flips": flips, "pnp_offset_bias": pnp_offset_bias(runs),
              "pnp_offset_bias_definition": "(|estimated offset| - true error) / true error of VERF-PnP: median over "
                                            "the tests, and over those between 0.8 and 1.2 epsilon"}
    from verf.evaluation.provenance import EVALUATION, write_results
    from verf.evaluation.provenance import input_provenance
    write_results(out, result, EVALUATION, script=__file__, indent=1,
                  inputs=[input_provenance(d) for d in runs.values()])
    for source, vs in table.items():
        for variant, ms in vs.items():
            for m, s in ms.items():
                print(source, variant, m, {k: f"{100 * v['accuracy']:.1f}" for k, v in s.items()})
    for f in flips:
        print(f)


def pnp_offset_bias(runs: dict) -> dict:
    """Median relative error of VERF-PnP's offset per run and variant (its sign is the bias)."""
    import statistics

    out: dict = {}
    for (setting, source), d in runs.items():
        for variant in ("translation", "rotation"):
            path = d / f"results_{variant}.csv"
            if not path.exists():
                continue
            rows = [r for r in csv.DictReader(path.open()) if r["verf-pnp.offset_norm"] not in ("", "nan")
                    and float(r["position_error"]) > 0]
            rel = [float(r["verf-pnp.offset_norm"]) / float(r["position_error"]) - 1.0 for r in rows]
            near = [x for r, x in zip(rows, rel) if 0.8 < float(r["error_over_epsilon"]) < 1.2]
            out.setdefault(f"{setting}-{source}", {})[variant] = {
                "median_relative_error": statistics.median(rel), "median_relative_error_near_epsilon": statistics.median(near),
                "median_abs_relative_error": statistics.median(abs(x) for x in rel), "n": len(rel), "n_near": len(near)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("setting", choices=list(SETTINGS))
    r.add_argument("source", help="room, terrain, or llff:NAME")
    r.add_argument("--n-tests", type=int, default=200)
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("collect")
    c.add_argument("folder", type=Path)
    c.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "flow_settings_ab.json")
    c.add_argument("--note", default="", help="where the run folders came from (kept in the results file)")
    args = ap.parse_args()
    if args.cmd == "run":
        run(args.setting, args.source, args.n_tests, args.out)
    else:
        collect(args.folder, args.out, args.note)


if __name__ == "__main__":
    main()
