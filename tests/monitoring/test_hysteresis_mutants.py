"""The alert's hysteresis (benchmarks/mutation_check.py): clearing forgets the window, so rejections from before the
clear cannot re-raise the alert with one new rejection, even when the window is long enough to still hold them."""

from verf.monitoring.alerts import AlertConfig, AlertTracker


def test_clearing_forgets_the_rejections_before_it():
    t = AlertTracker(AlertConfig(k=2, n=4, m=2))
    states = [t.update(d) for d in ("reject", "reject", "accept", "accept", "reject")]
    assert [s.alert for s in states] == [False, True, True, False, False]
    assert states[3].events == ["alert-cleared"] and states[4].window_rejects == 1
