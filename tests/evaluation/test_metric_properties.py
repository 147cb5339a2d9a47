"""Property tests of verf.evaluation.metrics against brute-force references and invariances.

hypothesis draws labels and scores (with ties: scores are rounded to a grid); each metric must
match a slow reference written straight from its definition and keep the invariances that
define it (AUROC: ranks only; inverted scores give 1 - AUROC; ECE: zero for calibrated bins).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verf.evaluation.metrics import auroc, brier, confusion, expected_calibration_error, summarise

PROPS = settings(max_examples=60, deadline=None)


@st.composite
def labelled_scores(draw, min_size: int = 2, max_size: int = 60, both_classes: bool = True):
    n = draw(st.integers(min_size, max_size))
    labels = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), bool)
    if both_classes and (labels.all() or not labels.any()):
        labels[0] = not labels[0]
    grid = draw(st.sampled_from([4, 10, 1000]))  # coarse grids make ties
    scores = np.array(draw(st.lists(st.integers(0, grid), min_size=n, max_size=n)), float) / grid
    return labels, scores


def auroc_reference(labels, scores) -> float:
    """P(score of a positive > score of a negative), ties counting half, over every pair."""
    pos, neg = scores[labels], scores[~labels]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (len(pos) * len(neg))


@PROPS
@given(labelled_scores())
def test_auroc_matches_the_pairwise_definition(data):
    labels, scores = data
    assert auroc(labels, scores) == pytest.approx(auroc_reference(labels, scores), abs=1e-12)


@PROPS
@given(labelled_scores(), st.sampled_from(["cube", "exp", "affine", "logit"]))
def test_auroc_is_invariant_to_strictly_increasing_transforms(data, transform):
    labels, scores = data
    f = {
        "cube": lambda s: (s - 0.3) ** 3,
        "exp": lambda s: np.exp(5 * s),
        "affine": lambda s: 3 * s + 7,
        "logit": lambda s: np.log((s + 1e-3) / (1 + 1e-3 - s)),
    }[transform]
    assert auroc(labels, f(scores)) == pytest.approx(auroc(labels, scores), abs=1e-12)


@PROPS
@given(labelled_scores())
def test_auroc_of_inverted_scores_or_labels_is_one_minus(data):
    labels, scores = data
    a = auroc(labels, scores)
    assert 0.0 <= a <= 1.0
    assert auroc(labels, 1.0 - scores) == pytest.approx(1.0 - a, abs=1e-12)
    assert auroc(~labels, scores) == pytest.approx(1.0 - a, abs=1e-12)


@PROPS
@given(st.integers(1, 30), st.integers(1, 30))
def test_auroc_of_a_perfect_ranking_is_one_and_of_one_class_nan(n_pos, n_neg):
    labels = np.r_[np.ones(n_pos, bool), np.zeros(n_neg, bool)]
    scores = np.r_[np.linspace(0.6, 1.0, n_pos), np.linspace(0.0, 0.4, n_neg)]
    assert auroc(labels, scores) == 1.0
    assert auroc(labels, -scores) == 0.0
    assert np.isnan(auroc(labels[:n_pos], scores[:n_pos]))


def ece_reference(labels, scores, n_bins=10) -> float:
    total = 0.0
    for b in range(n_bins):
        lo, hi = b / n_bins, (b + 1) / n_bins
        m = (scores >= lo) & ((scores < hi) if b < n_bins - 1 else (scores <= hi))
        if m.any():
            total += m.sum() / len(scores) * abs(labels[m].mean() - scores[m].mean())
    return total


@PROPS
@given(labelled_scores(min_size=1, both_classes=False))
def test_ece_matches_its_definition_and_bounds(data):
    labels, scores = data
    e = expected_calibration_error(labels, scores)
    assert e == pytest.approx(ece_reference(labels.astype(float), scores), abs=1e-12)
    assert 0.0 <= e <= 1.0
    # Binning can only hide miscalibration: ECE >= |mean label - mean confidence| (one big bin).
    assert e >= abs(labels.mean() - scores.mean()) - 1e-12


@PROPS
@given(st.lists(st.integers(0, 4), min_size=10, max_size=10), st.integers(0, 2**32 - 1))
def test_ece_is_zero_for_perfectly_calibrated_bins(multiples, seed):
    """In every bin the fraction of positives equals the (single) confidence in that bin."""
    labels, scores = [], []
    for b, m in enumerate(multiples):
        n = 20 * m
        c = (b + 0.5) / 10  # 0.05, 0.15, ...: n * c is a whole number for n a multiple of 20
        k = round(n * c)
        labels += [True] * k + [False] * (n - k)
        scores += [c] * n
    if not labels:
        return
    order = np.random.default_rng(seed).permutation(len(labels))
    y, s = np.array(labels)[order], np.array(scores)[order]
    assert expected_calibration_error(y, s) == pytest.approx(0.0, abs=1e-12)
    # Move every confidence to the bin's edge, same bins: now off by 0.05 everywhere.
    assert expected_calibration_error(y, s - 0.049) == pytest.approx(0.049, abs=1e-9)


@PROPS
@given(labelled_scores(min_size=1, both_classes=False))
def test_brier_bounds_and_definition(data):
    labels, scores = data
    b = brier(labels, scores)
    assert 0.0 <= b <= 1.0
    assert b == pytest.approx(np.mean((scores - labels) ** 2), abs=1e-12)
    assert brier(labels, labels.astype(float)) == 0.0
    assert brier(labels, 1.0 - labels.astype(float)) == 1.0
    assert brier(labels, np.full(len(labels), 0.5)) == pytest.approx(0.25)


@PROPS
@given(labelled_scores(min_size=1, both_classes=False), st.floats(0.05, 0.95))
def test_confusion_counts_are_consistent(data, cutoff):
    labels, scores = data
    accepted = scores >= cutoff
    c = confusion(labels, accepted)
    assert min(c.tp, c.tn, c.fp, c.fn) >= 0
    assert c.n == len(labels)
    assert c.tp + c.fn == labels.sum()  # positives: within epsilon
    assert c.tp + c.fp == accepted.sum()  # accepted
    assert c.fp == np.sum(accepted & ~labels) and c.fn == np.sum(~accepted & labels)
    assert c.accuracy == pytest.approx(np.mean(accepted == labels))
    s = summarise(labels, scores, accepted)
    assert (s["tp"], s["tn"], s["fp"], s["fn"], s["n"]) == (c.tp, c.tn, c.fp, c.fn, len(labels))
    assert s["positives"] == labels.sum() and s["accuracy"] == pytest.approx(c.accuracy)
    assert s["brier"] == pytest.approx(brier(labels, scores))
    assert s["ece"] == pytest.approx(expected_calibration_error(labels, scores))
    # Accepting everything: no false rejects; rejecting everything: no false accepts.
    assert confusion(labels, np.ones(len(labels), bool)).fn == 0
    assert confusion(labels, np.zeros(len(labels), bool)).fp == 0
