"""The paper's altitude experiment: every view of the terrain ascent with a fixed position
error (15 m, epsilon 40 m); confidence of each method against altitude."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from verf.evaluation.machine import machine_info
from verf.evaluation.protocol import TestCase
from verf.evaluation.report import COLOURS, PRETTY, markdown_table, methods_in, run_folder, write_csv, write_json
from verf.evaluation.runner import MonitorSet, TestResult, run_tests
from verf.evaluation.sources import SceneSource
from verf.poses import make_pose


def fixed_error_tests(views: np.ndarray, epsilon: float, error: float, seed: int) -> list[TestCase]:
    rng = np.random.default_rng(seed)
    tests = []
    for i, T in enumerate(views):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        tests.append(TestCase(i, i, "fixed", T, make_pose(T[:3, :3], T[:3, 3] + error * d), float(error), 0.0, float(epsilon)))
    return tests


def plot_altitude(rows: list[TestResult], path: Path, error: float, epsilon: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alt = np.array([r.altitude for r in rows]) / 1000.0
    order = np.argsort(alt)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for m in methods_in(rows):
        conf = np.array([r.methods[m].confidence for r in rows])
        ax.plot(alt[order], conf[order], "-o", ms=2.5, lw=1, color=COLOURS.get(m, "k"), label=PRETTY.get(m, m))
    ax.axhline(0.5, color="k", ls=":", lw=0.8, label="0.5 cut-off")
    ax.set_xlabel("altitude above ground (km)")
    ax.set_ylabel("confidence that error < epsilon")
    ax.set_title(f"Fixed {error:g} m position error, epsilon {epsilon:g} m: the correct answer is 'accept'", fontsize=9)
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def altitude_experiment(out: str | Path, error_m: float = 15.0, seed: int = 0, workers: int = 0, command: str = "",
                        overwrite: bool = False, progress: bool = True) -> dict:
    from verf.scenes import build_scene

    scene = build_scene("terrain")
    source = SceneSource(scene)
    tests = fixed_error_tests(scene.views, scene.epsilon, error_m, seed)
    with run_folder(out, overwrite=overwrite) as tmp:
        rows = run_tests(source, tests, MonitorSet(), seed, workers, progress, desc="altitude")
        write_csv([r.to_row() for r in rows], tmp / "results.csv")
        plot_altitude(rows, tmp / "altitude.png", error_m, scene.epsilon)
        alt = np.array([r.altitude for r in rows])
        bands = [(0, 1000), (1000, 4000), (4000, 9000)]
        summary = {}
        for m in methods_in(rows):
            acc = np.array([r.methods[m].accepted for r in rows])
            summary[m] = {f"{lo / 1000:g}-{hi / 1000:g} km": float(acc[(alt >= lo) & (alt < hi)].mean()) for lo, hi in bands}
            summary[m]["all"] = float(acc.mean())
        from verf.evaluation.provenance import EVALUATION, stamp

        write_json(stamp({"command": command, "machine": machine_info(), "error_m": error_m, "epsilon": scene.epsilon,
                          "accept_rate_by_altitude": summary, "rows": [r.to_jsonable() for r in rows]}, EVALUATION),
                   tmp / "results.json")
        lines = ["# Altitude experiment (terrain scene)", "", f"Command: `{command}`", "",
                 f"Every one of the {len(rows)} ascent views, estimate displaced {error_m:g} m in a random direction, "
                 f"epsilon {scene.epsilon:g} m: every estimate is correct, so the right answer is always 'accept'.", ""]
        lines += markdown_table(["method", *summary[next(iter(summary))]],
                                [[PRETTY.get(m, m), *(f"{100 * v:.0f} %" for v in s.values())] for m, s in summary.items()])
        lines += ["", "Fraction of estimates accepted per altitude band.", "", "![altitude](altitude.png)", ""]
        (tmp / "report.md").write_text("\n".join(lines))
    return summary
