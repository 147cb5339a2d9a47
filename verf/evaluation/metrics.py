"""Scores of a monitor over many tests: the paper's table, AUROC, ECE, Brier."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import binomtest, norm, rankdata

BANDS = ((1.0, 1.1), (1.1, 1.25), (1.25, float("inf")))
"""Over-epsilon tests by how far off they are (error / epsilon): a false accept at 1.05 epsilon is a boundary call,
one at 1.3 epsilon a failure."""


@dataclass
class Confusion:
    tp: int
    tn: int
    fp: int
    fn: int

    @property
    def n(self) -> int:
        return self.tp + self.tn + self.fp + self.fn

    @property
    def accuracy(self) -> float:
        return (self.tp + self.tn) / self.n if self.n else float("nan")


def confusion(labels: np.ndarray, accepted: np.ndarray) -> Confusion:
    """Positive = the estimate is within epsilon; a monitor 'accepts' when it says so."""
    y, a = np.asarray(labels, bool), np.asarray(accepted, bool)
    return Confusion(int(np.sum(y & a)), int(np.sum(~y & ~a)), int(np.sum(~y & a)), int(np.sum(y & ~a)))


def auroc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties count half); NaN with one class only."""
    y, s = np.asarray(labels, bool), np.asarray(scores, float)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def expected_calibration_error(labels: np.ndarray, scores: np.ndarray, n_bins: int = 10) -> float:
    """ECE over equal-width confidence bins: sum_b |B|/N |mean(label) - mean(conf)|."""
    y, s = np.asarray(labels, float), np.asarray(scores, float)
    if len(y) == 0:
        return float("nan")
    bins = np.minimum((s * n_bins).astype(int), n_bins - 1)
    ece = 0.0
    for b in range(n_bins):
        m = bins == b
        if m.any():
            ece += m.mean() * abs(y[m].mean() - s[m].mean())
    return float(ece)


def brier(labels: np.ndarray, scores: np.ndarray) -> float:
    y, s = np.asarray(labels, float), np.asarray(scores, float)
    return float(np.mean((s - y) ** 2)) if len(y) else float("nan")


def latency_stats(seconds: np.ndarray) -> dict:
    t = np.asarray(seconds, float) * 1e3
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "mean_ms": float(np.mean(t))}


def summarise(labels: np.ndarray, confidences: np.ndarray, accepted: np.ndarray) -> dict:
    c = confusion(labels, accepted)
    return {
        "accuracy_ci": wilson(c.tp + c.tn, c.n), "false_accept_rate_ci": wilson(c.fp, c.fp + c.tn),
        **asdict(c), "n": c.n, "positives": int(np.sum(labels)), "accuracy": c.accuracy,
        "auroc": auroc(labels, confidences), "ece": expected_calibration_error(labels, confidences),
        "brier": brier(labels, confidences),
        "false_accept_rate": c.fp / max(c.fp + c.tn, 1), "false_reject_rate": c.fn / max(c.fn + c.tp, 1),
    }


def precision_coverage(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Accuracy of the accepted answers as the confidence cut-off sweeps from high to low.

    Returns (coverage (N,), precision (N,), area under the precision-coverage curve): accepting
    the k most confident estimates gives coverage k / N and precision = the fraction of them whose
    error is under epsilon. Ties are broken against the method (negatives first), so a constant
    score earns only the base rate.
    """
    labels = np.asarray(labels, bool)
    scores = np.asarray(scores, float)
    if labels.size == 0:
        return np.zeros(0), np.zeros(0), 0.0
    order = np.lexsort((labels, -scores))  # by score descending, negatives first within a tie
    hits = np.cumsum(labels[order])
    k = np.arange(1, labels.size + 1)
    coverage, precision = k / labels.size, hits / k
    return coverage, precision, float(np.mean(precision))


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (NaN, NaN for n = 0): unlike the normal one it stays in [0, 1]
    and holds at 0 or n successes, which false-accept counts often are."""
    if n <= 0:
        return float("nan"), float("nan")
    z = float(norm.ppf(0.5 + level / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def mcnemar(correct_a: np.ndarray, correct_b: np.ndarray) -> dict:
    """McNemar's exact test of two methods on the same tests, paired test for test: the two-sided binomial p-value
    of the discordant pairs (a right and b wrong, against a wrong and b right)."""
    a, b = np.asarray(correct_a, bool), np.asarray(correct_b, bool)
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    p = 1.0 if only_a + only_b == 0 else float(binomtest(only_a, only_a + only_b, 0.5).pvalue)
    return {"only_a_right": only_a, "only_b_right": only_b, "p_value": p}


def false_accepts_by_band(error_over_epsilon: np.ndarray, accepted: np.ndarray) -> dict:
    """Over-epsilon tests per band of BANDS with how many were accepted, and the largest error ever accepted."""
    e, a = np.asarray(error_over_epsilon, float), np.asarray(accepted, bool)
    bands = {}
    for lo, hi in BANDS:
        m = (e >= lo) & (e < hi)
        bands[f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"] = {"tests": int(m.sum()), "accepted": int((m & a).sum())}
    over = (e >= 1.0) & a
    return {"bands": bands, "worst_accepted": float(e[over].max()) if over.any() else None}
