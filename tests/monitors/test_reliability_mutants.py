"""The map-reliability gate switched off (benchmarks/mutation_check.py): with gate=False a signal below its bound is
reported, never a refusal; with the gate on, the same signal refuses."""

from types import SimpleNamespace

import numpy as np
import pytest

from verf.monitors.reliability import ReliabilityConfig, assess


def test_gate_off_reports_a_failing_pnp_support_and_never_refuses():
    obs = SimpleNamespace(n_features=100, extras={"reliability": {"ncc_median": 0.9, "support": 0.9, "spread": 1.0}})
    depth = SimpleNamespace(solution=SimpleNamespace(inliers=np.arange(100) < 5), n_valid=100)  # 5 of 100 fit
    signals, why = assess(obs, depth, ReliabilityConfig(gate=False))
    assert signals["pnp_support"] == pytest.approx(0.05) and why is None
    signals, why = assess(obs, depth, ReliabilityConfig())
    assert why is not None and "5 %" in why
