"""VERF-PnP's cut-off, pinned on frames whose confidence lies between 0.05 and 0.5 (benchmarks/mutation_check.py: the
targeted tests only saw confidences near 0 or 1, where any cut-off gives the same answers)."""

import numpy as np

from verf.monitors import VerfPnP
from verf.monitors.pnp import PnPMonitorConfig


def test_pnp_accepts_exactly_at_its_cut_off(tiny_scene):
    scene = tiny_scene
    assert PnPMonitorConfig().cutoff == 0.5
    pnp = VerfPnP()
    rng = np.random.default_rng(0)
    confidences = []
    for view, factor in ((1, 1.0), (3, 1.05), (5, 1.1), (7, 1.15), (9, 1.2)):
        T = scene.views[view]
        E = T.copy()
        E[:3, 3] += factor * scene.epsilon * np.array([0.6, 0.0, 0.8])
        v = pnp.check(scene.sensor_image(T, rng), E, scene.intrinsics, scene.epsilon, scene.map)
        if v.verified:
            assert v.accepted == (v.confidence >= 0.5), (view, v.confidence)
            confidences.append(v.confidence)
    assert any(0.05 <= c < 0.5 for c in confidences), confidences  # the test is sharp where a wrong cut-off differs
