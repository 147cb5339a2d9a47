"""The command line as a user runs it: one check from files, text and JSON, and clear errors."""

import json

import pytest

from verf.cli import main


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    assert main(["scene-export", "tiny", str(out), "--n-images", "1"]) == 0
    return out


def test_check_text_and_json(exported, capsys):
    d = exported
    rc = main(["check", str(d / "sensor_0.png"), str(d / "pose_true_0.json"), str(d / "intrinsics.json"), "0.05",
               str(d / "map.npz"), "--method", "verf-pnp"])
    out = capsys.readouterr().out
    assert "verf-pnp" in out and "confidence" in out
    assert rc in (0, 2)
    rc = main(["check", str(d / "sensor_0.png"), str(d / "pose_far_0.json"), str(d / "intrinsics.json"), "0.05",
               str(d / "map.npz"), "--json"])
    verdicts = json.loads(capsys.readouterr().out)
    # the default decision: verf-fused-safe, after the two verdicts it fuses
    assert [v["method"] for v in verdicts] == ["verf-light", "verf-pnp", "verf-fused-safe"]
    for v in verdicts:
        assert 0.0 <= v["confidence"] <= 1.0 and "times" in v
    assert not verdicts[-1]["accepted"] and rc == 2  # a 3-epsilon error is not accepted
    rc = main(["check", str(d / "sensor_0.png"), str(d / "pose_far_0.json"), str(d / "intrinsics.json"), "0.05",
               str(d / "map.npz"), "--json", "--method", "all"])
    verdicts = json.loads(capsys.readouterr().out)
    assert {v["method"] for v in verdicts} == {"verf-light", "verf-pnp", "disparity"}
    assert rc == 2  # a 3-epsilon error is not accepted by every monitor


def test_check_takes_monitor_configs_and_a_flow_backend_subcommand(exported, capsys):
    d = exported
    rc = main(["check", str(d / "sensor_0.png"), str(d / "pose_near_0.json"), str(d / "intrinsics.json"), "0.05",
               str(d / "map.npz"), "--method", "verf-fused", "--light.cutoff", "0.4", "--json",
               "light.flow.backend:farneback", "--light.flow.backend.winsize", "15"])
    verdicts = json.loads(capsys.readouterr().out)
    assert [v["method"] for v in verdicts] == ["verf-light", "verf-pnp", "verf-fused"] and rc in (0, 2)


def test_true_pose_is_accepted_by_verf(exported, capsys):
    d = exported
    rc = main(["check", str(d / "sensor_0.png"), str(d / "pose_near_0.json"), str(d / "intrinsics.json"), "0.05",
               str(d / "map.npz"), "--method", "verf-light", "--json"])
    v = json.loads(capsys.readouterr().out)[0]
    assert v["accepted"] and rc == 0


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: ["missing.png", d / "pose_true_0.json", d / "intrinsics.json", "0.05", d / "map.npz"], "image file not found"),
        (lambda d: [d / "sensor_0.png", d / "pose_true_0.json", d / "intrinsics.json", "0", d / "map.npz"], "epsilon"),
        (lambda d: [d / "sensor_0.png", d / "pose_true_0.json", d / "intrinsics.json", "0.05", d / "nope.npz"], "map file not found"),
        (lambda d: [d / "sensor_0.png", d / "pose_true_0.json", "1,2,3", "0.05", d / "map.npz"], "fx,fy,cx,cy"),
        (lambda d: [d / "sensor_0.png", d / "corrupt.npz", d / "intrinsics.json", "0.05", d / "corrupt.npz"], "pose"),
        (lambda d: [d / "sensor_0.png", d / "pose_true_0.json", d / "intrinsics.json", "0.05", d / "corrupt.npz"], "corrupt"),
    ],
)
def test_errors_are_one_clear_line(exported, capsys, mutate, message):
    (exported / "corrupt.npz").write_bytes(b"PK\x03\x04 definitely not a zip")
    rc = main(["check", *map(str, mutate(exported))])
    err = capsys.readouterr().err
    assert rc == 1
    assert message in err and "Traceback" not in err


def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    return " ".join(capsys.readouterr().out.split())  # tyro wraps long lines


def test_help_explains_every_option(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    out = _help(capsys, "evaluate")
    for opt in ("--scene", "--dataset", "--map", "--sensor-views", "--n-tests", "--seed", "--variants", "--methods",
                "--workers", "--executor", "--ray-address", "--light.sigma-px", "--light.cutoff",
                "--light.essential.threshold-px", "--light.rotation-from", "--pnp.stereo.pnp.threshold-px", "--pnp.validate-correction",
                "--disparity.cutoff", "--light.flow.forward-backward-px", "light.flow.backend:raft",
                "pnp.flow.backend:farneback", "disparity.flow.backend:dis"):
        assert opt in out, opt
    assert "verf scene export" not in out and "verf map fit" not in out
    raft = _help(capsys, "evaluate", "out", "light.flow.backend:raft")
    for opt in ("--light.flow.backend.weights-path", "--light.flow.backend.variant", "--light.flow.backend.iterations",
                "--light.flow.backend.device"):
        assert opt in raft, opt


def test_map_fit_help_lists_every_fit_parameter_with_its_docstring(capsys, monkeypatch):
    import dataclasses

    from verf.maps.mpi_fit import MPIFitConfig

    monkeypatch.setenv("COLUMNS", "200")
    out = _help(capsys, "map-fit")
    for f in dataclasses.fields(MPIFitConfig):
        assert "--" + f.name.replace("_", "-") in out, f.name
    assert "Number of fronto-parallel planes" in out and "--held-out" in out and "--resume" in out


def test_evaluate_options_reach_the_config(monkeypatch, tmp_path):
    import verf.evaluation as ev
    from verf.flow import FarnebackConfig, RaftConfig

    seen = {}

    def fake_run(source, config, out, **kw):
        seen["config"] = config
        return {"variants": {}}

    monkeypatch.setattr(ev, "evaluate", fake_run)
    monkeypatch.setattr("verf.flow.raft.RaftConfig.setup", lambda self: FarnebackConfig().setup())  # no weights here
    rc = main(["evaluate", str(tmp_path / "run"), "--scene", "tiny", "--n-tests", "3", "--methods", "verf-light",
               "verf-pnp", "--light.sigma-px", "0.7", "--pnp.stereo.pnp.threshold-px", "3", "--executor", "ray",
               "--ray-address", "auto", "light.flow.backend:raft", "--light.flow.backend.variant", "small",
               "--light.flow.backend.iterations", "4", "pnp.flow.backend:farneback", "--pnp.flow.backend.levels", "3"])
    assert rc == 0
    c = seen["config"]
    assert c.n_tests == 3 and c.executor == "ray" and c.ray_address == "auto"
    assert c.monitors.methods == ("verf-light", "verf-pnp") and c.monitors.light.sigma_px == 0.7
    assert c.monitors.pnp.stereo.pnp.threshold_px == 3.0
    assert c.monitors.light.flow.backend == RaftConfig(variant="small", iterations=4)
    assert c.monitors.pnp.flow.backend == FarnebackConfig(levels=3)


def test_map_fit_bad_budget_is_one_clear_line(tmp_path, capsys):
    rc = main(["map-fit", str(tmp_path), str(tmp_path / "m.pt"), "--minutes", "None"])
    err = capsys.readouterr().err
    assert rc == 1 and "budget" in err and "Traceback" not in err


def test_demo_prints_the_table_of_its_report(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--n-tests", "4", "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    report = (out / "report.md").read_text()
    from verf.evaluation.report import table_text
    import json

    for variant in ("translation", "rotation"):
        summary = json.loads((out / "results.json").read_text())["variants"][variant]["summary"]
        assert table_text(summary) in printed and table_text(summary) in report
        assert (out / "figures" / f"confidence_{variant}.png").is_file()
    assert "verf evaluate runs/room --scene room --n-tests 1000" in printed


@pytest.mark.parametrize(
    "args, message",
    [
        (["--dataset", "/nonexistent/scene", "--map", "/nonexistent/map.pt"], "does not exist"),
        (["--dataset", "/nonexistent/scene"], "--map"),
        (["--scene", "atlantis"], "unknown scene"),
    ],
)
def test_evaluate_bad_paths_fail_clearly_and_leave_no_folder(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    rc = main(["evaluate", str(out), "--n-tests", "2", *args])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.iterdir())


def _distort(image, K, dist):
    """The photo a lens with OpenCV distortion ``dist`` would take of the pinhole ``image`` (K shared): each distorted
    pixel samples the pinhole image where cv2.undistortPoints puts it."""
    import cv2
    import numpy as np

    u, v = np.meshgrid(np.arange(K.width, dtype=np.float32), np.arange(K.height, dtype=np.float32))
    at = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K.K, dist, P=K.K)
    at = at.reshape(K.height, K.width, 2)
    return cv2.remap(image, at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_check_undistorts_the_photo_with_the_intrinsics_files_distortion(exported, tmp_path, capsys):
    """An intrinsics.json with OpenCV k1 k2 p1 p2 k3 (as a TUM folder's carries): the photo is undistorted before the
    check, so a distorted photo at the near pose gets the clean photo's verdicts; ignoring the distortion, the
    render and the photo disagree radially and nothing verifies."""
    import numpy as np

    from verf.cli import read_camera
    from verf.io import read_image, write_image

    d = exported
    K, none = read_camera(str(d / "intrinsics.json"))
    assert not np.any(none) and not np.any(read_camera("400,400,250.3,190.1,504,378")[1])
    dist = np.array([-0.25, 0.08, 0.001, -0.001, 0.0])
    write_image(tmp_path / "distorted.png", _distort(read_image(d / "sensor_0.png"), K, dist))
    (tmp_path / "K.json").write_text(json.dumps({**K.to_dict(), **dict(zip(("k1", "k2", "p1", "p2", "k3"), dist))}))
    np.testing.assert_array_equal(read_camera(str(tmp_path / "K.json"))[1], dist)

    def verdicts(photo, intrinsics):
        rc = main(["check", str(photo), str(d / "pose_near_0.json"), str(intrinsics), "0.05", str(d / "map.npz"),
                   "--json"])
        return rc, json.loads(capsys.readouterr().out)

    rc_clean, clean = verdicts(d / "sensor_0.png", d / "intrinsics.json")
    rc, got = verdicts(tmp_path / "distorted.png", tmp_path / "K.json")
    assert rc == rc_clean == 0 and all(v["accepted"] for v in got)
    for a, b in zip(got, clean):
        assert a["method"] == b["method"] and abs(a["confidence"] - b["confidence"]) < 0.05
    (tmp_path / "bad.json").write_text(json.dumps({**K.to_dict(), "k1": "strong"}))
    assert main(["check", str(tmp_path / "distorted.png"), str(d / "pose_near_0.json"), str(tmp_path / "bad.json"),
                 "0.05", str(d / "map.npz")]) == 1
    assert "bad.json: distortion k1 must be a finite number" in capsys.readouterr().err


def test_map_check_with_its_two_arguments_swapped_says_so(exported, capsys):
    d = exported
    assert main(["map-check", str(d), str(d / "map.npz")]) == 1
    assert f"the map comes first, `verf map-check {d / 'map.npz'} {d}`" in capsys.readouterr().err


def test_check_refuses_a_map_folder_and_camera_models_it_does_not_read(exported, tmp_path, capsys):
    from verf.io import read_intrinsics

    d = exported
    K = read_intrinsics(str(d / "intrinsics.json")).to_dict()
    args = [str(d / "sensor_0.png"), str(d / "pose_near_0.json")]
    assert main(["check", *args, str(d / "intrinsics.json"), "0.05", str(d)]) == 1
    assert "is a folder: give the map file" in capsys.readouterr().err
    for extra in ({"k4": 0.01}, {"D": [0.1, 0.0, 0.0, 0.0, 0.0]}, {"distortion": [0.1]}, {"distortion_coeffs": [0.1]},
                  {"K1": 0.1}, {"camera_model": "OPENCV_FISHEYE", "k1": 0.1}, {"distortion_model": "equidistant"}):
        (tmp_path / "K.json").write_text(json.dumps({**K, **extra}))
        assert main(["check", *args, str(tmp_path / "K.json"), "0.05", str(d / "map.npz")]) == 1
        key = next(k for k in extra if k != "k1")
        assert f"{key}" in (err := capsys.readouterr().err) and "not read; verf takes a pinhole" in err
    (tmp_path / "K.json").write_text(json.dumps({**K, "distortion_model": "plumb_bob", "k1": 0.0}))
    assert main(["check", *args, str(tmp_path / "K.json"), "0.05", str(d / "map.npz")]) == 0  # OpenCV's own model
    assert main(["check", str(d), args[1], str(d / "intrinsics.json"), "0.05", str(d / "map.npz")]) == 1
    assert "IMAGE" in capsys.readouterr().err


def test_map_check_report_folder_that_is_a_file_is_refused_before_the_work(exported, tmp_path, capsys):
    (tmp_path / "r").write_text("mine")
    assert main(["map-check", str(exported / "map.npz"), str(exported), "--out", str(tmp_path / "r")]) == 1
    assert "map-check's report folder) is a file" in capsys.readouterr().err


def test_check_exit_code_tells_a_reject_from_cannot_verify(exported, tmp_path, capsys):
    """0 accepted, 2 rejected (3 epsilon off), 3 cannot verify (a blank photo: the sensor gate refuses it)."""
    import numpy as np

    from verf.io import write_image

    d = exported
    rest = [str(d / "intrinsics.json"), "0.05", str(d / "map.npz"), "--json"]
    assert main(["check", str(d / "sensor_0.png"), str(d / "pose_near_0.json"), *rest]) == 0
    assert main(["check", str(d / "sensor_0.png"), str(d / "pose_far_0.json"), *rest]) == 2
    capsys.readouterr()
    from verf.io import read_image

    write_image(tmp_path / "blank.png", np.full_like(read_image(d / "sensor_0.png"), 0.5))
    assert main(["check", str(tmp_path / "blank.png"), str(d / "pose_near_0.json"), *rest]) == 3
    verdicts = json.loads(capsys.readouterr().out)
    assert not any(v["verified"] for v in verdicts)


def test_a_dataset_path_that_is_another_file_is_named_as_such(exported, tmp_path, capsys):
    d = exported
    (tmp_path / "notes.txt").write_text("not a dataset")
    for argv in (["map-fit", str(d / "sensor_0.png"), str(tmp_path / "m.pt")],
                 ["map-check", str(d / "map.npz"), str(tmp_path / "notes.txt")],
                 ["evaluate", str(tmp_path / "run"), "--dataset", str(d / "sensor_0.png"), "--map", str(d / "map.npz")]):
        assert main(argv) == 1
        assert "is a file: give the dataset's folder" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_reader_that_stops_early_gets_no_traceback(exported):
    """`verf check ... --json | head`: the reader closes the pipe; verf ends with 1, without a BrokenPipeError."""
    import subprocess
    import sys

    d = exported
    cmd = [sys.executable, "-c", "import sys; from verf.cli import main; sys.exit(main(sys.argv[1:]))", "check",
           str(d / "sensor_0.png"), str(d / "pose_near_0.json"), str(d / "intrinsics.json"), "0.05", str(d / "map.npz"),
           "--method", "verf-pnp"]  # a short text verdict: it stays in the buffer until the flush
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader goes away before verf has printed its verdicts
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err


def test_map_check_exit_code_says_whether_the_map_supports_verification(tmp_path, capsys):
    """0 where the map's checks pass its reliability gate at the views, 3 (cannot verify) where none do: a script
    can stop after `verf map-fit` or `verf map-check` instead of monitoring against a map that cannot judge."""
    run = tmp_path / "tiny-tum"
    assert main(["scene-export", "tiny", str(run), "--format", "tum-rgbd"]) == 0
    assert main(["map-check", str(run / "map.npz"), str(run), "--out", str(tmp_path / "own")]) == 0
    own = json.loads((tmp_path / "own" / "map_check.json").read_text())
    assert own["supports_verification"] and own["reach_epsilon"] == 2.0
    capsys.readouterr()
    assert main(["map-check", "builtin:terrain", str(run), "--out", str(tmp_path / "other")]) == 3  # another scene
    other = json.loads((tmp_path / "other" / "map_check.json").read_text())
    assert not other["supports_verification"] and other["reach_epsilon"] is None
    assert "does not support verification" in capsys.readouterr().out


def test_check_names_a_photo_that_is_not_the_cameras_size_in_the_commands_terms(exported, tmp_path, capsys):
    import cv2

    d = exported
    photo = cv2.imread(str(d / "sensor_0.png"))
    h, w = photo.shape[:2]
    for size, said in (((w // 2, h // 2), "fx and fy times 0.5, cx and cy to (c + 0.5) x 0.5 - 0.5"),
                       ((w // 2, h), "at the photo's size\n")):  # another aspect ratio: no scale to suggest
        assert cv2.imwrite(str(tmp_path / "small.png"), cv2.resize(photo, size))
        assert main(["check", str(tmp_path / "small.png"), str(d / "pose_true_0.json"), str(d / "intrinsics.json"),
                     "0.05", str(d / "map.npz")]) == 1
        err = capsys.readouterr().err
        assert f"is {size[0]}x{size[1]} but INTRINSICS" in err and f"are for {w}x{h}" in err and said in err
        assert "Intrinsics.scaled" not in err  # the library's advice, not the command's


def test_a_camera_with_skew_and_a_map_check_without_a_finite_epsilon_are_refused(exported, tmp_path, capsys):
    d = exported
    K = json.loads((d / "intrinsics.json").read_text())
    args = [str(d / "sensor_0.png"), str(d / "pose_true_0.json"), str(tmp_path / "K.json"), "0.05", str(d / "map.npz")]
    (tmp_path / "K.json").write_text(json.dumps({**K, "skew": 50.0}))
    assert main(["check", *args]) == 1
    assert "skew 50.0: verf's pinhole has no skew" in capsys.readouterr().err
    (tmp_path / "K.json").write_text(json.dumps({**K, "skew": 0}))
    assert main(["check", *args]) == 0  # no skew, said so: the pinhole it is
    for eps in ("nan", "inf", "0"):
        assert main(["map-check", str(d / "map.npz"), str(d), "--epsilon", eps]) == 1
        assert "epsilon must be a positive finite distance" in capsys.readouterr().err
