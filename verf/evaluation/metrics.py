"""Scores of a monitor over many tests: the paper's table, AUROC, ECE, Brier."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import rankdata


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
