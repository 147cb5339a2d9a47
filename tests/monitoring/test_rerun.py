"""`verf monitor --rerun` and `verf check --rerun`: the recordings, read back with Rerun's own reader
(rerun.chunk.RrdReader), hold the frames, confidences, alert state and poses of the run."""

import json
import sys
from collections import defaultdict

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
rc = pytest.importorskip("rerun.chunk")

from verf.cli import main  # noqa: E402
from verf.errors import BackendUnavailableError  # noqa: E402


def read_recording(path) -> dict:
    """{entity path: {"frame": [...], "Archetype:component": [...]}} of an .rrd, rows in frame order (static rows
    have frame None)."""
    rows: dict = defaultdict(list)
    for chunk in rc.RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]
        frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else [None] * batch.num_rows
        cols = {n: batch.column(n).to_pylist() for n in names}
        for k, f in enumerate(frames):
            rows[chunk.entity_path].append((f, {n: cols[n][k] for n in names if cols[n][k] is not None}))
    out = {}
    for entity, rs in rows.items():
        rs.sort(key=lambda r: -1 if r[0] is None else r[0])
        table: dict = defaultdict(list)
        for f, comps in rs:
            table["frame"].append(f)
            table["components"].append(comps)
        out[entity] = table
    return out


def column(table: dict, component: str) -> tuple[list, list]:
    """(frames, values) of the rows of an entity that hold ``component`` (a Clear row holds none)."""
    pairs = [(f, c[component]) for f, c in zip(table["frame"], table["components"]) if component in c]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def pose(table: dict) -> dict:
    """{frame: world_from_cam 4x4} from an entity's Transform3D rows (Rerun's mat3x3 is column-major)."""
    frames, t = column(table, "Transform3D:translation")
    _, m = column(table, "Transform3D:mat3x3")
    out = {}
    for f, tt, mm in zip(frames, t, m):
        T = np.eye(4)
        T[:3, :3] = np.asarray(mm[0], float).reshape(3, 3).T
        T[:3, 3] = tt[0]
        out[f] = T
    return out


def test_monitor_writes_a_recording_that_reads_back(tmp_path, monkeypatch):
    """`verf monitor runs/room-drift --scene room-drift --rerun runs/room-drift/run.rrd`, on the tiny scene's drift
    run standing in for the room's (12 frames, two worker processes) so that it takes seconds."""
    from verf.monitoring import drift

    real = drift.make_drift_run
    made = {}

    def tiny_instead(name, seed=0, n_frames=None, **kw):
        assert name == "room-drift"
        made["run"] = real("tiny-drift", seed=seed, n_frames=n_frames)
        return made["run"]

    monkeypatch.setattr(drift, "make_drift_run", tiny_instead)
    out = tmp_path / "runs" / "room-drift"
    rrd = out / "run.rrd"
    rc_ = main(["monitor", str(out), "--scene", "room-drift", "--frames", "12", "--workers", "2", "--rerun", str(rrd)])
    assert rc_ in (0, 2)
    assert rrd.is_file() and not list(tmp_path.glob("runs/.*partial*"))  # written inside OUT, moved with it
    run = made["run"]
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert len(records) == 12
    rec = read_recording(rrd)

    for m in ("verf-light", "verf-pnp"):  # confidence over time: the run log's, frame for frame
        frames, vals = column(rec[f"/confidence/{m}"], "Scalars:scalars")
        assert frames == list(range(12))
        assert [v[0] for v in vals] == pytest.approx([r["verdicts"][m]["confidence"] for r in records], rel=1e-12)
    for state in ("alert", "blind"):
        frames, vals = column(rec[f"/state/{state}"], "Scalars:scalars")
        assert frames == list(range(12)) and [v[0] for v in vals] == [float(r[state]) for r in records]
    decision = {"accept": 1.0, "reject": 0.0, "cannot-verify": -1.0}
    assert [v[0] for v in column(rec["/state/decision"], "Scalars:scalars")[1]] == [decision[r["decision"]]
                                                                                   for r in records]
    frames, vals = column(rec["/error/true_over_epsilon"], "Scalars:scalars")
    assert [v[0] for v in vals] == pytest.approx([r["true_error_over_epsilon"] for r in records])
    frames, texts = column(rec["/verdict"], "TextLog:text")
    assert frames == list(range(12)) and all(t[0].startswith(f"frame {f}:") for f, t in zip(frames, texts))

    # per frame: the photo, the render and the consistent matches on both
    assert column(rec["/camera/photo"], "EncodedImage:blob")[0] == list(range(12))
    rendered = set(column(rec["/camera/render"], "EncodedImage:blob")[0])
    on_render = dict(zip(*column(rec["/camera/render/matches"], "Points2D:positions")))
    on_photo = dict(zip(*column(rec["/camera/photo/matches"], "Points2D:positions")))
    accepted = [r["index"] for r in records if r["decision"] == "accept"]
    assert accepted
    for i in accepted:  # a verified frame had a render and enough consistent matches to decide on
        assert i in rendered and len(on_render[i]) == len(on_photo[i]) >= 10
    a, b = run.events["dropout"]
    assert all(i not in on_photo for i in range(a, b))  # blank frames: the sensor gate stops before tracking

    # in 3D: the estimate and the truth equal the run's, the corrected pose is VERF-PnP's, the map is a cloud
    est, gt = pose(rec["/world/estimate"]), pose(rec["/world/truth"])
    assert sorted(est) == list(range(12)) and sorted(gt) == list(range(12))
    for i in range(12):
        np.testing.assert_allclose(est[i], run.world_from_est[i], atol=1e-5)
        np.testing.assert_allclose(gt[i], run.world_from_gt[i], atol=1e-5)
    corrected = pose(rec["/world/corrected"])
    assert set(accepted) & set(corrected)
    for i, T in corrected.items():  # near the estimate: PnP moved it by about the estimated offset
        assert np.linalg.norm(T[:3, 3] - run.world_from_est[i][:3, 3]) < 5 * run.epsilon
    _, pin = column(rec["/world/estimate/cam"], "Pinhole:resolution")
    assert len(pin) == 12 and pin[0][0] == [run.intrinsics.width, run.intrinsics.height]
    assert column(rec["/world/estimate/cam"], "Pinhole:camera_xyz")[1][0] == [[3, 2, 5]]  # RDF: Right, Down, Forward
    frames, cloud = column(rec["/world/map"], "Points3D:positions")
    assert frames == [None] and 1000 < len(cloud[0]) <= 200_000
    assert "/run/summary" in rec and "/world/path/estimate" in rec and "/world/path/truth" in rec
    timelines = {c.entity_path: set(c.timeline_names) for c in rc.RrdReader(rrd).stream().to_chunks()}
    assert {"frame", "time"} <= timelines["/confidence/verf-light"]  # seconds since the first frame, too


def test_check_writes_a_recording(tmp_path, capsys):
    """`verf check --rerun`: one frame, its verdicts (the --json output's confidences), matches and poses."""
    main(["scene-export", "tiny", str(tmp_path / "ex"), "--n-images", "1"])
    ex = tmp_path / "ex"
    capsys.readouterr()
    args = ["check", str(ex / "sensor_0.png"), str(ex / "pose_near_0.json"), str(ex / "intrinsics.json"), "0.05",
            str(ex / "map.npz"), "--json", "--rerun", str(tmp_path / "check.rrd")]
    assert main(args) in (0, 2)
    verdicts = json.loads(capsys.readouterr().out)
    rec = read_recording(tmp_path / "check.rrd")
    for v in verdicts:
        frames, vals = column(rec[f"/confidence/{v['method']}"], "Scalars:scalars")
        assert frames == [0] and vals[0][0] == pytest.approx(v["confidence"], rel=1e-12)
    assert column(rec["/camera/photo"], "EncodedImage:blob")[0] == [0]
    assert column(rec["/camera/render"], "EncodedImage:blob")[0] == [0]
    assert len(column(rec["/camera/photo/matches"], "Points2D:positions")[1][0]) >= 10
    T = json.loads((ex / "pose_near_0.json").read_text())["world_from_cam"]
    np.testing.assert_allclose(pose(rec["/world/estimate"])[0], T, atol=1e-5)
    pnp = next(v for v in verdicts if v["method"] == "verf-pnp")
    if pnp["corrected_world_from_cam"] is not None:
        np.testing.assert_allclose(pose(rec["/world/corrected"])[0], pnp["corrected_world_from_cam"], atol=1e-5)
    assert 0 < len(column(rec["/world/map"], "Points3D:positions")[1][0]) <= 200_000


def test_without_rerun_sdk_a_typed_error(tmp_path, monkeypatch, capsys):
    from verf.monitoring.rerun_log import require_rerun

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    with pytest.raises(BackendUnavailableError, match="pip install rerun-sdk"):
        require_rerun()
    rc_ = main(["monitor", str(tmp_path / "out"), "--scene", "room-drift", "--rerun", str(tmp_path / "r.rrd")])
    assert rc_ == 1 and "rerun-sdk" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_capture_leaves_the_verdicts_as_they_are():
    """The taps on the monitors change nothing: the same records as the checker alone, and the view's matches are
    the observation's."""
    from verf.monitoring import MonitoringConfig
    from verf.monitoring.frames import FrameChecker
    from verf.monitoring.rerun_log import ViewCapture
    from verf.scenes import build_scene

    scene = build_scene("tiny")
    T_true = scene.views[0]
    image = scene.sensor_image(T_true, np.random.default_rng(0))
    T = T_true.copy()
    T[:3, 3] += 0.3 * scene.epsilon
    plain = FrameChecker(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig())
    tapped = FrameChecker(scene.map, scene.intrinsics, scene.epsilon, MonitoringConfig())
    (verdicts, fused, gate), view = ViewCapture(tapped).check(image, T)
    v0, f0, g0 = plain.check(image, T)
    assert set(verdicts) == set(v0) and gate == g0 and (fused is None) == (f0 is None)
    for m in v0:
        assert verdicts[m]["confidence"] == pytest.approx(v0[m]["confidence"], abs=1e-6)
        assert verdicts[m]["accepted"] == v0[m]["accepted"]
    assert view.photo.dtype == np.uint8 and view.render.shape == view.photo.shape
    assert len(view.points) == len(view.points_sensor) >= 10
    assert view.corrected_world_from_cam is not None and view.corrected_world_from_cam.shape == (4, 4)


def test_map_cloud_of_gaussians_subsampled_and_none_without_depth():
    from verf.camera import Intrinsics
    from verf.maps.gaussians import GaussianMap, GaussianSplats
    from verf.monitoring.rerun_log import MAX_MAP_POINTS, map_cloud

    n = MAX_MAP_POINTS + 1000
    rng = np.random.default_rng(0)
    splats = GaussianSplats(means=rng.normal(size=(n, 3)), quats=np.tile([1.0, 0, 0, 0], (n, 1)),
                            scales=np.full((n, 3), 0.01), opacities=np.full(n, 0.5), sh=np.zeros((n, 1, 3)))
    K = Intrinsics(fx=50.0, fy=50.0, cx=16.0, cy=12.0, width=32, height=24)
    pts, col, how = map_cloud(GaussianMap(splats), K, [np.eye(4)])
    assert pts.shape == (MAX_MAP_POINTS, 3) and col.shape == (MAX_MAP_POINTS, 3) and col.dtype == np.uint8
    assert np.isin(pts[:100], splats.means).all() and "Gaussians" in how

    class RenderOnly:
        def render(self, intrinsics, world_from_cam):
            return np.zeros((intrinsics.height, intrinsics.width, 3), np.float32)

    assert map_cloud(RenderOnly(), K, [np.eye(4)]) is None
