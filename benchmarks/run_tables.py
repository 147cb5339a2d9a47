"""Collect the summaries of `verf evaluate` run folders into results/run_tables.json for RESULTS.md.

    .venv/bin/python benchmarks/run_tables.py RUN_FOLDER... [--note TEXT]

Each folder is a finished `verf evaluate` run (its results.json names the command, the source and
the machine). The rows themselves stay in the run folders; only the summaries are kept here.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--note", default="")
    args = ap.parse_args()
    from verf.evaluation.report import summarise_rows
    from verf.evaluation.runner import TestResult

    runs, machine = [], None
    for folder in args.folders:
        r = json.loads((folder / "results.json").read_text())
        machine = r["machine"]
        for variant, v in r["variants"].items():
            methods = v.get("methods") or list(v["summary"])
            v["summary"] = summarise_rows([TestResult.from_row(row, methods) for row in v["rows"]])  # this version's metrics, from the run's own rows
            notes = r["source"].get("notes", "")
            views = " held-out views" if "held-out sensor views" in notes else " training views" if "train sensor views" in notes else ""
            runs.append({"scene": r["source"]["name"] + views, "variant": variant, "command": r["command"],
                         "monitor_config": r["config"].get("monitors"), "seed": r["config"].get("seed"),
                         "map": r["source"].get("map"), "summary": {m: {k: s[k] for k in (
                             "n", "accuracy", "auroc", "ece", "brier", "false_accept_rate", "false_reject_rate",
                             "coverage", "precision_coverage_auc", "tp", "tn", "fp", "fn", "unverified")}
                             for m, s in v["summary"].items()}})
    out = {"command": "verf evaluate RUN --scene S --n-tests N --variants V (each run's own command is in 'runs')",
           "note": args.note, "machine": machine, "runs": runs}
    from verf.evaluation.provenance import EVALUATION, input_provenance, write_results
    write_results(RESULTS / "run_tables.json", out, EVALUATION, script=__file__,
                  inputs=[input_provenance(f) for f in args.folders])
    print(f"wrote {RESULTS / 'run_tables.json'} ({len(runs)} tables)")


if __name__ == "__main__":
    main()
