"""Refit verf-fused's calibration from evaluation run folders of the built-in scenes.

    python -m verf.evaluation.fit_fusion runs/eval-room runs/eval-terrain [--alpha 0.01] [--out FILE]

Each folder is a `verf evaluate` run with verf-light and verf-pnp (results_*.csv). The fit is a
logistic regression (scikit-learn, L2) on ``verf.monitors.fused.FEATURES``; the
conformal threshold is the split-conformal quantile of the fused scores of the over-epsilon
estimates: half of the rows fit the model, the other half set the threshold. Without --out it
writes the file that ships with verf. Fit only on scenes you will not score on.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from verf.monitors.fused import FusionCalibration, feature_vector


def rows_of(folder: Path) -> list[dict]:
    rows = []
    for f in sorted(folder.glob("results_*.csv")):
        with open(f, newline="") as fh:
            rows.extend(csv.DictReader(fh))
    if not rows:
        raise SystemExit(f"no results_*.csv in {folder}: give `verf evaluate` run folders")
    return rows


def _f(x: str) -> float:
    try:
        return float(x)
    except ValueError:
        return math.nan


def design(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, 6), labels (N,)) from result rows."""
    X, y = [], []
    for r in rows:
        eps = _f(r["position_error"]) / max(_f(r["error_over_epsilon"]), 1e-300)
        lv, pv = r["verf-light.verified"] == "True", r["verf-pnp.verified"] == "True"
        rot = _f(r["verf-pnp.est_rotation_deg"]) if pv else _f(r["verf-light.est_rotation_deg"])
        X.append(feature_vector(_f(r["verf-light.confidence"]), lv, _f(r["verf-pnp.confidence"]), pv,
                                _f(r["verf-pnp.offset_norm"]) / eps, rot if lv or pv else None))
        y.append(r["label"] == "True")
    return np.array(X), np.array(y)


def _scene_of(folder: Path) -> str:
    """The scene a run folder evaluated (from its results.json), else the folder's name."""
    import json

    try:
        d = json.loads((folder / "results.json").read_text())
        return str(d.get("source", {}).get("name") or d.get("scene") or folder.name)
    except (OSError, ValueError, AttributeError):
        return folder.name


def conformal_threshold(scores_negative: np.ndarray, alpha: float) -> float:
    """The smallest t with at most alpha of exchangeable negatives scoring above it (split conformal)."""
    n = len(scores_negative)
    k = math.ceil((n + 1) * (1 - alpha))
    if k > n:
        return 1.0  # too few negatives for this alpha: accept nothing
    return float(np.sort(scores_negative)[k - 1])


def fit(folders: list[Path], alpha: float, seed: int = 0) -> FusionCalibration:
    from sklearn.linear_model import LogisticRegression

    X, y = design([r for f in folders for r in rows_of(f)])
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(y))
    fit_idx, cal_idx = order[: len(y) // 2], order[len(y) // 2:]
    model = LogisticRegression(C=10.0, max_iter=2000).fit(X[fit_idx], y[fit_idx])
    cal = FusionCalibration(tuple(float(w) for w in model.coef_[0]), float(model.intercept_[0]), 1.0, alpha,
                            tuple(_scene_of(f) for f in folders), len(y))
    scores = np.array([cal.probability(x) for x in X[cal_idx]])
    # Conditional on a monitor having verified (features 1 and 3 are the verified flags): frames that neither could
    # verify are never accepted, and a bad map gives many of them, which would otherwise lower the threshold and
    # bound the false-accept rate only on average over frames it never had to decide. (Conditioning on a monitor
    # having accepted, which verf-fused also requires, leaves too few negatives for alpha = 1 %; the requirement
    # only removes accepts, so the bound still holds.)
    contested = (X[cal_idx, 1] > 0) | (X[cal_idx, 3] > 0)
    threshold = conformal_threshold(scores[~y[cal_idx] & contested], alpha)
    return FusionCalibration(cal.weights, cal.bias, threshold, alpha, cal.fitted_on, len(y))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--alpha", type=float, default=0.01, help="false-accept rate the conformal threshold bounds")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "monitors" / "fused_calibration.json")
    args = ap.parse_args()
    cal = fit(args.folders, args.alpha)
    args.out.write_text(cal.to_json() + "\n")
    print(f"wrote {args.out}: weights {np.round(cal.weights, 3).tolist()}, bias {cal.bias:.3f}, "
          f"conformal threshold {cal.conformal_threshold:.4f} at alpha {cal.alpha}")


if __name__ == "__main__":
    main()
