"""The streaming API on the tiny scene: verdicts, alert and blind states, the fused hook, real-time mode."""

import time
from types import SimpleNamespace

import numpy as np
import pytest

from verf.errors import InvalidImageError, InvalidInputError, InvalidPoseError
from verf.monitoring import AlertConfig, MonitoringConfig, RealtimeMonitor, TrajectoryMonitor
from verf.poses import axis_angle, make_pose
from verf.scenes import build_scene


@pytest.fixture(scope="module")
def tiny():
    scene = build_scene("tiny")
    rng = np.random.default_rng(5)
    photos = [scene.sensor_image(T, rng) for T in scene.views[:4]]
    return scene, photos


def offset(T, d):
    T = T.copy()
    T[:3, 3] += d
    return T


def test_alert_then_blind_then_clear(tiny):
    scene, photos = tiny
    eps = scene.epsilon
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, eps, MonitoringConfig(alert=AlertConfig(k=2, n=3, m=2, blind_after=2)))
    far = 3 * eps * np.array([0.0, 0.6, 0.8])
    blank = np.full_like(photos[0], 0.05)
    seq = [(photos[0], scene.views[0]), (photos[1], offset(scene.views[1], far)), (photos[2], offset(scene.views[2], far)),
           (blank, scene.views[3]), (blank, scene.views[3]), (photos[3], scene.views[3]), (photos[0], scene.views[0])]
    res = [mon.update(0.1 * i, img, T) for i, (img, T) in enumerate(seq)]
    assert [r.decision for r in res] == ["accept", "reject", "reject", "cannot-verify", "cannot-verify", "accept", "accept"]
    assert [r.alert for r in res] == [False, False, True, True, True, True, False]
    assert [r.blind for r in res] == [False, False, False, False, True, False, False]
    assert res[4].state == "alert+blind" and "blind-raised" in res[4].events
    assert "nearly uniform" in res[3].reason  # the blank frame says why it cannot be verified
    assert all(not v["accepted"] for v in res[3].verdicts.values())
    assert [r.index for r in res] == list(range(7))
    for r in res:
        d = r.to_dict()
        assert d["state"] == r.state and all(np.isfinite(v["confidence"]) for v in d["verdicts"].values())


def test_cam_from_body(tiny):
    scene, photos = tiny
    cam_from_body = make_pose(axis_angle(np.array([0.0, 0.0, 1.0]), 0.7), np.array([0.1, 0.0, -0.05]))
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig(methods=("verf-pnp",)),
                            cam_from_body=cam_from_body)
    world_from_body = scene.views[1] @ cam_from_body
    r = mon.update(0.0, photos[1], world_from_body)
    np.testing.assert_allclose(r.position_est, scene.views[1][:3, 3], atol=1e-12)
    assert r.decision == "accept"
    # the same body pose read as a camera pose is wrong: rejected or unverifiable, never accepted
    plain = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig(methods=("verf-pnp",)))
    assert plain.update(0.0, photos[1], world_from_body).decision != "accept"


def always_accept(verdicts):
    """A stand-in fused verdict: accepts everything (tests that the hook decides)."""
    return SimpleNamespace(confidence=1.0, accepted=True, verified=True, reason=None, n_final=0, offset_norm=None,
                           rotation_error_deg=None, times=SimpleNamespace(total=0.0))


def test_fused_hook_decides(tiny):
    scene, photos = tiny
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig(fuse=always_accept))
    r = mon.update(0.0, photos[1], offset(scene.views[1], [0.2, 0.0, 0.0]))
    assert r.verdicts["verf-pnp"]["accepted"] is False
    assert r.fused["accepted"] is True and r.decision == "accept"


def test_bad_inputs_raise_typed_errors(tiny):
    scene, photos = tiny
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon)
    bad = scene.views[0].copy()
    bad[0, 3] = np.nan
    with pytest.raises(InvalidPoseError):
        mon.update(0.0, photos[0], bad)
    with pytest.raises(InvalidInputError, match="timestamp"):
        mon.update(float("nan"), photos[0], scene.views[0])
    with pytest.raises(InvalidImageError):
        mon.update(0.0, photos[0][:10], scene.views[0])
    with pytest.raises(InvalidInputError, match="epsilon"):
        TrajectoryMonitor(scene.map, scene.intrinsics, -1.0)
    with pytest.raises(InvalidInputError, match="render"):
        TrajectoryMonitor(object(), scene.intrinsics, 0.05)
    with pytest.raises(InvalidInputError):
        RealtimeMonitor(mon, budget_s=0.0)
    with pytest.raises(InvalidInputError):
        RealtimeMonitor(mon, budget_s=1.0, max_queue=0)


def test_realtime_skips_when_behind_and_keeps_order(tiny):
    scene, photos = tiny
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig(methods=("verf-pnp",)))
    rt = RealtimeMonitor(mon, budget_s=0.5, max_queue=1)
    for i in range(8):  # a camera much faster than the checks: submit never waits for one
        t = time.perf_counter()
        rt.submit(0.01 * i, photos[i % 4], scene.views[i % 4])
        assert time.perf_counter() - t < 0.05
    res = rt.close()
    assert [r.index for r in res] == list(range(8))  # every frame reported once, in order
    skipped = [r for r in res if r.status == "skipped"]
    checked = [r for r in res if r.status == "checked"]
    assert skipped and checked and rt.max_queue_seen <= 1
    assert all("queue full" in r.reason or "budget" in r.reason for r in skipped)
    assert all(r.decision == "accept" for r in checked)
    assert res[-1].status == "checked"  # the newest frame is the one kept
    with pytest.raises(InvalidInputError, match="closed"):
        rt.submit(1.0, photos[0], scene.views[0])


def test_realtime_checks_everything_when_in_time(tiny):
    scene, photos = tiny
    mon = TrajectoryMonitor(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig(methods=("verf-pnp",)))
    rt = RealtimeMonitor(mon, budget_s=30.0, max_queue=4)
    out = []
    for i in range(3):
        rt.submit(0.1 * i, photos[i], scene.views[i])
        while len(out) <= i:  # a slow camera: wait for each result
            out += rt.results()
            time.sleep(0.01)
    out += rt.close()
    assert [r.status for r in out] == ["checked"] * 3 and [r.index for r in out] == [0, 1, 2]
    assert all(r.latency_s > 0 for r in out)
