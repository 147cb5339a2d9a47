"""Run folders the command line creates or replaces (verf.folders): --overwrite and `verf demo` replace only an
earlier verf run, never the working folder or the user's own files."""

import json
from pathlib import Path

import pytest

from verf.cli import main
from verf.errors import InvalidInputError
from verf.folders import check_run_folder, is_verf_run


def _run_folder(path, results="results.json"):
    path.mkdir(parents=True)
    (path / "report.md").write_text("# a run\n")
    (path / results).write_text(json.dumps({"command": "verf demo", "provenance": {"commit": "0" * 40}}))
    return path


def test_new_empty_and_earlier_run_folders_are_accepted(tmp_path):
    assert check_run_folder(tmp_path / "new", replace=True) == tmp_path / "new"
    (tmp_path / "empty").mkdir()
    check_run_folder(tmp_path / "empty", replace=True)
    for results in ("results.json", "summary.json"):
        run = _run_folder(tmp_path / f"run-{results}", results)
        assert is_verf_run(run)
        check_run_folder(run, replace=True)


def test_a_folder_of_other_files_is_never_replaced(tmp_path):
    own = tmp_path / "mine"
    own.mkdir()
    (own / "precious.txt").write_text("keep")
    (own / "report.md").write_text("a report of mine, without verf's results beside it")
    with pytest.raises(InvalidInputError, match="not a verf run"):
        check_run_folder(own, replace=True)
    with pytest.raises(InvalidInputError, match="exists and is not empty: give another folder, or pass --overwrite"):
        check_run_folder(own, replace=False)
    for lookalike in ("{}", '{"command": "mine"}', "[1, 2]", "not json", "[" * 100_000):  # only the names of a run
        (own / "precious.txt").unlink(missing_ok=True)
        (own / "results.json").write_text(lookalike)
        assert not is_verf_run(own)
        with pytest.raises(InvalidInputError, match="not a verf run .its results.json holds no command and "
                                                    "provenance, so verf did not write it"):
            check_run_folder(own, replace=True)
    assert (own / "report.md").read_text().startswith("a report of mine")


def test_the_working_folder_and_its_parents_are_never_replaced(tmp_path, monkeypatch):
    run = _run_folder(tmp_path / "run")
    (run / "inner").mkdir()
    monkeypatch.chdir(run / "inner")
    for target in (".", "..", str(run)):
        with pytest.raises(InvalidInputError, match="working folder"):
            check_run_folder(target, replace=True)


def test_a_file_in_the_way_is_refused(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        check_run_folder(f, replace=False)
    with pytest.raises(InvalidInputError, match="lies under .*afile, which is a file"):
        check_run_folder(f / "sub" / "run", replace=False)


def test_demo_and_evaluate_refuse_before_any_work(tmp_path, capsys):
    own = tmp_path / "mine"
    own.mkdir()
    (own / "precious.txt").write_text("keep")
    assert main(["demo", "--out", str(own), "--n-tests", "1"]) == 1
    assert "not a verf run" in capsys.readouterr().err and (own / "precious.txt").read_text() == "keep"
    assert main(["evaluate", str(own), "--scene", "tiny", "--n-tests", "2", "--overwrite"]) == 1
    assert (own / "precious.txt").is_file()
    assert main(["monitor", str(own), "--scene", "room-drift", "--overwrite"]) == 1
    assert "not a verf run" in capsys.readouterr().err and (own / "precious.txt").is_file()


def test_usage_errors_exit_1_not_2(capsys):
    assert main(["check"]) == 1  # 2 means "not accepted"
    assert main(["evaluate", "out", "--n-tests", "many"]) == 1


@pytest.mark.parametrize("extra, match", [
    (["--minutes", "0"], "--minutes must be a positive"),
    (["--minutes", "nan"], "--minutes must be a positive"),
    (["--minutes", "-1"], "--minutes must be a positive"),
    (["--steps", "0"], "--steps must be at least 1"),
])
def test_map_fit_refuses_a_budget_that_never_ends_or_never_starts(tmp_path, capsys, extra, match):
    assert main(["map-fit", str(tmp_path / "no-such-dataset"), str(tmp_path / "m.pt"), *extra]) == 1
    assert match in capsys.readouterr().err


def test_map_fit_refuses_an_output_it_cannot_write_before_fitting(tmp_path, capsys):
    (tmp_path / "adir").mkdir()
    assert main(["map-fit", str(tmp_path / "no-such-dataset"), str(tmp_path / "adir")]) == 1
    assert "is a folder" in capsys.readouterr().err


def test_an_output_file_under_a_file_is_refused(tmp_path):
    from verf.folders import check_output_file

    (tmp_path / "afile").write_text("x")
    with pytest.raises(InvalidInputError, match="lies under .*afile, which is a file"):
        check_output_file(tmp_path / "afile" / "map.ply")
    assert check_output_file(tmp_path / "new" / "map.ply") == tmp_path / "new" / "map.ply"


def test_an_earlier_run_with_the_users_own_files_in_it_is_not_replaced(tmp_path):
    """--overwrite deletes only what runs write: a note of the user's, or a run's own input, in the folder stops it."""
    run = _run_folder(tmp_path / "run", "summary.json")
    for name in ("frames.jsonl", "frames.csv", "timeline.png", "results_translation.csv"):
        (run / name).write_text("verf wrote this")
    (run / "figures").mkdir()
    check_run_folder(run, replace=True)  # only what runs write: replaced
    (run / "notes.txt").write_text("mine")
    with pytest.raises(InvalidInputError, match=r"also holds notes.txt, which no run writes"):
        check_run_folder(run, replace=True)
    (run / "notes.txt").unlink()
    (run / "imgs").mkdir()
    with pytest.raises(InvalidInputError, match=r"imgs is an input of this run and lies in its run folder"):
        check_run_folder(run, replace=True, inputs=(run / "imgs", None))
    with pytest.raises(InvalidInputError, match="is an input of this run"):  # named like a run's file, still an input
        check_run_folder(run, replace=True, inputs=(run / "frames.csv",))


def test_monitor_refuses_before_any_work(tmp_path, capsys):
    """--overwrite of a folder holding the run's own inputs, a --rerun path that is not a recording, options the
    chosen source or mode does not read, a real-time budget that is not positive: each one line, nothing written."""
    run = _run_folder(tmp_path / "m1", "summary.json")
    (run / "est.txt").write_text("0 0 0 0 0 0 0 1\n")
    (tmp_path / "gt.txt").write_text("0 0 0 0 0 0 0 1\n")
    base = ["--images", str(tmp_path), "--intrinsics", "400,400,250,190,504,378", "--map", "builtin:tiny",
            "--epsilon", "0.05"]
    cases = [
        (["monitor", str(run), *base, "--trajectory", str(run / "est.txt"), "--overwrite"], "is an input of this run"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--rerun",
          str(tmp_path / "gt.txt")], "is an input of this command"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--rerun",
          str(tmp_path / "r.txt")], "a Rerun recording ends in .rrd"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--seed", "3"],
         "--seed 3 is only read with --scene"),
        (["monitor", str(tmp_path / "r"), "--scene", "room-drift", "--epsilon", "9", "--map", "x.pt"],
         "drop --map, --epsilon"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--realtime",
          "--budget-ms", "-5"], "--budget-ms must be a positive number of milliseconds, got -5"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--realtime",
          "--workers", "2"], "--workers 2 is only read in a replay that is not --realtime"),
        (["monitor", str(tmp_path / "r"), *base, "--trajectory", str(tmp_path / "gt.txt"), "--pose-topic", "/p"],
         "--pose-topic /p is only read with --bag"),
        (["monitor", str(tmp_path / "r"), "--bag", str(tmp_path / "run.mcap"), "--map", "builtin:tiny", "--epsilon",
          "0.05", "--trajectory", str(tmp_path / "gt.txt")], f"--trajectory {tmp_path / 'gt.txt'} is only read with --images or --dataset"),
        (["monitor", str(tmp_path / "r"), "--scene", "room-drift", "--images", str(tmp_path)],
         "give exactly one of --scene"),
        (["evaluate", str(tmp_path / "r"), "--scene", "tiny", "--epsilon", "0.1"],
         "--epsilon 0.1 is only read with --dataset"),
        (["evaluate", str(tmp_path / "r"), "--dataset", str(tmp_path), "--map", "m.pt", "--scene", "terrain"],
         "--scene terrain is only read without --dataset, which is evaluated in place of a built-in scene"),
    ]
    for argv, said in cases:
        assert main(argv) == 1
        assert said in capsys.readouterr().err
    assert (run / "est.txt").is_file() and (tmp_path / "gt.txt").read_text().startswith("0 0")
    assert not (tmp_path / "r").exists()
    assert main(["check", "a.png", "p.json", "1,1,1,1,8,8", "0.05", "builtin:tiny", "--rerun", str(tmp_path)]) == 1
    assert "is a folder: give the recording's file" in capsys.readouterr().err


def test_map_fit_never_replaces_a_map_without_being_told(tmp_path, capsys):
    """An existing OUT needs --resume or --overwrite; the closing map-check's folder (OUT without its ending) must not
    be a file; --device must be one this torch has; each refused before the dataset is read."""
    (tmp_path / "m.pt").write_bytes(b"a finished fit")
    (tmp_path / "clash").write_text("mine")
    cases = [
        (["m.pt"], "m.pt exists: pass --resume to continue its fit, or --overwrite"),
        (["m.pt", "--resume", "--overwrite"], "give one"),
        (["n.pt", "--resume"], "there is no map at"),
        (["clash.pt"], "clash (the closing map-check's folder) is a file"),
        (["n.pt", "--device", "banana"], "is not a torch device"),
        (["n.pt", "--device", "cuda:0"] if not __import__("torch").cuda.is_available() else ["n.pt", "--device", "xla"],
         "--device"),
    ]
    for (name, *extra), said in cases:
        assert main(["map-fit", str(tmp_path / "no-such-dataset"), str(tmp_path / name), *extra]) == 1
        assert said in capsys.readouterr().err
    assert (tmp_path / "m.pt").read_bytes() == b"a finished fit" and (tmp_path / "clash").read_text() == "mine"


def test_scene_export_writes_only_into_a_new_empty_or_earlier_export_folder(tmp_path, capsys):
    out = tmp_path / "ex"
    assert main(["scene-export", "tiny", str(out), "--n-images", "2"]) == 0
    assert main(["scene-export", "tiny", str(out), "--format", "colmap", "--frames", "3"]) == 1
    assert "holds an earlier export: pass --overwrite" in capsys.readouterr().err
    assert main(["scene-export", "tiny", str(out), "--format", "colmap", "--frames", "3", "--overwrite"]) == 0
    assert (out / "sparse").is_dir() and not list(out.glob("sensor_*.png"))  # replaced, not mixed
    (out / "notes.txt").write_text("mine")
    for argv, said in ((["--overwrite"], "not empty and not an earlier export (notes.txt)"),
                       (["--n-images", "0"], "--n-images must be 1 to 100, got 0"),
                       (["--n-images", "-2"], "--n-images must be 1 to 100, got -2"),
                       (["--n-images", "100000"], "--n-images must be 1 to 100"),
                       (["--format", "colmap", "--frames", "100000"], "the tiny scene has"),
                       (["--frames", "3"], "--frames is for --format tum-rgbd or colmap")):
        assert main(["scene-export", "tiny", str(out), *argv]) == 1
        assert said in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "mine"
    assert main(["scene-export", "tiny", str(out / "notes.txt" / "x")]) == 1
    assert "which is a file" in capsys.readouterr().err
    assert main(["scene-export", "tiny", str(out / "notes.txt")]) == 1
    assert "is a file: give the folder" in capsys.readouterr().err


def test_recordings_and_report_folders_never_take_the_users_files(tmp_path, capsys):
    """--rerun replaces only a Rerun recording (not a link, not an input, not another file named .rrd); --overwrite
    keeps the user's files in figures/ and recordings it did not make; map-check's report folder must hold only its
    own two files; scene-export replaces only a folder its export.json marks."""
    from verf.folders import check_recording_path

    (tmp_path / "map.npz").write_bytes(b"PK a map")
    (tmp_path / "link.rrd").symlink_to(tmp_path / "map.npz")
    (tmp_path / "x.rrd").write_bytes(b"not a recording")
    (tmp_path / "old.rrd").write_bytes(b"RRF2 a recording")
    for path, inputs, said in ((tmp_path / "link.rrd", (), "is a link"),
                               (tmp_path / "x.rrd", (), "is not a Rerun recording"),
                               (tmp_path / "old.rrd", (tmp_path / "old.rrd",), "is an input of this command")):
        with pytest.raises(InvalidInputError, match=said):
            check_recording_path(path, inputs=inputs)
    assert check_recording_path(tmp_path / "old.rrd") == tmp_path / "old.rrd"
    run = _run_folder(tmp_path / "run", "summary.json")
    (run / "figures").mkdir()
    (run / "figures" / "confidence_translation.png").write_bytes(b"png")
    check_run_folder(run, replace=True)
    (run / "figures" / "paper_fig.png").write_bytes(b"mine")
    with pytest.raises(InvalidInputError, match="figures/paper_fig.png"):
        check_run_folder(run, replace=True)
    (run / "figures" / "paper_fig.png").unlink()
    (run / "flight.rrd").write_bytes(b"RRF2")
    with pytest.raises(InvalidInputError, match="flight.rrd"):
        check_run_folder(run, replace=True)
    check_run_folder(run, replace=True, own=(run / "flight.rrd",))  # the recording this command writes there
    report = tmp_path / "fern"
    report.mkdir()
    (report / "poses_bounds.npy").write_bytes(b"a dataset")
    (tmp_path / "fern.pt").write_bytes(b"a map")
    assert main(["map-check", str(tmp_path / "fern.pt"), str(tmp_path / "fern")]) == 1
    assert "holds poses_bounds.npy, which map-check did not write" in capsys.readouterr().err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "map.npz").write_bytes(b"my map")
    (mine / "intrinsics.json").write_text("{}")
    assert main(["scene-export", "tiny", str(mine), "--overwrite"]) == 1
    assert "no export.json of verf scene-export" in capsys.readouterr().err
    assert (mine / "map.npz").read_bytes() == b"my map"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, a folder that refuses new files")
def test_a_place_that_refuses_new_files_is_refused_before_any_work(tmp_path, capsys):
    """A run folder, a report folder, a map or a recording in /proc (read-only to everyone): one line each, before
    the work, and no probe left behind where the command may write."""
    for argv, what in ((["demo", "--out", "/proc/verf-run"], "run folder /proc/verf-run"),
                       (["map-fit", str(tmp_path / "no-such-dataset"), "/proc/m.pt"], "/proc/m.pt"),
                       (["check", "a.png", "p.json", "1,1,1,1,8,8", "0.05", "builtin:tiny", "--rerun",
                         "/proc/x/c.rrd"], "--rerun /proc/x/c.rrd")):
        assert main(argv) == 1
        assert f"{what} cannot be made: /proc refuses new files" in capsys.readouterr().err
    check_run_folder(tmp_path / "a" / "b", replace=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # the probe made in tmp_path was removed


def test_a_name_the_system_refuses_is_one_line(tmp_path, capsys):
    long = "x" * 300
    for argv in (["monitor", str(tmp_path / long), "--scene", "room-drift"], ["scene-export", "tiny", long],
                 ["check", f"{long}.png", "p.json", "1,1,1,1,8,8", "0.05", "builtin:tiny"]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert err.startswith("verf: error: File name too long (") and err.count("\n") == 1 and len(err) < 250


def test_counts_a_run_cannot_take_are_refused_before_the_scene_is_built(tmp_path, capsys, monkeypatch):
    import verf.scenes

    def built(*args, **kwargs):
        raise AssertionError("the scene was built before the counts were checked")

    monkeypatch.setattr(verf.scenes, "build_scene", built)
    run = str(tmp_path / "run")
    for argv, said in ((["evaluate", run, "--n-tests", "1000000000"], "--n-tests must be 1 to 100,000"),
                       (["demo", "--out", run, "--n-tests", "0"], "--n-tests must be 1 to 100,000"),
                       (["evaluate", run, "--n-tests", "4", "--workers", "-1"], "--workers must be 0 (every core)"),
                       (["demo", "--out", run, "--workers", "-1"], "--workers must be 0"),
                       (["monitor", run, "--scene", "room-drift", "--frames", "0"], "needs at least 12 frames, got 0"),
                       (["monitor", run, "--scene", "room-drift", "--frames", "100000"], "at most 1000 frames")):
        assert main(argv) == 1
        assert said in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
