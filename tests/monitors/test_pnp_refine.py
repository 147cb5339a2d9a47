"""VERF-PnP's second pass near epsilon: from its own corrected pose, the offset is measured again; on the sensor
images of the room (noise, blur, exposure), the refined offset's error is smaller than the first pass's."""

import numpy as np
import pytest
from scipy.special import ndtr
from helpers import offset_pose, random_unit

from verf import VerfPnP
from verf.errors import InvalidInputError
from verf.monitors.pnp import PnPMonitorConfig

EPS = 0.05


def _cases(room, factors, seed=7):
    rng = np.random.default_rng(seed)
    for k, f in enumerate(factors):
        T = room.views[(5 * k + 3) % len(room.views)]
        yield T, offset_pose(T, f * EPS * random_unit(rng)), f, room.sensor_image(T, rng)


def test_second_pass_runs_in_its_band_and_shortens_the_error(room):
    one, two = VerfPnP(PnPMonitorConfig(refine_band=None)), VerfPnP()
    err1, err2 = [], []
    for T, E, f, image in _cases(room, [0.95, 1.05, 1.0, 1.1, 0.9, 1.2]):
        v1 = one.check(image, E, room.intrinsics, EPS, room.map)
        v2 = two.check(image, E, room.intrinsics, EPS, room.map)
        assert v1.verified and v2.verified
        assert "pass_2" not in v1.extras
        p2 = v2.extras["pass_2"]
        assert p2["ran"] and p2["first_offset_over_epsilon"] == pytest.approx(v1.offset_norm / EPS)
        assert p2["second_offset_over_epsilon"] == pytest.approx(v2.offset_norm / EPS)
        true = f * EPS
        err1.append(v1.offset_norm - true)
        err2.append(v2.offset_norm - true)
        centre = np.asarray(v2.corrected_world_from_cam)[:3, 3]
        assert np.linalg.norm(centre - T[:3, 3]) < 0.2 * EPS  # the second corrected pose is near the truth
        assert v2.times.total > v1.times.total  # a second render and flow
        # T2 is as uncertain as the second solve along the new offset, and never sharper than one pass
        std = v2.extras["offset_std"]
        assert std == max(v1.extras["offset_std"], p2["second_offset_std_over_epsilon"] * EPS)
        assert v2.confidence == pytest.approx(float(ndtr((EPS - v2.offset_norm) / np.hypot(0.1 * EPS, std))))
        assert np.asarray(v2.extras["offset_covariance"]).shape == (3, 3)
        assert v2.correction_accepted is v1.correction_accepted is None  # validate_correction is off by default
    assert np.mean(np.abs(err2)) < np.mean(np.abs(err1)), (err1, err2)


def test_outside_the_band_one_pass(room):
    one, two = VerfPnP(PnPMonitorConfig(refine_band=None)), VerfPnP()
    for T, E, f, image in _cases(room, [0.3, 2.0]):
        v1 = one.check(image, E, room.intrinsics, EPS, room.map)
        v2 = two.check(image, E, room.intrinsics, EPS, room.map)
        assert "pass_2" not in v2.extras
        assert v2.confidence == v1.confidence and v2.offset_norm == v1.offset_norm


@pytest.mark.parametrize("band", [(1.0, 0.5), (-0.1, 1.0), (0.7, float("nan"))])
def test_a_band_that_is_not_one_is_refused(band):
    with pytest.raises(InvalidInputError, match="refine_band"):
        PnPMonitorConfig(refine_band=band)
