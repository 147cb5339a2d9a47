"""The evaluation harness of docs/protocol.md."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from verf.config_checks import check_types
from verf.evaluation.machine import machine_info
from verf.evaluation.protocol import TestCase, generate_tests
from verf.evaluation.runner import METHODS, Executor, MethodResult, MonitorSet, TestResult, run_tests
from verf.evaluation.sources import EvalSource, PhotoSource, SceneSource


@dataclass(frozen=True)
class EvaluateConfig:
    """How many tests, which variants, how to run them."""

    n_tests: int = 1000
    """Tests per variant."""
    seed: int = 0
    """Seed of the test generator and of the sensor noise: a run is reproducible from it."""
    variants: tuple[Literal["translation", "rotation"], ...] = ("translation", "rotation")
    """translation: the paper's (position error only); rotation: also up to 1 deg of rotation error."""
    workers: int = 0
    """Parallel workers; 0 uses every core (with --executor ray: every CPU of the Ray cluster)."""
    executor: Executor = "process"
    """Where the tests run: process (a pool of local processes) or ray (Ray actors, on a local Ray or a cluster;
    needs the ray extra: pip install 'verf[ray]'). Both give identical results for one seed."""
    ray_address: str | None = None
    """With --executor ray: None starts a local Ray on this machine; "auto" joins the cluster this machine belongs
    to (started with `ray start`); "ray://HOST:10001" connects to a remote cluster's head. verf must be installed
    on every node."""
    monitors: Annotated[MonitorSet, tyro.conf.arg(name="")] = field(default_factory=MonitorSet)
    """The monitors and their parameters (on the command line without a prefix: --methods, --light.cutoff, ...)."""

    def __post_init__(self) -> None:
        check_types(self)


def evaluate(source: EvalSource, config: EvaluateConfig, out: str | Path, command: str = "", overwrite: bool = False,
             progress: bool = True, view_indices: list[int] | None = None) -> dict:
    """Run the protocol on a source and write the run folder ``out``. Returns what results.json holds: the
    summary per variant, with its rows (``TestResult.to_jsonable``), and the code it ran on (``provenance``,
    verf/evaluation/provenance.py); paths inside the repository are written relative to it."""
    from verf.evaluation.provenance import loaded_sources, provenance, relative_paths
    from verf.evaluation.report import (
        plot_confidence, plot_correction, plot_precision_coverage, run_folder, short_units, summarise_rows, table_markdown,
        table_text, write_csv, write_json,
    )

    results: dict = {"command": command, "source": source.describe(), "machine": machine_info(),
                     "config": asdict(config), "variants": {}}
    t0 = time.time()
    with run_folder(out, overwrite=overwrite) as tmp:
        (tmp / "figures").mkdir()
        for variant in config.variants:
            tests = generate_tests(source.views, source.epsilon, config.n_tests, config.seed,
                                   rotation=(variant == "rotation"), view_indices=view_indices)
            rows = run_tests(source, tests, config.monitors, config.seed, config.workers, progress,
                             desc=f"{source.name} {variant}", executor=config.executor, ray_address=config.ray_address)
            summary = summarise_rows(rows)
            write_csv([r.to_row() for r in rows], tmp / f"results_{variant}.csv")
            plot_confidence(rows, source.epsilon, source.units, tmp / "figures" / f"confidence_{variant}.png",
                            f"{source.name}, {variant} variant, {len(rows)} tests, epsilon {source.epsilon:g} {short_units(source.units)}")
            plot_precision_coverage(rows, tmp / "figures" / f"precision_coverage_{variant}.png",
                                    f"{source.name}, {variant} variant, {len(rows)} tests")
            has_corr = plot_correction(rows, source.epsilon, short_units(source.units), tmp / "figures" / f"pnp_correction_{variant}.png")
            results["variants"][variant] = {"summary": summary, "table_markdown": table_markdown(summary),
                                            "table_text": table_text(summary), "methods": list(config.monitors.methods),
                                            "rows": [r.to_jsonable() for r in rows], "has_correction_figure": has_corr}
        results["wall_seconds"] = time.time() - t0
        # the code the run could have run: every verf module imported here (the workers import the same ones), and
        # the splat kernel, which a Gaussian map's render imports only in the workers
        deps = loaded_sources()
        if "verf/maps/gaussians.py" in deps:
            deps.append("verf/maps/_splat_kernel.py")
        results["provenance"] = provenance(sorted(set(deps)))
        results = relative_paths(results)
        write_json(results, tmp / "results.json")
        (tmp / "report.md").write_text(report_markdown(results))
    return results


def report_markdown(results: dict) -> str:
    from verf.evaluation.report import latency_markdown

    src, m = results["source"], results["machine"]
    lines = [f"# verf evaluation: {src['name']}", "", f"Command: `{results['command']}`", "",
             f"Source: {src.get('description') or src.get('notes') or src['kind']} ({src['views']} views, "
             f"epsilon {src['epsilon']:g} {src['units']})", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, GPU: {m['gpu'] or 'none'}; wall time {results['wall_seconds']:.0f} s", ""]
    cfg = results["config"]
    lines += [f"Tests per variant: {cfg['n_tests']}, seed {cfg['seed']}. Parameters: see `results.json` (config).", ""]
    for variant, v in results["variants"].items():
        s = v["summary"]
        lines += [f"## Variant: {variant}", "", v["table_markdown"], "", "As printed by the command:", "", "```text",
                  v["table_text"], "```", "",
                  f"![confidence against error](figures/confidence_{variant}.png)", "",
                  f"![precision against coverage](figures/precision_coverage_{variant}.png)", ""]
        extra = []
        for meth, ms in s.items():
            if "direction_error_deg_median" in ms:
                extra.append(f"- {meth}: median direction error {ms['direction_error_deg_median']:.2f} deg")
            if "offset_relative_error_median" in ms:
                extra.append(f"- {meth}: median relative error of the estimated offset {100 * ms['offset_relative_error_median']:.1f} %")
            if "corrected_error_median" in ms:
                extra.append(f"- {meth}: PnP correction: median error {ms['error_before_median']:.4g} -> "
                             f"{ms['corrected_error_median']:.4g} {src['units']}, closer for "
                             f"{100 * ms['corrected_closer_fraction']:.1f} % of tests")
        lines += extra + [""]
        if v.get("has_correction_figure"):
            lines += [f"![PnP correction](figures/pnp_correction_{variant}.png)", ""]
        lines += ["Latency per check on this machine, with every core busy running tests; 'monitor' is everything but "
                  "rendering. Within a test the monitors share the render at the estimate and its flow to the sensor "
                  "image (computed by the first monitor that needs it, in the order of the table), so the later ones "
                  "show less; the latency of a standalone check is measured by benchmarks/latency.py.", "",
                  latency_markdown(s), ""]
    return "\n".join(lines)


__all__ = ["EvaluateConfig", "evaluate", "generate_tests", "TestCase", "MonitorSet", "run_tests", "SceneSource",
           "PhotoSource", "EvalSource", "METHODS", "machine_info", "TestResult", "MethodResult", "Executor"]
