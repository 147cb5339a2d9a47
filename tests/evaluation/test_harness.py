"""The harness end to end on the tiny scene, in seconds."""

import json

import pytest

from verf.errors import InvalidInputError
from verf.evaluation import EvaluateConfig, SceneSource, evaluate
from verf.evaluation.protocol import generate_tests
from verf.evaluation.runner import MonitorSet, run_tests


@pytest.fixture(scope="module")
def tiny():
    from verf.scenes import build_scene

    return SceneSource(build_scene("tiny"))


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
    assert [r["verf-light.confidence"] for r in serial] == pytest.approx([r["verf-light.confidence"] for r in parallel])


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
