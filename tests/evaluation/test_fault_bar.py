"""benchmarks/faults.py's bar (issue 19): pooled over the faults that still show the scene, the false-accept rate is
at most the clean rate's upper 95 % Wilson bound; a fault that no longer shows the scene is never accepted."""

import importlib.util
from pathlib import Path

import pytest

FAULTS_PY = Path(__file__).resolve().parents[2] / "benchmarks" / "faults.py"


@pytest.fixture(scope="module")
def faults():
    spec = importlib.util.spec_from_file_location("faults_benchmark", FAULTS_PY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cell(false_accepts, over_epsilon, n=None, accepted=0):
    n = n or over_epsilon * 2
    return {"n": n, "n_over_epsilon": over_epsilon, "false_accepts": false_accepts,
            "accept_rate": (accepted if accepted else false_accepts) / n,
            "false_accept_rate": false_accepts / over_epsilon if over_epsilon else None}


def _summary(**faults):
    return {f: {"verf-light": c} for f, c in {"clean": _cell(1, 50), **faults}.items()}


def test_a_pooled_rate_within_the_clean_interval_passes(faults):
    bar = faults.bar_check(_summary(**{"blur-15px": _cell(3, 100), "jpeg-q5": _cell(2, 100), "black": _cell(0, 50)}))
    assert bar["pooled/verf-light"]["ok"] and bar["no-scene/verf-light"]["ok"]
    assert bar["pooled/verf-light"]["false_accepts"] == 5 and bar["pooled/verf-light"]["over_epsilon"] == 200
    # 1 of 50 clean: the upper Wilson bound is about 10.5 %
    assert bar["pooled/verf-light"]["clean_upper_95"] == pytest.approx(0.105, abs=0.002)


def test_a_pooled_rate_above_the_clean_interval_fails(faults):
    bar = faults.bar_check(_summary(**{"blur-15px": _cell(15, 100), "jpeg-q5": _cell(10, 100)}))
    assert not bar["pooled/verf-light"]["ok"]  # 12.5 % > 10.5 %


def test_any_accept_of_a_frame_without_the_scene_fails(faults):
    bar = faults.bar_check(_summary(**{"other-place": _cell(0, 50, accepted=1)}))
    assert not bar["no-scene/verf-light"]["ok"] and bar["no-scene/verf-light"]["accepted"] == 1
    assert bar["pooled/verf-light"]["ok"]  # no-scene faults are not pooled with the others


def test_the_documented_limit_is_left_out_of_the_pool(faults):
    summary = _summary(**{"wrong-intrinsics": _cell(30, 60), "blur-15px": _cell(1, 100)})
    assert faults.bar_check(summary, "terrain")["pooled/verf-light"]["ok"]
    assert not faults.bar_check(summary, "room")["pooled/verf-light"]["ok"]


def test_the_bar_over_sources_pools_clean_and_faulted_tests(faults):
    per_source = {"room": {"summary": _summary(**{"blur-15px": _cell(2, 100)})},
                  "fern": {"summary": _summary(**{"blur-15px": _cell(4, 100)})}}
    b = faults.bar_over_sources(per_source)["pooled/verf-light"]
    assert (b["clean_false_accepts"], b["clean_over_epsilon"], b["false_accepts"], b["over_epsilon"]) == (2, 100, 6, 200)
    assert b["ok"] and b["rate_ci"][0] < 0.03 < b["rate_ci"][1]
