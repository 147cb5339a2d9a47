"""Metrics pinned where benchmarks/mutation_check.py found the other tests blind: the worst accepted error counts
only over-epsilon tests, and the false-accept interval is over the negatives."""

import numpy as np
import pytest

from verf.evaluation.metrics import false_accepts_by_band, summarise, wilson


def test_worst_accepted_is_over_epsilon_only():
    r = false_accepts_by_band(np.array([0.9, 0.5, 1.2]), np.array([True, True, False]))
    assert r["worst_accepted"] is None
    assert false_accepts_by_band(np.array([0.9, 1.05]), np.array([True, True]))["worst_accepted"] == 1.05


def test_false_accept_interval_is_over_the_negatives():
    labels = np.array([1, 1, 1, 1, 1, 1, 0, 0, 0, 0], bool)
    accepted = np.array([1, 1, 1, 1, 1, 0, 1, 0, 0, 0], bool)
    s = summarise(labels, accepted.astype(float), accepted)
    assert s["false_accept_rate_ci"] == pytest.approx(wilson(1, 4))
    assert s["accuracy_ci"] == pytest.approx(wilson(8, 10))
