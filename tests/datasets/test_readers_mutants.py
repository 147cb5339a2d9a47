"""Dataset readers pinned where benchmarks/mutation_check.py found the other tests blind: COLMAP's near/far bounds are
depths along each view's optical axis, so they bracket what the view sees."""

import numpy as np


def test_colmap_near_far_bracket_the_true_depths_of_each_view(tmp_path):
    from verf.cli import main
    from verf.datasets import load_dataset
    from verf.scenes import build_scene

    out = tmp_path / "tiny_colmap"
    assert main(["scene-export", "tiny", str(out), "--format", "colmap", "--frames", "4"]) == 0
    ds = load_dataset(out)
    scene = build_scene("tiny")
    assert ds.near_far is not None and ds.near_far.shape == (4, 2)
    for (near, far), T in zip(ds.near_far, ds.world_from_cam):
        z = scene.world.render_depth(scene.intrinsics, T)
        z = z[np.isfinite(z) & (z > 0)]
        lo, hi = np.percentile(z, [1, 99])
        assert 0.5 * lo <= near <= np.median(z) <= far <= 2.0 * hi, (near, far, lo, hi)
