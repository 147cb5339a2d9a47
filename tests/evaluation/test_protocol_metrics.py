import numpy as np
import pytest

from verf.errors import InvalidInputError
from verf.evaluation.metrics import auroc, brier, confusion, expected_calibration_error, summarise
from verf.evaluation.protocol import generate_tests
from verf.poses import rotation_angle_deg

VIEWS = np.stack([np.eye(4)] * 5)


def test_positive_rate_is_the_protocols():
    tests = generate_tests(VIEWS, 0.05, 6000, seed=1)
    rate = np.mean([t.label for t in tests])
    # P(positive) = 1/2 * 1/1.2 = 5/12; 6000 draws give a standard error of 0.0064.
    assert rate == pytest.approx(5 / 12, abs=0.02)
    low = [t.position_error / 0.05 for t in tests if t.regime == "low"]
    high = [t.position_error / 0.05 for t in tests if t.regime == "high"]
    assert 0 <= min(low) and max(low) <= 1.2 and 1.2 <= min(high) and max(high) <= 4.0
    assert len(low) == pytest.approx(3000, abs=200)


def test_reproducible_from_the_seed():
    a = generate_tests(VIEWS, 0.05, 50, seed=7, rotation=True)
    b = generate_tests(VIEWS, 0.05, 50, seed=7, rotation=True)
    c = generate_tests(VIEWS, 0.05, 50, seed=8, rotation=True)
    assert all(np.array_equal(x.world_from_est, y.world_from_est) for x, y in zip(a, b))
    assert not all(np.array_equal(x.world_from_est, y.world_from_est) for x, y in zip(a, c))


def test_rotation_variant_and_translation_variant():
    rot = generate_tests(VIEWS, 0.05, 300, seed=2, rotation=True)
    angles = [rotation_angle_deg(t.world_from_est[:3, :3]) for t in rot]
    assert max(angles) <= 1.0 + 1e-9 and np.mean(angles) == pytest.approx(0.5, abs=0.07)
    np.testing.assert_allclose([t.rotation_error_deg for t in rot], angles, atol=1e-6)
    plain = generate_tests(VIEWS, 0.05, 50, seed=2)
    assert all(np.array_equal(t.world_from_est[:3, :3], np.eye(3)) for t in plain)
    for t in plain:
        assert np.linalg.norm(t.world_from_est[:3, 3] - t.world_from_gt[:3, 3]) == pytest.approx(t.position_error)


def test_generator_rejects_nonsense():
    with pytest.raises(InvalidInputError):
        generate_tests(VIEWS, 0.0, 10, 0)
    with pytest.raises(InvalidInputError):
        generate_tests(VIEWS, 0.05, 0, 0)
    with pytest.raises(InvalidInputError):
        generate_tests(VIEWS, 0.05, 10, 0, view_indices=[])


def test_metrics_against_hand_computed_values():
    labels = np.array([1, 1, 1, 0, 0, 0, 0, 1], bool)
    conf = np.array([0.9, 0.8, 0.3, 0.6, 0.2, 0.1, 0.4, 0.7])
    acc = conf >= 0.5
    c = confusion(labels, acc)
    assert (c.tp, c.tn, c.fp, c.fn) == (3, 3, 1, 1) and c.accuracy == 0.75
    # Pairs (pos, neg) ranked correctly: pos {0.9, 0.8, 0.3, 0.7} vs neg {0.6, 0.2, 0.1, 0.4}:
    # 0.9: 4, 0.8: 4, 0.7: 4, 0.3: 2 (beats 0.2, 0.1) -> 14 / 16.
    assert auroc(labels, conf) == pytest.approx(14 / 16)
    assert auroc(np.array([1, 0], bool), np.array([0.5, 0.5])) == pytest.approx(0.5)  # ties count half
    assert brier(labels, conf) == pytest.approx(np.mean((conf - labels) ** 2))
    # ECE, 10 bins: every sample alone in its bin except none; |label - conf| averaged.
    assert expected_calibration_error(labels, conf) == pytest.approx(np.mean(np.abs(labels - conf)))
    # Two in one bin: [0.61, 0.69] with labels [1, 0]: |0.5 - 0.65| * 2/2.
    assert expected_calibration_error(np.array([1, 0], bool), np.array([0.61, 0.69])) == pytest.approx(0.15)
    s = summarise(labels, conf, acc)
    assert s["positives"] == 4 and s["n"] == 8
    assert np.isnan(auroc(np.ones(3, bool), np.ones(3)))


def test_precision_coverage_rewards_ranking_and_not_constant_scores():
    from verf.evaluation.metrics import precision_coverage

    labels = np.array([True, True, False, False, True, False])
    perfect = np.array([0.9, 0.8, 0.1, 0.2, 0.7, 0.3])
    cov, prec, area = precision_coverage(labels, perfect)
    np.testing.assert_allclose(cov, np.arange(1, 7) / 6)
    assert prec.tolist() == [1.0, 1.0, 1.0, 0.75, 0.6, 0.5] and area > 0.8
    _, _, inverted = precision_coverage(labels, 1 - perfect)
    _, _, constant = precision_coverage(labels, np.full(6, 0.5))
    assert inverted <= constant < area
    assert constant <= np.mean(labels) + 1e-12  # ties broken against the method


def test_wilson_interval_known_values():
    from verf.evaluation.metrics import wilson

    lo, hi = wilson(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3  # holds at 0 successes, unlike the normal interval
    lo, hi = wilson(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson(196, 200)
    assert lo < 0.98 < hi and hi <= 1.0
    assert all(x != x for x in wilson(0, 0))  # NaN: nothing to bound


def test_mcnemar_counts_only_discordant_pairs():
    import numpy as np

    from verf.evaluation.metrics import mcnemar

    a = np.array([True] * 50 + [True] * 10 + [False] * 5)
    b = np.array([True] * 50 + [False] * 10 + [False] * 5)
    r = mcnemar(a, b)
    assert r["only_a_right"] == 10 and r["only_b_right"] == 0 and abs(r["p_value"] - 2 * 0.5**10) < 1e-12
    assert mcnemar(a, a)["p_value"] == 1.0


def test_false_accepts_by_band():
    import numpy as np

    from verf.evaluation.metrics import false_accepts_by_band

    e = np.array([0.5, 1.0, 1.05, 1.1, 1.2, 1.25, 3.0])
    a = np.array([True, True, False, True, False, False, True])
    r = false_accepts_by_band(e, a)
    assert r["bands"] == {"1-1.1": {"tests": 2, "accepted": 1}, "1.1-1.25": {"tests": 2, "accepted": 1},
                          ">=1.25": {"tests": 2, "accepted": 1}}
    assert r["worst_accepted"] == 3.0
    assert false_accepts_by_band(e, np.zeros(7, bool))["worst_accepted"] is None
