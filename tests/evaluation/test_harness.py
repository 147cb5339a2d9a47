"""The harness end to end on the tiny scene, in seconds."""

import json

import pytest

from verf.errors import InvalidInputError
from verf.evaluation import EvaluateConfig, SceneSource, evaluate
from verf.evaluation.protocol import generate_tests
from verf.evaluation.runner import MonitorSet, run_tests


@pytest.fixture(scope="module")
def tiny(tiny_scene):
    return SceneSource(tiny_scene)


def test_end_to_end_run_folder(tiny, tmp_path):
    out = tmp_path / "run"
    res = evaluate(tiny, EvaluateConfig(n_tests=6, seed=3, workers=1), out, command="test", progress=False)
    for f in ("report.md", "results.json", "results_translation.csv", "results_rotation.csv",
              "figures/confidence_translation.png", "figures/confidence_rotation.png"):
        assert (out / f).is_file(), f
    data = json.loads((out / "results.json").read_text())
    assert data["machine"]["cores"] >= 1 and data["command"] == "test"
    s = data["variants"]["translation"]["summary"]
    for m in ("disparity", "verf-pnp", "verf-light"):
        assert s[m]["tp"] + s[m]["tn"] + s[m]["fp"] + s[m]["fn"] == 6
        assert 0.0 <= s[m]["accuracy"] <= 1.0
        assert s[m]["latency"]["flow"]["median_ms"] > 0
    report = (out / "report.md").read_text()
    assert res["variants"]["translation"]["table_markdown"] in report
    assert not list(tmp_path.glob(".run.partial-*"))


def test_parallel_equals_serial(tiny):
    tests = generate_tests(tiny.views, tiny.epsilon, 4, seed=5)
    ms = MonitorSet(methods=("verf-light",))
    serial = run_tests(tiny, tests, ms, seed=5, workers=1, progress=False)
    parallel = run_tests(tiny, tests * 1, ms, seed=5, workers=2, progress=False)
    # len(tests) < 4 runs in-process; 4 uses the pool.
    assert [r.methods["verf-light"].confidence for r in serial] == pytest.approx(
        [r.methods["verf-light"].confidence for r in parallel])


def test_results_are_typed_and_rows_keep_their_columns(tiny, tmp_path):
    import csv
    import math

    from verf.evaluation.runner import MethodResult, TestResult

    tests = generate_tests(tiny.views, tiny.epsilon, 3, seed=2)
    ms = MonitorSet(methods=("disparity", "verf-pnp", "verf-light", "verf-light-true-e", "verf-fused"))
    results = run_tests(tiny, tests, ms, seed=2, workers=1, progress=False)
    assert [r.test for r in results] == [0, 1, 2]
    r = results[0]
    assert isinstance(r, TestResult) and list(r.methods) == list(ms.methods)
    assert all(isinstance(m, MethodResult) for m in r.methods.values())
    row = r.to_row()
    assert list(row)[:8] == ["test", "view", "regime", "position_error", "error_over_epsilon", "rotation_error_deg",
                             "label", "altitude"]
    assert "verf-pnp.corrected_error" in row and "verf-light-true-e.t_total" in row and "verf-fused.confidence" in row
    js = r.to_jsonable()
    assert set(js) == set(row) and all(not (isinstance(v, float) and not math.isfinite(v)) for v in js.values())
    back = TestResult.from_row(js, list(ms.methods))
    for m in ms.methods:
        a, b = back.methods[m], r.methods[m]
        assert (a.confidence, a.accepted, a.verified, a.reason, a.n, a.n1, a.n2) == \
            (b.confidence, b.accepted, b.verified, b.reason, b.n, b.n1, b.n2)
    # the CSV of a run has exactly these columns
    out = tmp_path / "run"
    evaluate(tiny, EvaluateConfig(n_tests=3, seed=2, workers=1, variants=("translation",), monitors=ms), out,
             progress=False)
    with open(out / "results_translation.csv") as f:
        assert next(csv.reader(f)) == list(row)
    data = json.loads((out / "results.json").read_text())
    assert data["variants"]["translation"]["methods"] == list(ms.methods)
    assert set(data["variants"]["translation"]["rows"][0]) == set(row)


def test_true_e_study_is_built_per_test_and_needs_the_truth(tiny):
    from verf.evaluation.runner import PerTestMonitor, TrueEssentialStudy
    from verf.monitors import VerfLight

    monitors = MonitorSet(methods=("verf-light", "verf-light-true-e")).build()
    study = monitors.frame["verf-light-true-e"]
    assert isinstance(study, PerTestMonitor) and isinstance(study, TrueEssentialStudy)
    assert not isinstance(monitors.frame["verf-light"], PerTestMonitor)
    test = generate_tests(tiny.views, tiny.epsilon, 1, seed=4)[0]
    m = study.for_test(test)
    assert isinstance(m, VerfLight) and m.flow is monitors.frame["verf-light"].flow  # one flow backend, shared
    image = tiny.sensor_image(test.view, __import__("numpy").random.default_rng(0))
    with pytest.raises(InvalidInputError, match="true pose"):
        monitors.verdicts(image, test.world_from_est, tiny.intrinsics_of(test.view), test.epsilon, tiny.map)
    v = monitors.verdicts(image, test.world_from_est, tiny.intrinsics_of(test.view), test.epsilon, tiny.map, test=test)
    assert list(v) == ["verf-light", "verf-light-true-e"]


def test_bad_monitor_sets_are_refused_before_any_worker_starts(tiny):
    tests = generate_tests(tiny.views, tiny.epsilon, 8, seed=1)
    with pytest.raises(InvalidInputError, match="verf-fused"):
        run_tests(tiny, tests, MonitorSet(methods=("verf-fused",)), seed=0, workers=2, progress=False)
    with pytest.raises(InvalidInputError, match="executor"):
        run_tests(tiny, tests, MonitorSet(), seed=0, executor="dask", progress=False)  # type: ignore[arg-type]


def test_existing_folder_is_refused_and_failure_leaves_nothing(tiny, tmp_path, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(InvalidInputError, match="not empty"):
        evaluate(tiny, EvaluateConfig(n_tests=2, workers=1), out, progress=False)
    assert (out / "keep.txt").read_text() == "mine"

    import verf.evaluation as ev

    def boom(*a, **k):
        raise RuntimeError("monitor crashed")

    monkeypatch.setattr(ev, "run_tests", boom)
    with pytest.raises(RuntimeError):
        evaluate(tiny, EvaluateConfig(n_tests=2, workers=1), tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()
    assert not list(tmp_path.glob(".new.partial-*"))
