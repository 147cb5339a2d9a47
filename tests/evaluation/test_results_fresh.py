"""Results files know the code they were measured on: ``benchmarks/summarise.py --check`` passes on the repository,
and fails when a source file a results file depends on changes (shown on a small fake repository, never the real
tree)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from verf.evaluation.provenance import (
    EVALUATION, REPO, check_results, provenance, relative_paths, source_files, source_hash, write_results,
)

SUMMARISE = REPO / "benchmarks" / "summarise.py"


def _check(results: Path, root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SUMMARISE), "--check", "--results", str(results), "--root", str(root)],
                          capture_output=True, text=True, timeout=120)


def test_results_in_the_repository_are_current():
    """What CI runs: every results file outside archive/ has provenance and its sources are unchanged since."""
    r = subprocess.run([sys.executable, str(SUMMARISE), "--check"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.fixture
def fake_repo(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    (root / "verf" / "monitors" / "__pycache__").mkdir(parents=True)
    (root / "verf" / "flow").mkdir(parents=True)
    (root / "verf" / "monitors" / "light.py").write_text("CUTOFF = 0.5\n")
    (root / "verf" / "monitors" / "__pycache__" / "light.cpython-311.pyc").write_bytes(b"\0compiled")
    (root / "verf" / "flow" / "dis.py").write_text("PRESET = 'medium'\n")
    (root / "benchmarks" / "results" / "archive").mkdir(parents=True)
    (root / "benchmarks" / "bench.py").write_text("print('bench')\n")
    return root


def test_check_fails_when_a_depended_on_source_changes(fake_repo: Path):
    results = fake_repo / "benchmarks" / "results"
    write_results(results / "light.json", {"command": f"python {fake_repo}/benchmarks/bench.py --out {results}/x",
                                           "accuracy": 0.9},
                  ["verf/monitors"], script=fake_repo / "benchmarks" / "bench.py", root=fake_repo)
    write_results(results / "flow.json", {"epe": 0.1}, ["verf/flow"], root=fake_repo)
    (results / "archive" / "old.json").write_text(json.dumps({"accuracy": 0.1}))  # archived: not checked
    written = json.loads((results / "light.json").read_text())
    assert written["provenance"]["depends_on"] == ["verf/monitors", "benchmarks/bench.py"]
    assert str(fake_repo) not in (results / "light.json").read_text()  # repo-relative paths only
    assert written["command"] == "python benchmarks/bench.py --out benchmarks/results/x"
    assert check_results(results, fake_repo) == []
    r = _check(results, fake_repo)
    assert r.returncode == 0, r.stdout + r.stderr

    (fake_repo / "verf" / "monitors" / "light.py").write_text("CUTOFF = 0.6\n")  # the code changes
    problems = check_results(results, fake_repo)
    assert [(p.path, p.kind) for p in problems] == [("benchmarks/results/light.json", "stale")]
    assert "verf/monitors/light.py" in problems[0].detail
    r = _check(results, fake_repo)
    assert r.returncode == 1
    assert "light.json: stale" in r.stdout and "flow.json" not in r.stdout

    (fake_repo / "verf" / "monitors" / "light.py").write_text("CUTOFF = 0.5\n")  # back: current again
    assert check_results(results, fake_repo) == []
    (fake_repo / "benchmarks" / "bench.py").write_text("print('changed')\n")  # the benchmark script is a source too
    assert [p.kind for p in check_results(results, fake_repo)] == ["stale"]


def test_check_fails_on_a_file_without_provenance_or_with_an_absolute_path(fake_repo: Path):
    results = fake_repo / "benchmarks" / "results"
    (results / "bare.json").write_text(json.dumps({"accuracy": 0.9}))
    good = write_results(results / "good.json", {"a": 1}, ["verf/flow"], root=fake_repo)
    (results / "absolute.json").write_text(json.dumps({**good, "map": f"{fake_repo}/runs/map.pt"}))
    kinds = {(p.path.split("/")[-1], p.kind) for p in check_results(results, fake_repo)}
    assert kinds == {("bare.json", "no provenance"), ("absolute.json", "absolute path")}
    assert _check(results, fake_repo).returncode == 1


def test_collected_file_is_stale_when_its_input_runs_are(fake_repo: Path):
    results = fake_repo / "benchmarks" / "results"
    run_prov = provenance(["verf/monitors"], root=fake_repo)
    write_results(results / "table.json", {"rows": []}, ["verf/flow"], root=fake_repo, inputs=[run_prov])
    assert check_results(results, fake_repo) == []
    (fake_repo / "verf" / "monitors" / "light.py").write_text("CUTOFF = 0.7\n")
    assert [p.kind for p in check_results(results, fake_repo)] == ["stale"]
    write_results(results / "table.json", {"rows": []}, ["verf/flow"], root=fake_repo, inputs=[None])
    assert [p.kind for p in check_results(results, fake_repo)] == ["no provenance"]


def test_hash_is_over_contents_not_mtimes_and_ignores_compiled_files(fake_repo: Path, tmp_path: Path):
    h = source_hash(["verf"], fake_repo)
    assert "verf/monitors/__pycache__/light.cpython-311.pyc" not in source_files(["verf"], fake_repo)
    (fake_repo / "verf" / "monitors" / "__pycache__" / "light.cpython-311.pyc").write_bytes(b"\0other")
    p = fake_repo / "verf" / "flow" / "dis.py"
    p.write_text(p.read_text())  # same contents, new mtime
    assert source_hash(["verf"], fake_repo) == h
    copy = tmp_path / "clone"
    subprocess.run(["cp", "-r", str(fake_repo), str(copy)], check=True)  # another checkout, same code
    assert source_hash(["verf"], copy) == h
    assert source_hash(["verf/flow/*.py"], fake_repo) == source_hash(["verf/flow"], fake_repo)


def test_git_checkout_ignores_ignored_files(fake_repo: Path):
    """In a git checkout, what git ignores (a local build, a cache) is not part of the sources."""
    subprocess.run(["git", "init", "-q", str(fake_repo)], check=True)
    (fake_repo / ".gitignore").write_text("*.so\n")
    subprocess.run(["git", "-C", str(fake_repo), "add", "."], check=True)
    subprocess.run(["git", "-C", str(fake_repo), "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "x"],
                   check=True)
    prov = provenance(["verf"], root=fake_repo)
    assert prov["commit"] and prov["dirty"] is False and prov["sources_dirty"] is False
    (fake_repo / "verf" / "flow" / "_kernel.so").write_bytes(b"built here")
    assert provenance(["verf"], root=fake_repo)["source_sha256"] == prov["source_sha256"]
    (fake_repo / "verf" / "flow" / "dis.py").write_text("PRESET = 'fast'\n")
    now = provenance(["verf"], root=fake_repo)
    assert now["sources_dirty"] is True and now["source_sha256"] != prov["source_sha256"]


def test_evaluation_dependencies_exist():
    """Every path the evaluation's provenance names is in the repository (a renamed folder would hash nothing)."""
    for dep in EVALUATION:
        assert source_files([dep]), dep


def test_relative_paths_leave_outside_paths_alone(tmp_path: Path):
    root = tmp_path / "repo"
    obj = {"a": f"{root}/runs/x", "b": [Path(root / "maps" / "m.pt")], "c": "/data/llff/fern", f"{root}/k": 1}
    assert relative_paths(obj, root) == {"a": "runs/x", "b": ["maps/m.pt"], "c": "/data/llff/fern", "k": 1}


def test_verf_evaluate_records_its_code_and_repo_relative_paths(tiny_scene, tmp_path):
    from verf.evaluation import EvaluateConfig, MonitorSet, SceneSource, evaluate
    from verf.evaluation.provenance import check_file

    out = tmp_path / "run"
    config = EvaluateConfig(n_tests=2, seed=0, workers=1, variants=("translation",),
                            monitors=MonitorSet(methods=("verf-light",)))
    evaluate(SceneSource(tiny_scene), config, out, command=f"verf evaluate {REPO}/runs/x --scene tiny", progress=False)
    data = json.loads((out / "results.json").read_text())
    deps = data["provenance"]["depends_on"]  # the modules the run imported, and the data beside them
    assert {"verf/monitors/light.py", "verf/monitors/reliability.py", "verf/maps/mesh.py", "verf/flow/classical.py",
            "verf/monitors/fused_calibration.json", "verf/evaluation/runner.py"} <= set(deps)
    assert not any(d.startswith("tests/") or d.endswith(("__pycache__", ".pyc")) for d in deps)
    assert data["provenance"]["source_sha256"] == source_hash(deps)
    assert data["command"] == "verf evaluate runs/x --scene tiny"  # inside the repository: relative
    assert check_file(out / "results.json") == []
