"""Mutation check: do the tests notice when the monitors, the geometry or the metrics are broken?

Each mutation is one exact source edit that plants a bug a person could plausibly make (an
inverted confidence, a flipped sign, epsilon off by 2x, ...). The package is exported into a
scratch folder (``git archive`` of a commit, by default HEAD; never the checkout itself), the
mutation is applied there, and the relevant test files run against the mutated copy: the
tests written for issue 8 ("new") and the ones that existed before ("existing"). A mutation is
*killed* when the tests fail. Tests that already fail on the unmutated copy are deselected
first, so that a pre-existing failure cannot count as a kill.

    .venv/bin/python benchmarks/mutation_check.py                 # all mutations, HEAD
    .venv/bin/python benchmarks/mutation_check.py --only light-confidence-inverted pnp-offset-sign
    .venv/bin/python benchmarks/mutation_check.py --suites new    # only the new tests

Writes benchmarks/results/mutation_check.json (with the command, the commit and the machine).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SUITES = {
    "monitors": {
        "new": ["tests/monitors/test_end_to_end_accuracy.py"],
        "existing": ["tests/monitors/test_monitors_geometry.py"],
    },
    "geometry": {
        "new": ["tests/geometry/test_geometry_properties.py"],
        "existing": ["tests/geometry/test_two_view.py"],
    },
    "metrics": {
        "new": ["tests/evaluation/test_metric_properties.py"],
        "existing": ["tests/evaluation/test_protocol_metrics.py"],
    },
}


@dataclass(frozen=True)
class Mutation:
    name: str
    suite: str
    path: str
    old: str
    new: str
    why: str


L, P, D = "verf/monitors/light.py", "verf/monitors/pnp.py", "verf/monitors/disparity.py"
S = "verf/monitors/stereo.py"
G, GP, M = "verf/geometry/epipolar.py", "verf/geometry/pnp.py", "verf/evaluation/metrics.py"

MUTATIONS = [
    # VERF-Light
    Mutation("light-confidence-inverted", "monitors", L, "q = float(np.mean(ndtr((v_test - v_gt) / sigma)))",
             "q = 1.0 - float(np.mean(ndtr((v_test - v_gt) / sigma)))", "q -> 1 - q"),
    Mutation("light-direction-sign", "monitors", L, "dir_world = obs.world_from_est[:3, :3] @ rel.centre2_in_cam1",
             "dir_world = -(obs.world_from_est[:3, :3] @ rel.centre2_in_cam1)", "direction to the truth flipped"),
    Mutation("light-test-image-2eps", "monitors", L, "T_est[:3, 3] + eps * dir_world)", "T_est[:3, 3] + 2.0 * eps * dir_world)",
             "test image rendered 2 epsilon away"),
    Mutation("light-sigma-x10", "monitors", L, "sigma_px: float = 0.5", "sigma_px: float = 5.0", "sigma 0.5 px -> 5 px"),
    Mutation("light-cutoff-0.05", "monitors", L, 'cutoff: float = 0.5\n    """Accept the estimate when confidence >= cutoff."""',
             'cutoff: float = 0.05\n    """Accept the estimate when confidence >= cutoff."""', "cut-off 0.5 -> 0.05"),
    Mutation("light-sampson-filter-disabled", "monitors", L,
             "keep = sampson_distance(F, pts, p_test) < threshold_px", "keep = np.ones(len(pts), bool)",
             "no Sampson filter on the test pairs"),
    Mutation("light-test-cheirality-disabled", "monitors", L,
             "keep &= cheirality_mask(test_from_est_R, test_from_est_t, normalise(pts, K), normalise(p_test, K))", "pass",
             "no cheirality filter on the test pairs"),
    Mutation("light-rotation-transposed", "monitors", L, "make_pose(T_est[:3, :3] @ R_rel.T,", "make_pose(T_est[:3, :3] @ R_rel,",
             "test image given the inverse of the implied rotation"),
    Mutation("light-map-depth-rotation-transposed", "monitors", L, "relative_pose_given_rotation(sol.R, obs.points,",
             "relative_pose_given_rotation(sol.R.T, obs.points,", "the map-depth pose's rotation inverted"),
    # VERF-PnP
    Mutation("pnp-confidence-inverted", "monitors", P, "float(ndtr((eps - d) / sigma))", "float(ndtr((d - eps) / sigma))",
             "P(|offset| < eps) -> P(|offset| > eps)"),
    Mutation("pnp-epsilon-x2", "monitors", P, "float(ndtr((eps - d) / sigma))", "float(ndtr((2.0 * eps - d) / sigma))",
             "offset compared to 2 epsilon"),
    Mutation("pnp-sigma-x10", "monitors", P, "sigma_rel: float = 0.1", "sigma_rel: float = 1.0", "sigma 0.1 eps -> 1 eps"),
    Mutation("pnp-cutoff-0.05", "monitors", P, "cutoff: float = 0.5", "cutoff: float = 0.05", "cut-off 0.5 -> 0.05"),
    Mutation("pnp-offset-sign", "monitors", P, "offset_est = -sol.R.T @ sol.t", "offset_est = sol.R.T @ sol.t",
             "offset (and direction) flipped; its length unchanged"),
    Mutation("pnp-offset-frame", "monitors", P, "offset_world = T_est[:3, :3] @ offset_est", "offset_world = offset_est",
             "offset reported in the camera frame as if it were the world's"),
    Mutation("pnp-stereo-partner-opposite", "monitors", S, "world_from_partner[:3, 3] += baseline * (T_est[:3, :3] @ direction)",
             "world_from_partner[:3, 3] -= baseline * (T_est[:3, :3] @ direction)",
             "stereo partner rendered opposite to where it is triangulated"),
    # Disparity Check
    Mutation("disparity-confidence-inverted", "monitors", D, "q = 2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px)))",
             "q = 1.0 - 2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px)))", "q -> 1 - q"),
    Mutation("disparity-sigma-x10", "monitors", D, "sigma_px: float = 4.0", "sigma_px: float = 40.0", "sigma 4 px -> 40 px"),
    # Geometry
    Mutation("cheirality-sign", "geometry", G, "return np.isfinite(l1) & np.isfinite(l2) & (l1 > 0) & (l2 > 0)",
             "return np.isfinite(l1) & np.isfinite(l2) & (l1 < 0) & (l2 < 0)", "behind both cameras counts as in front"),
    Mutation("centre-direction-sign", "geometry", G, "c = -self.R.T @ self.t", "c = self.R.T @ self.t",
             "camera 2's centre in camera 1 flipped"),
    Mutation("essential-rotation-transposed", "geometry", G, "return skew(np.asarray(t, dtype=np.float64).reshape(3)) @ R",
             "return skew(np.asarray(t, dtype=np.float64).reshape(3)) @ R.T", "E = [t]x R^T"),
    Mutation("epipolar-projection-sign", "geometry", G, "p2[:, 0] - a * d, p2[:, 1] - b * d",
             "p2[:, 0] + a * d, p2[:, 1] + b * d", "moves away from the line"),
    Mutation("sampson-one-sided", "geometry", G, "den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2",
             "den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2", "point-to-line distance in image 2 only"),
    Mutation("triangulation-sign", "geometry", G, "at = -(a @ t)", "at = (a @ t)", "one normal-equation term's sign"),
    Mutation("normalise-fx-for-y", "geometry", G, "y = (points[:, 1] - K[1, 2]) / K[1, 1]", "y = (points[:, 1] - K[1, 2]) / K[0, 0]",
             "fy ignored"),
    Mutation("points-at-infinity-transposed", "geometry", G, "x = normalise(p1, K1) @ R.T @ K2.T", "x = normalise(p1, K1) @ R @ K2.T",
             "R^T instead of R"),
    Mutation("pnp-solver-translation-sign", "geometry", GP, "R, t = np.asarray(pose.R), np.asarray(pose.t).reshape(3)",
             "R, t = np.asarray(pose.R), -np.asarray(pose.t).reshape(3)", "poselib's t negated"),
    # Metrics
    Mutation("auroc-inverted", "metrics", M, "ranks = rankdata(s)", "ranks = rankdata(-s)", "scores ranked backwards"),
    Mutation("auroc-ties-ordinal", "metrics", M, "ranks = rankdata(s)", "ranks = rankdata(s, method='ordinal')",
             "ties broken by order instead of counting half"),
    Mutation("ece-signed", "metrics", M, "abs(y[m].mean() - s[m].mean())", "(y[m].mean() - s[m].mean())",
             "signed gaps cancel"),
    Mutation("ece-nine-bins", "metrics", M, "bins = np.minimum((s * n_bins).astype(int), n_bins - 1)",
             "bins = np.minimum((s * (n_bins - 1)).astype(int), n_bins - 1)", "bin edges off"),
    Mutation("brier-absolute", "metrics", M, "np.mean((s - y) ** 2)", "np.mean(np.abs(s - y))", "mean absolute error"),
    Mutation("confusion-fp-fn-swapped", "metrics", M, "int(np.sum(~y & a)), int(np.sum(y & ~a))",
             "int(np.sum(y & ~a)), int(np.sum(~y & a))", "FP and FN swapped"),
    Mutation("accuracy-tp-fp", "metrics", M, "(self.tp + self.tn) / self.n", "(self.tp + self.fp) / self.n", "wrong sum"),
]


def export(ref: str, dest: Path) -> str:
    """A clean copy of the repository at ``ref`` in dest; returns the commit hash."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    commit = subprocess.run(["git", "rev-parse", ref], cwd=REPO, check=True, capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", commit], cwd=REPO, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return commit


def run_pytest(work: Path, files: list[str], deselect: list[str], timeout: float) -> dict:
    junit = work / ".mutation_junit.xml"
    shutil.rmtree(work / ".hypothesis", ignore_errors=True)
    junit.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "pytest", *files, "-x", "-q", "-p", "no:cacheprovider", "--hypothesis-seed=0",
           f"--junitxml={junit}"] + [a for d in deselect for a in ("--deselect", d)]
    env = dict(os.environ, PYTHONPATH=str(work), PYTHONDONTWRITEBYTECODE="1")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
        rc, tail = proc.returncode, (proc.stdout + proc.stderr)[-1500:]
    except subprocess.TimeoutExpired:
        rc, tail = -1, "timed out"
    failed = []
    if junit.exists():
        for case in ET.parse(junit).getroot().iter("testcase"):
            if case.find("failure") is not None or case.find("error") is not None:
                path = case.get("file") or case.get("classname", "").replace(".", "/") + ".py"
                failed.append(f"{path}::{case.get('name')}")
    return {"rc": rc, "failed": failed, "seconds": round(time.perf_counter() - t0, 1), "tail": tail}


def baseline_failures(work: Path, files: list[str], timeout: float) -> list[str]:
    """Tests that fail on the unmutated copy (run without -x, so all of them are found)."""
    junit = work / ".mutation_junit.xml"
    cmd = [sys.executable, "-m", "pytest", *files, "-q", "-p", "no:cacheprovider", "--hypothesis-seed=0", f"--junitxml={junit}"]
    env = dict(os.environ, PYTHONPATH=str(work), PYTHONDONTWRITEBYTECODE="1")
    subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
    out = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            out.append(f"{case.get('classname', '').replace('.', '/')}.py::{case.get('name')}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default="HEAD", help="commit to export and mutate (default HEAD)")
    ap.add_argument("--work", default="/tmp/mutation_work", help="scratch folder (deleted and re-created)")
    ap.add_argument("--only", nargs="*", help="run only these mutations (names)")
    ap.add_argument("--suites", nargs="*", default=["new", "existing"], choices=["new", "existing"])
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run")
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/mutation_check.json"))
    ap.add_argument("--update", action="store_true",
                    help="replace only the rows of the mutations run in an existing --out file (each row keeps its commit)")
    args = ap.parse_args()

    from verf.evaluation.machine import machine_info

    from verf.evaluation.provenance import ALL_CODE, TESTS, provenance, relative_paths

    work = Path(args.work)
    commit = export(args.ref, work)
    # the code under test is the clean export of the ref, hashed before any mutation or test run touches it
    prov = {**provenance(ALL_CODE + TESTS + ("benchmarks/mutation_check.py",), root=work),
            "commit": commit, "commit_short": commit[:10], "dirty": False, "sources_dirty": False}
    probe = subprocess.run([sys.executable, "-c", "import verf; print(verf.__file__)"], cwd=work,
                           env=dict(os.environ, PYTHONPATH=str(work)), capture_output=True, text=True, check=True)
    if not Path(probe.stdout.strip()).resolve().is_relative_to(work.resolve()):
        sys.exit(f"the mutated copy is not the package under test (imports {probe.stdout.strip()})")

    order = {"metrics": 0, "geometry": 1, "monitors": 2}  # the fast suites first
    mutations = sorted((m for m in MUTATIONS if not args.only or m.name in args.only), key=lambda m: order[m.suite])
    if args.only and len(mutations) != len(set(args.only)):
        sys.exit(f"unknown mutation names; known: {', '.join(m.name for m in MUTATIONS)}")
    deselect: dict = {}

    def deselected(suite: str, which: str) -> list[str]:
        """Run a suite's baseline once, the first time it is needed."""
        if (suite, which) not in deselect:
            deselect[(suite, which)] = baseline_failures(work, SUITES[suite][which], args.timeout)
            print(f"baseline {suite}/{which}: {len(deselect[(suite, which)])} failing test(s) deselected", flush=True)
        return deselect[(suite, which)]

    previous = json.loads(Path(args.out).read_text()) if args.update and Path(args.out).exists() else None
    if previous is not None:  # the rows kept from it are current only while its code is
        prov["inputs"] = [previous.get("provenance")]

    def write(results: list[dict], done: bool) -> dict:
        if previous is not None:  # earlier rows first, in their order; the rows run now replace theirs
            now = {r["name"] for r in results}
            known = {m.name for m in MUTATIONS}  # a mutation since removed from the list is dropped
            results = [r for r in previous["mutations"] if r["name"] not in now and r["name"] in known] + results
        applied = [r for r in results if r["status"] == "applied"]
        summary = {w: {"killed": sum(r[w]["killed"] for r in applied), "applied": len(applied)} for w in args.suites}
        if {"new", "existing"} <= set(args.suites):
            summary["either"] = {"killed": sum(r["new"]["killed"] or r["existing"]["killed"] for r in applied),
                                 "applied": len(applied)}
        out = {
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "commit": commit,
            "earlier_runs": ([] if previous is None else previous.get("earlier_runs", []) + [
                {k: previous[k] for k in ("command", "commit") if k in previous}]),
            "machine": machine_info(),
            "complete": done,
            "suites": SUITES,
            "deselected_baseline_failures": {**({} if previous is None else previous["deselected_baseline_failures"]),
                                             **{f"{s}/{w}": v for (s, w), v in deselect.items()}},
            "summary": summary,
            "mutations": results,
            "provenance": prov,
        }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(relative_paths(out), indent=2) + "\n")  # after every mutation: a stopped run keeps its rows
        return summary

    results: list[dict] = []
    for m in mutations:
        path = work / m.path
        original = path.read_text()
        count = original.count(m.old)
        row = {"name": m.name, "suite": m.suite, "file": m.path, "what": m.why, "old": m.old, "new": m.new,
               "commit": commit}
        if count != 1:
            row["status"] = f"not applied: the original text occurs {count} times in {m.path} at {commit[:10]}"
            results.append(row)
            print(f"{m.name}: {row['status']}", flush=True)
            continue
        for which in args.suites:
            deselected(m.suite, which)
        try:
            path.write_text(original.replace(m.old, m.new))
            for which in args.suites:
                r = run_pytest(work, SUITES[m.suite][which], deselect[(m.suite, which)], args.timeout)
                row[which] = {"killed": r["rc"] != 0, "rc": r["rc"], "first_failure": r["failed"][:1],
                              "seconds": r["seconds"]}
                if r["rc"] not in (0, 1):
                    row[which]["tail"] = r["tail"]
        finally:
            path.write_text(original)  # a scratch copy, but restore anyway: the next mutation starts clean
        row["status"] = "applied"
        results.append(row)
        write(results, done=False)
        print(f"{m.name}: " + ", ".join(f"{w} {'KILLED' if row[w]['killed'] else 'survived'} ({row[w]['seconds']} s)"
                                        for w in args.suites), flush=True)
    print(json.dumps(write(results, done=True)), f"-> {args.out}")


if __name__ == "__main__":
    main()
