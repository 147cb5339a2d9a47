"""verf-fused-safe: accepts only when the monitors are confident the error is below epsilon."""

import pytest

from verf.errors import InvalidInputError
from verf.monitors.base import Verdict
from verf.monitors.fused import FusedConfig, VerfFused, fuse_safe


def _light(conf=0.9, verified=True):
    return Verdict("verf-light", conf, conf >= 0.5, 0.05, verified=verified, rotation_error_deg=0.1,
                   reason=None if verified else "cannot verify: x")


def _pnp(conf=0.99, offset=0.02, verified=True):
    return Verdict("verf-pnp", conf, conf >= 0.5, 0.05, verified=verified, offset_norm=offset, rotation_error_deg=0.1,
                   reason=None if verified else "cannot verify: y")


@pytest.fixture(scope="module")
def safe():
    return VerfFused(FusedConfig(operating_point="safe"))


def test_confident_agreeing_monitors_are_accepted(safe):
    v = safe.combine(_light(0.95), _pnp(0.999, 0.01))
    assert v.method == "verf-fused-safe" and v.accepted and "too_close_to_call" not in v.extras


@pytest.mark.parametrize("light,pnp,why", [
    (_light(0.1), _pnp(0.99, 0.02), "disagree"),
    (_light(0.9), _pnp(0.6, 0.047), "P(error < epsilon)"),
    (_light(0.9), _pnp(verified=False), "verf-pnp could not verify"),
])
def test_too_close_to_call_is_a_reject_that_says_why(safe, light, pnp, why):
    v = safe.combine(light, pnp)
    assert v.verified and not v.accepted and why in v.extras["too_close_to_call"]
    assert why in v.summary()


def test_the_paper_cut_off_would_accept_what_safe_refuses(safe):
    light, pnp = _light(0.9), _pnp(0.6, 0.047)
    assert VerfFused(FusedConfig()).combine(light, pnp).accepted
    assert not safe.combine(light, pnp).accepted


def test_neither_verified_is_cannot_verify(safe):
    v = safe.combine(_light(verified=False), _pnp(verified=False))
    assert not v.verified and v.reason.startswith("cannot verify")


def test_fuse_safe_needs_both_monitors():
    assert fuse_safe({"verf-pnp": _pnp()}) is None
    assert fuse_safe({"verf-light": _light(), "verf-pnp": _pnp(0.999, 0.01)}).accepted


def test_config_is_checked():
    with pytest.raises(InvalidInputError):
        VerfFused(FusedConfig(operating_point="careful"))
    with pytest.raises(InvalidInputError):
        VerfFused(FusedConfig(operating_point="safe", safe_pnp_confidence=1.5))


def test_a_clear_miss_is_a_plain_reject(safe):
    v = safe.combine(_light(0.02), _pnp(0.0, 0.1))  # 2 epsilon off: nothing close about it
    assert v.verified and not v.accepted and "too_close_to_call" not in v.extras
