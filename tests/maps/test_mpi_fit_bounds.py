"""map-fit on a capture without near/far bounds names the command-line options that give them."""

import numpy as np
import pytest

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages
from verf.errors import InvalidInputError
from verf.maps.mpi_fit import MPIFitConfig, build_geometry


def test_missing_bounds_name_the_options():
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[1, 0, 3] = 0.1
    ds = PosedImages("nobounds", [np.zeros((8, 8, 3), np.float32)] * 2, [Intrinsics(8.0, 8.0, 4.0, 4.0, 8, 8)] * 2,
                     poses, "m")
    with pytest.raises(InvalidInputError, match="--near NEAR --far FAR"):
        build_geometry(ds, np.arange(2), MPIFitConfig())
    build_geometry(ds, np.arange(2), MPIFitConfig(near=0.5, far=5.0))  # given: fits
