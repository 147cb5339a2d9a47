"""verf evaluate --max-side: a dataset shrunk for evaluation keeps its cameras consistent with its images."""

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages
from verf.datasets.evaluation import shrink
from verf.errors import InvalidInputError, VerfError


def _dataset(w=60, h=40, n=2, depth=True):
    rng = np.random.default_rng(0)
    K = Intrinsics(fx=50.0, fy=52.0, cx=29.5, cy=19.5, width=w, height=h)
    images = [rng.random((h, w, 3), dtype=np.float32) for _ in range(n)]
    depths = [np.where(np.arange(w)[None, :] < w // 2, 1.0, 3.0).astype(np.float32).repeat(h, 0) for _ in range(n)]
    return PosedImages(name="t", images=images, intrinsics=[K] * n, world_from_cam=np.stack([np.eye(4)] * n),
                       units="m", depths=depths if depth else None)


def test_shrink_scales_images_intrinsics_and_depths_together():
    ds = _dataset()
    small = shrink(ds, 30)
    assert small.image_size == (20, 30) and small.intrinsics[0].shape == (20, 30)
    K0, K1 = ds.intrinsics[0], small.intrinsics[0]
    assert K1.fx == pytest.approx(K0.fx / 2) and K1.fy == pytest.approx(K0.fy / 2)
    # a world point lands where the resize moves its pixel: (u + 0.5) s - 0.5
    X = np.array([0.3, -0.1, 2.0])
    u0 = K0.K @ X / X[2]
    u1 = K1.K @ X / X[2]
    assert np.allclose(u1[:2], (u0[:2] + 0.5) * 0.5 - 0.5)
    assert set(np.unique(small.depths[0])) == {1.0, 3.0}  # nearest: no depth mixed across the edge
    assert small.images[0].mean() == pytest.approx(ds.images[0].mean(), abs=0.01)
    assert len(small) == len(ds) and small.world_from_cam is not None


def test_shrink_leaves_a_small_enough_dataset_alone():
    ds = _dataset(depth=False)
    assert shrink(ds, None) is ds and shrink(ds, 60) is ds and shrink(ds, 1000) is ds
    assert shrink(ds, 59).image_size[1] == 59 and shrink(ds, 59).depths is None


@pytest.mark.parametrize("bad", [7, 0, -3, 2.5, True, "480"])
def test_shrink_refuses_a_bad_size(bad):
    with pytest.raises(InvalidInputError, match="max_side"):
        shrink(_dataset(), bad)
    assert issubclass(InvalidInputError, VerfError)
