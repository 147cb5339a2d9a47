"""Score verf-fused, fitted on the built-in scenes only, on run folders it never saw (LLFF photos).

    .venv/bin/python benchmarks/studies/fused_eval.py --fit runs/room runs/terrain --score runs/fern-held-out

Refits the calibration on the --fit folders (as `python -m verf.evaluation.fit_fusion` does, and
writes it to the package unless --no-write), then reports on every folder: accuracy, AUROC, ECE, Brier at
the calibrated 0.5 cut-off, and the false-accept rate at the split-conformal threshold (alpha 1 %).
The per-test features come from the run folders' VERF-Light and VERF-PnP columns, exactly as the
monitor computes them at run time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "results"


def ceiling(folders: list[Path], design, rows_of) -> dict:
    """How far any fusion of these features could go on the scored folders: a diagnostic, not a result.

    A logistic model fitted on the scored folders themselves (in-sample, so it is the best a model of this form
    could be, not a figure any shipped calibration can claim), and the accuracy of an oracle that, per test, takes
    whichever of VERF-Light and VERF-PnP is right. Where both are wrong no fusion of their verdicts helps.
    """
    from sklearn.linear_model import LogisticRegression

    rows = [r for f in folders for r in rows_of(f)]
    X, y = design(rows)
    in_sample = LogisticRegression(C=100.0, max_iter=5000).fit(X, y)
    # each monitor's own verdict, as the run recorded it ("cannot verify" is not an accept)
    light_ok, pnp_ok = ((np.array([r[m + ".accepted"] == "True" for r in rows]) == y) for m in ("verf-light", "verf-pnp"))
    return {"folders": [f.name for f in folders], "n": int(len(y)),
            "in_sample_logistic_accuracy": float(np.mean(in_sample.predict(X) == y)),
            "either_monitor_right": float(np.mean(light_ok | pnp_ok)),
            "both_monitors_wrong": int(np.sum(~light_ok & ~pnp_ok))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fit", nargs="+", type=Path, required=True)
    ap.add_argument("--score", nargs="+", type=Path, required=True)
    ap.add_argument("--alpha", type=float, default=0.01)
    ap.add_argument("--no-write", action="store_true", help="do not replace the calibration shipped with verf")
    args = ap.parse_args()

    from verf.evaluation.fit_fusion import design, fit, rows_of
    from verf.evaluation.machine import machine_info
    from verf.evaluation.metrics import auroc, brier, expected_calibration_error, precision_coverage

    cal = fit(args.fit, args.alpha)
    if not args.no_write:
        (Path(__file__).resolve().parents[2] / "verf" / "monitors" / "fused_calibration.json").write_text(cal.to_json() + "\n")
    out = {"command": "python " + " ".join(sys.argv), "machine": machine_info(), "alpha": args.alpha,
           "calibration": json.loads(cal.to_json()), "folders": {}}
    for role, folders in (("fit", args.fit), ("score", args.score)):
        for folder in folders:
            X, y = design(rows_of(folder))
            p = np.array([cal.probability(x) for x in X])
            acc = p >= 0.5
            conf_acc = p > cal.conformal_threshold
            neg = ~y
            out["folders"][str(folder.name)] = {
                "role": role, "n": int(len(y)), "accuracy": float(np.mean(acc == y)), "auroc": auroc(y, p),
                "ece": expected_calibration_error(y, p), "brier": brier(y, p),
                "false_accept_rate": float(np.mean(acc[neg])) if neg.any() else None,
                "false_reject_rate": float(np.mean(~acc[y])) if y.any() else None,
                "conformal_false_accept_rate": float(np.mean(conf_acc[neg])) if neg.any() else None,
                "conformal_accept_rate_of_positives": float(np.mean(conf_acc[y])) if y.any() else None,
                "precision_coverage_auc": precision_coverage(y, p)[2],
            }
    out["ceiling"] = ceiling(args.score, design, rows_of)
    from verf.evaluation.provenance import EVALUATION, write_results
    from verf.evaluation.provenance import input_provenance
    write_results(RESULTS / "fused_eval.json", out, EVALUATION, script=__file__,
                  inputs=[input_provenance(f) for f in [*args.fit, *args.score]])
    print(f"conformal threshold {cal.conformal_threshold:.4f} at alpha {args.alpha}")
    for name, r in out["folders"].items():
        print(f"{name:>20} ({r['role']}, {r['n']}): accuracy {100 * r['accuracy']:.1f} %, AUROC {r['auroc']:.3f}, "
              f"ECE {r['ece']:.3f}, FAR {100 * (r['false_accept_rate'] or 0):.1f} %, conformal FAR "
              f"{100 * (r['conformal_false_accept_rate'] or 0):.1f} %")
    c = out["ceiling"]
    print(f"ceiling over the scored folders ({c['n']} tests): in-sample logistic {100 * c['in_sample_logistic_accuracy']:.2f} %, "
          f"either monitor right {100 * c['either_monitor_right']:.2f} % ({c['both_monitors_wrong']} tests both wrong)")


if __name__ == "__main__":
    main()
