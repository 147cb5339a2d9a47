"""The monitors on exact synthetic geometry: the map renders the very world the sensor sees."""

import numpy as np
import pytest
from helpers import offset_pose, random_unit

from verf import DisparityCheck, LightConfig, VerfLight, VerfPnP
from verf.poses import axis_angle

EPS = 0.05


@pytest.fixture(scope="module")
def monitors():
    return {"light": VerfLight(), "pnp": VerfPnP(), "disparity": DisparityCheck()}


def exact_image(room, T):
    return room.map.render(room.intrinsics, T)


def cases(room, factor, n, seed):
    rng = np.random.default_rng(seed)
    for k in range(n):
        T = room.views[(3 * k + seed) % len(room.views)]
        d = random_unit(rng)
        yield T, offset_pose(T, factor * EPS * d), d


@pytest.mark.parametrize("name", ["light", "pnp"])
def test_confidence_high_below_and_low_above_epsilon(room, monitors, name):
    m = monitors[name]
    low = [m.check(exact_image(room, T), E, room.intrinsics, EPS, room.map).confidence for T, E, _ in cases(room, 0.4, 6, 1)]
    high = [m.check(exact_image(room, T), E, room.intrinsics, EPS, room.map).confidence for T, E, _ in cases(room, 2.5, 6, 2)]
    assert min(low) > 0.8, low
    assert max(high) < 0.2, high


def test_disparity_check_separates_at_room_scale(room, monitors):
    m = monitors["disparity"]
    low = [m.check(exact_image(room, T), E, room.intrinsics, EPS, room.map).confidence for T, E, _ in cases(room, 0.1, 4, 1)]
    high = [m.check(exact_image(room, T), E, room.intrinsics, EPS, room.map).confidence for T, E, _ in cases(room, 3.5, 4, 2)]
    assert np.mean(low) > np.mean(high)


def test_light_direction_matches_the_true_offset(room, monitors):
    errs = []
    for T, E, d in cases(room, 1.0, 6, 3):
        v = monitors["light"].check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
        errs.append(np.degrees(np.arccos(np.clip(np.dot(v.direction_world, -d), -1, 1))))
    assert np.median(errs) < 3.0 and max(errs) < 8.0, errs


def test_pnp_offset_and_correction(room, monitors):
    rel_errs, closer = [], []
    for factor in (0.5, 1.0, 2.0):
        for T, E, d in cases(room, factor, 3, 4):
            v = monitors["pnp"].check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
            rel_errs.append(abs(v.offset_norm - factor * EPS) / (factor * EPS))
            np.testing.assert_allclose(np.asarray(v.offset_world) / v.offset_norm, -d, atol=0.1)
            corrected = np.asarray(v.corrected_world_from_cam)
            closer.append(np.linalg.norm(corrected[:3, 3] - T[:3, 3]) < 0.3 * factor * EPS)
    assert np.median(rel_errs) < 0.03 and max(rel_errs) < 0.08, rel_errs
    assert all(closer)


def test_light_with_rotation_error_decides_as_well_as_without(room, monitors):
    rng = np.random.default_rng(7)
    right = {"none": 0, "rotated": 0}
    rot_err = []
    n = 0
    for factor in (0.3, 0.7, 1.6, 2.5):
        for k in range(3):
            T = room.views[(5 * k + int(10 * factor)) % len(room.views)]
            d = random_unit(rng)
            angle = rng.uniform(0.5, 1.0)
            R_err = axis_angle(random_unit(rng), np.radians(angle))
            img = exact_image(room, T)
            truth = factor < 1.0
            for key, R in (("none", None), ("rotated", R_err)):
                v = monitors["light"].check(img, offset_pose(T, factor * EPS * d, R), room.intrinsics, EPS, room.map)
                right[key] += v.accepted == truth
                if R is not None:
                    rot_err.append(abs(v.rotation_error_deg - angle))
            n += 1
    assert right["rotated"] >= right["none"] - 1, right
    assert right["rotated"] >= n - 1
    assert np.median(rot_err) < 0.1  # the verdict reports the rotation error it estimated


def test_paper_light_without_compensation_suffers_from_rotation(room):
    """Why we compensate: the paper's method assumes no rotation error."""
    rng = np.random.default_rng(8)
    paper, ours = VerfLight(LightConfig(compensate_rotation=False)), VerfLight()
    wrong_paper = wrong_ours = 0
    for k in range(6):
        T = room.views[k]
        E = offset_pose(T, 0.5 * EPS * random_unit(rng), axis_angle(random_unit(rng), np.radians(1.0)))
        img = exact_image(room, T)
        wrong_paper += not paper.check(img, E, room.intrinsics, EPS, room.map).accepted
        wrong_ours += not ours.check(img, E, room.intrinsics, EPS, room.map).accepted
    assert wrong_ours == 0 and wrong_paper >= 2


def test_scene_scale_changes_the_disparity_check_only(room, room_far, monitors):
    """Same offset, same epsilon, scene 10x farther: disparity flips, VERF keeps its answer."""
    rng = np.random.default_rng(9)
    flips = {"light": 0, "pnp": 0, "disparity": 0}
    n = 4
    for k in range(n):
        d = random_unit(rng)
        # A wrong estimate (2.5 eps): disparity rejects it up close and accepts it from far away.
        answers = {}
        for sc in (room, room_far):
            T = sc.views[k]
            E = offset_pose(T, 2.5 * EPS * d)
            img = exact_image(sc, T)
            answers[sc.name] = {name: m.check(img, E, sc.intrinsics, EPS, sc.map).accepted for name, m in monitors.items()}
        for name in flips:
            flips[name] += answers[room.name][name] != answers[room_far.name][name]
        assert not answers[room.name]["light"] and not answers[room_far.name]["light"]
        assert not answers[room.name]["pnp"] and not answers[room_far.name]["pnp"]
    assert flips["disparity"] >= n - 1 and flips["light"] == 0 and flips["pnp"] == 0, flips


def test_true_essential_matrix_path(room):
    T = room.views[2]
    E = offset_pose(T, 0.5 * EPS * np.array([0.6, 0.0, 0.8]))
    gt_from_est = np.linalg.inv(T) @ E
    from verf.monitors.light import known_relative_pose

    light = VerfLight(relative_pose=known_relative_pose(gt_from_est, 1.0))
    v = light.check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
    assert v.accepted and v.confidence > 0.9
    np.testing.assert_allclose(v.direction_world, -np.array([0.6, 0.0, 0.8]), atol=1e-6)


def test_pnp_correction_validated_by_light(room):
    from verf import PnPMonitorConfig

    T = room.views[4]
    E = offset_pose(T, 1.5 * EPS * np.array([0.0, 0.6, 0.8]))
    v = VerfPnP(PnPMonitorConfig(validate_correction=True)).check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
    assert not v.accepted  # the estimate is 1.5 eps off
    assert v.correction_accepted  # but its correction is within eps, and VERF-Light confirms it
    assert np.linalg.norm(np.asarray(v.corrected_world_from_cam)[:3, 3] - T[:3, 3]) < 0.2 * EPS


def test_light_rotation_model_test_is_wired_in(room):
    """rotation_significance: a level no rotation can pass makes VERF-Light use R = I (and still answer right on a
    rotation-free estimate); a lenient level keeps a real 0.8 deg rotation."""
    never = VerfLight(LightConfig(rotation_from="essential", rotation_significance=1e-300))
    for factor, accept in ((0.4, True), (2.5, False)):
        for T, E, _ in cases(room, factor, 3, 5):
            v = never.check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
            assert v.verified and v.accepted == accept, (factor, v.confidence, v.reason)
            assert v.rotation_error_deg == 0.0
    T = room.views[4]
    E = offset_pose(T, 0.4 * EPS * np.array([1.0, 0.0, 0.0]), axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(0.8)))
    v = VerfLight(LightConfig(rotation_from="essential", rotation_significance=0.01)).check(
        exact_image(room, T), E, room.intrinsics, EPS, room.map)
    assert v.rotation_error_deg == pytest.approx(0.8, abs=0.15)


def test_light_takes_its_rotation_from_the_map_depth_pose(room):
    """rotation_from=map-depth (the default): the rotation is VERF-PnP's, a real 0.8 deg rotation is recovered
    closely, and the verdicts stay right on both sides of epsilon."""
    light = VerfLight()
    assert light.config.rotation_from == "map-depth"
    T = room.views[4]
    R_err = axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(0.8))
    for factor, accept in ((0.4, True), (2.5, False)):
        E = offset_pose(T, factor * EPS * np.array([1.0, 0.0, 0.0]), R_err)
        v = light.check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
        assert v.verified and v.accepted == accept, (factor, v.confidence, v.reason)
        assert v.extras["rotation_from"] == "map-depth"
        assert v.rotation_error_deg == pytest.approx(0.8, abs=0.05)
        pnp = VerfPnP().check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
        assert v.rotation_error_deg == pytest.approx(pnp.rotation_error_deg, abs=1e-9)  # the same pose


def test_stereo_partner_lies_along_the_offset_and_the_pose_is_the_same_either_way(room):
    """partner=offset (the default) renders the stereo partner along the essential matrix's direction to the
    sensor camera: within a few degrees of the true offset on exact renders. partner=right is the paper's pair.
    On exact renders both give the true offset within 5 % of epsilon (measured: at most 3.1 %)."""
    from dataclasses import replace

    from verf.monitors.base import Stopwatch
    from verf.monitors.stereo import StereoPnPConfig, map_depth_pose

    pnp = VerfPnP()
    right = replace(pnp.config.stereo, partner="right", baseline_factor=2.0)
    for T, E, d in cases(room, 1.0, 4, 11):
        obs = pnp.observe(exact_image(room, T), E, room.intrinsics, EPS, room.map)
        true_offset = (np.linalg.inv(E) @ T)[:3, 3]
        for cfg in (StereoPnPConfig(), right):
            depth = map_depth_pose(obs, room.map, pnp.render_flow, cfg, Stopwatch())
            if cfg.partner == "offset":
                angle = np.degrees(np.arccos(np.clip(depth.direction @ true_offset / np.linalg.norm(true_offset), -1, 1)))
                assert angle < 5.0, angle
                assert depth.baseline == pytest.approx(cfg.baseline_factor * EPS)
            else:
                assert np.allclose(depth.direction, [1.0, 0.0, 0.0]) and depth.baseline == pytest.approx(2 * EPS)
            offset = -depth.solution.R.T @ depth.solution.t
            assert np.linalg.norm(offset - true_offset) < 0.05 * EPS, (cfg.partner, offset, true_offset)


def test_cheaper_flow_option_keeps_the_verdicts_on_exact_renders(room):
    """FlowSettings.cheaper(), the documented faster option, still separates 0.4 from 2.5 epsilon."""
    from verf.monitors import FlowSettings, PnPMonitorConfig

    fs = FlowSettings.cheaper()
    assert fs != FlowSettings()
    for m in (VerfLight(LightConfig(flow=fs)), VerfPnP(PnPMonitorConfig(flow=fs))):
        for factor, accept in ((0.4, True), (2.5, False)):
            for T, E, _ in cases(room, factor, 2, 7):
                v = m.check(exact_image(room, T), E, room.intrinsics, EPS, room.map)
                assert v.verified and v.accepted == accept, (m.name, factor, v.confidence, v.reason)


def test_light_keeps_only_test_pairs_that_fit_the_known_geometry():
    """VERF-Light's filter on the (render, test image) pairs: a flow error off the epipolar line, or one along it but
    pointing the wrong way (a point behind a camera), is dropped; exact pairs all stay."""
    from verf.camera import Intrinsics
    from verf.geometry import essential_from_pose, fundamental_from_essential
    from verf.monitors.light import pairs_fit_known_geometry
    from verf.poses import invert, make_pose, project

    rng = np.random.default_rng(3)
    intr = Intrinsics(fx=400.0, fy=400.0, cx=252.0, cy=189.0, width=504, height=378)
    K = intr.K
    X = np.c_[rng.uniform(-1.5, 1.5, (60, 2)), rng.uniform(2.0, 6.0, 60)]  # in the estimate's camera frame
    R, t = np.eye(3), np.array([-0.2, 0.0, 0.0])  # test_from_est: the test camera 0.2 to the right
    pts = project(K, np.eye(4), X)[0]
    p_test = project(K, invert(make_pose(R, t)), X)[0]  # world = the estimate's frame; (R, t) = test_from_est
    F = fundamental_from_essential(essential_from_pose(R, t / np.linalg.norm(t)), K, K)
    assert pairs_fit_known_geometry(F, R, t, K, pts, p_test, 1.0).all()

    bad = p_test.copy()
    bad[:10, 1] += 5.0  # 5 px off the (horizontal) epipolar lines
    bad[10:20] = pts[10:20] - (p_test[10:20] - pts[10:20])  # on the line, but moved the other way
    keep = pairs_fit_known_geometry(F, R, t, K, pts, bad, 1.0)
    assert not keep[:20].any()
    assert keep[20:].all()
