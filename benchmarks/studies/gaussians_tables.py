"""Collect the splat-map evaluation runs into benchmarks/results/gaussians/ (read by benchmarks/summarise.py).

Copies ``runs/gs-room/results.json`` and ``runs/gs-terrain/results.json`` (made by
``verf evaluate runs/gs-SCENE --scene SCENE --map gaussians ...``) as
``benchmarks/results/gaussians/SCENE_splat_results.json``, adding the load average when collected
and the per-test monitor summary of :func:`benchmarks.gaussians_diagnose.monitor_view`.

    .venv/bin/python benchmarks/studies/gaussians_tables.py [--runs runs/gs-room runs/gs-terrain]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmarks.studies.gaussians_diagnose import monitor_view  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "gaussians"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", default=["runs/gs-room", "runs/gs-terrain"])
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for r in a.runs:
        run = ROOT / r
        d = json.loads((run / "results.json").read_text())
        scene = d["source"]["name"]
        d["collected_by"] = " ".join([Path(sys.executable).name] + sys.argv)
        d["load_when_collected"] = os.getloadavg()
        d["per_test_monitor_summary"] = monitor_view(run)
        from verf.evaluation.provenance import EVALUATION, write_results
        write_results(OUT / f"{scene}_splat_results.json", d, EVALUATION + ("benchmarks/studies/gaussians_diagnose.py",),
                      script=__file__, indent=1, inputs=[d.pop("provenance", None)])
        for variant, v in d["variants"].items():
            print(f"{scene} {variant} ({d['source'].get('map')}):\n{v['table_text']}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
