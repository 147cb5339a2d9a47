"""Write a run folder: the paper's table, AUROC/ECE/Brier, latency, figures, CSV, JSON, report.md.

The folder is assembled under a temporary name and renamed at the end, so a
failed run leaves no half-written folder behind.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from verf.errors import InvalidInputError
from verf.evaluation.metrics import false_accepts_by_band, latency_stats, precision_coverage, summarise, wilson
from verf.evaluation.runner import TestResult
from verf.monitors.base import strict_jsonable

PRETTY = {"disparity": "Disparity Check", "verf-pnp": "VERF-PnP", "verf-light": "VERF-Light",
          "verf-light-true-e": "VERF-Light, true E", "verf-light-paper": "VERF-Light (paper)", "verf-fused": "verf-fused",
          "verf-fused-safe": "verf-fused-safe"}
COLOURS = {"disparity": "tab:gray", "verf-pnp": "tab:blue", "verf-light": "tab:orange", "verf-light-true-e": "tab:green",
           "verf-light-paper": "tab:brown", "verf-fused": "tab:purple",
           "verf-fused-safe": "tab:pink"}


def methods_in(results: Sequence[TestResult]) -> list[str]:
    """The methods of a list of results (those of its first test)."""
    return list(results[0].methods) if results else []


def summarise_rows(results: Sequence[TestResult]) -> dict:
    """The report's metrics per method."""
    labels = np.array([r.label for r in results])
    err = np.array([r.position_error for r in results], float)
    out = {}
    for m in methods_in(results):
        rs = [r.methods[m] for r in results]
        conf = np.array([x.confidence for x in rs])
        acc = np.array([x.accepted for x in rs])
        s = summarise(labels, conf, acc)
        s["unverified"] = int(sum(not x.verified for x in rs))
        s["coverage"] = 1.0 - s["unverified"] / max(len(rs), 1)
        ver = np.array([x.verified for x in rs], bool)
        k_ver = int(np.sum(ver & (acc == labels)))
        s["verified_accuracy"] = k_ver / ver.sum() if ver.any() else float("nan")
        s["verified_accuracy_ci"] = wilson(k_ver, int(ver.sum()))
        s.update(false_accepts_by_band(np.array([r.error_over_epsilon for r in results], float), acc))
        s["precision_coverage_auc"] = precision_coverage(labels, conf)[2]
        lat = {st: latency_stats([getattr(x, "t_" + st) for x in rs]) for st in ("render", "flow", "geometry", "total")}
        lat["monitor"] = latency_stats([x.t_total - x.t_render for x in rs])
        s["latency"] = lat
        d = np.array([x.direction_error_deg for x in rs], float)
        if np.isfinite(d).any():
            s["direction_error_deg_median"] = float(np.nanmedian(d))
        if m == "verf-pnp":
            off = np.array([x.offset_norm for x in rs], float)
            ok = np.isfinite(off)
            if ok.any():
                s["offset_relative_error_median"] = float(np.median(np.abs(off[ok] - err[ok]) / np.maximum(err[ok], 1e-12)))
            corr = np.array([x.corrected_error for x in rs], float)
            okc = np.isfinite(corr)
            if okc.any():
                s["corrected_error_median"] = float(np.median(corr[okc]))
                s["error_before_median"] = float(np.median(err[okc]))
                s["corrected_closer_fraction"] = float(np.mean(corr[okc] < err[okc]))
        out[m] = s
    return out


def markdown_table(head: Sequence[object], rows: Iterable[Sequence[object]]) -> list[str]:
    """The lines of a Markdown table (every table in reports, RESULTS.md and the benchmarks goes through here)."""
    return (["| " + " | ".join(str(c) for c in head) + " |", "|" + "---|" * len(head)]
            + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def table_markdown(summary: dict) -> str:
    """The paper's table (confusion counts, accuracy) with the calibration and coverage rows, one column a method."""
    methods = list(summary)
    pos = next(iter(summary.values()))["positives"]
    neg = next(iter(summary.values()))["n"] - pos
    rows = [[label, *(summary[m][k] for m in methods)]
            for label, k in (("True Positives (%d)" % pos, "tp"), ("True Negatives (%d)" % neg, "tn"),
                             ("False Positives", "fp"), ("False Negatives", "fn"))]
    rows.append(["**Accuracy**", *(f"**{100 * summary[m]['accuracy']:.1f} %**" for m in methods)])
    rows.append(["accuracy, 95 % interval", *(interval_text(summary[m].get("accuracy_ci")) for m in methods)])
    for label, k, fmt in (("AUROC", "auroc", "{:.3f}"), ("ECE (10 bins)", "ece", "{:.3f}"), ("Brier", "brier", "{:.3f}"),
                          ("false-accept rate", "false_accept_rate", "{:.1%}"),
                          ("false-reject rate", "false_reject_rate", "{:.1%}"), ("cannot verify", "unverified", "{}"),
                          ("coverage", "coverage", "{:.1%}"),
                          ("precision-coverage area", "precision_coverage_auc", "{:.3f}")):
        rows.append([label, *(fmt.format(summary[m][k]) for m in methods)])
        if k == "false_accept_rate":
            rows.append(["false-accept rate, 95 % interval",
                         *(interval_text(summary[m].get("false_accept_rate_ci")) for m in methods)])
    rows.append(["accuracy where verified", *(f"{100 * summary[m].get('verified_accuracy', float('nan')):.1f} %"
                                              for m in methods)])
    for band in next(iter(summary.values())).get("bands", {}):
        rows.append([f"accepted at {band} epsilon", *(band_text(summary[m]["bands"][band]) for m in methods)])
    rows.append(["largest error accepted (epsilon)", *(worst_text(summary[m]) for m in methods)])
    return "\n".join(markdown_table(["", *(PRETTY.get(m, m) for m in methods)], rows))


def interval_text(ci) -> str:
    """A Wilson interval as "[lo, hi] %"; "n/a" where there were no tests to bound."""
    if not ci or ci[0] is None or not np.isfinite(ci[0]):
        return "n/a"
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}] %"


def band_text(band: dict) -> str:
    return f"{band['accepted']} of {band['tests']}"


def worst_text(s: dict) -> str:
    w = s.get("worst_accepted")
    return "none" if w is None else f"{w:.2f}"


def table_text(summary: dict) -> str:
    """The same table for a terminal."""
    methods = list(summary)
    w = 20
    pos = next(iter(summary.values()))["positives"]
    neg = next(iter(summary.values()))["n"] - pos
    out = ["".ljust(22) + "".join(PRETTY.get(m, m).rjust(w) for m in methods)]
    for label, k in ((f"True Positives ({pos})", "tp"), (f"True Negatives ({neg})", "tn"), ("False Positives", "fp"),
                     ("False Negatives", "fn")):
        out.append(label.ljust(22) + "".join(str(summary[m][k]).rjust(w) for m in methods))
    out.append("Accuracy".ljust(22) + "".join(f"{100 * summary[m]['accuracy']:.1f} %".rjust(w) for m in methods))
    out.append("AUROC".ljust(22) + "".join(f"{summary[m]['auroc']:.3f}".rjust(w) for m in methods))
    return "\n".join(out)


def latency_markdown(summary: dict) -> str:
    rows = [[PRETTY.get(m, m), st, f"{s['latency'][st]['median_ms']:.1f}", f"{s['latency'][st]['p95_ms']:.1f}"]
            for m, s in summary.items() for st in ("render", "flow", "geometry", "monitor", "total")]
    return "\n".join(markdown_table(["method", "stage", "median (ms)", "p95 (ms)"], rows))


def short_units(units: str) -> str:
    """The units for a figure's labels: without any parenthesised detail (that goes in report.md)."""
    short = units.split(" (")[0].strip()
    return short if len(short) <= 24 else "scene units"


def plot_confidence(rows: Sequence[TestResult], epsilon: float, units: str, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = methods_in(rows)
    units = short_units(units)
    err = np.array([r.position_error for r in rows])
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 3.6), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], methods):
        conf = np.array([r.methods[m].confidence for r in rows])
        acc = np.array([r.methods[m].accepted for r in rows])
        lab = np.array([r.label for r in rows])
        wrong = acc != lab
        ax.scatter(err[~wrong], conf[~wrong], s=6, alpha=0.6, color=COLOURS.get(m, "k"), label="correct decision")
        ax.scatter(err[wrong], conf[wrong], s=12, marker="x", color="tab:red", label="wrong decision")
        ax.axvline(epsilon, color="k", ls="--", lw=1, label=f"epsilon = {epsilon:g} {units}")
        ax.axhline(0.5, color="k", ls=":", lw=0.8)
        accuracy = 100 * np.mean(~wrong)
        ax.set_title(f"{PRETTY.get(m, m)}  ({accuracy:.1f} %)")
        ax.set_xlabel(f"true position error ({units})")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("confidence that error < epsilon")
    axes[0][0].legend(loc="center right", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_precision_coverage(rows: Sequence[TestResult], path: Path, title: str) -> None:
    """Accuracy of the accepted answers against the fraction accepted, as the confidence cut-off sweeps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = np.array([r.label for r in rows])
    fig, ax = plt.subplots(figsize=(5.0, 3.8))
    for m in methods_in(rows):
        cov, prec, area = precision_coverage(labels, np.array([r.methods[m].confidence for r in rows]))
        ax.plot(cov, prec, color=COLOURS.get(m, "k"), label=f"{PRETTY.get(m, m)} (area {area:.3f})")
    ax.axhline(np.mean(labels), color="k", ls=":", lw=0.8, label="fraction within epsilon")
    ax.set_xlabel("coverage (fraction of estimates accepted)")
    ax.set_ylabel("precision (accepted and within epsilon)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_correction(rows: Sequence[TestResult], epsilon: float, units: str, path: Path) -> bool:
    """The paper's appendix: position error before and after VERF-PnP's correction."""
    if not rows or "verf-pnp" not in rows[0].methods:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before = np.array([r.position_error for r in rows])
    after = np.array([r.methods["verf-pnp"].corrected_error for r in rows], float)
    ok = np.isfinite(after)
    if not ok.any():
        return False
    fig, ax = plt.subplots(figsize=(5, 3.8))
    order = np.argsort(before[ok])
    ax.scatter(np.arange(ok.sum()), before[ok][order], s=5, label="before (estimate)", color="tab:red")
    ax.scatter(np.arange(ok.sum()), after[ok][order], s=5, label="after VERF-PnP correction", color="tab:blue")
    ax.axhline(epsilon, color="k", ls="--", lw=1, label="epsilon")
    ax.set_yscale("log")
    ax.set_xlabel("test (sorted by error before)")
    ax.set_ylabel(f"position error ({units})")
    ax.set_title(f"PnP correction: {int((~ok).sum())} of {len(rows)} not corrected (PnP failed)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_csv(rows: Sequence[dict], path: Path) -> None:
    """Flat rows (``TestResult.to_row()``, possibly with columns added) as CSV."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def write_json(obj, path: Path) -> None:
    """Strict JSON (non-finite numbers as null; paths as strings)."""
    with open(path, "w") as f:
        json.dump(strict_jsonable(obj), f, indent=2, allow_nan=False, default=str)


@contextmanager
def run_folder(out: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """A temporary folder that becomes ``out`` only if the block succeeds."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise InvalidInputError(f"run folder {out} exists and is not empty; choose another --out or pass --overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
