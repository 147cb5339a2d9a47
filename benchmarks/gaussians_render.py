"""Render time of the numba Gaussian-splat rasteriser at 504x378, against the Gaussian count.

Synthetic scenes (SH degree 3, like a trained INRIA file) of 10k ... 3M Gaussians filling
a room-sized box, seen from inside, on 1 and 2 numba threads. The first call in a fresh
process (numba compiling, or loading its cache) is timed apart, in a subprocess with an
empty and then a warm cache. Peak memory is the process's max RSS. Also a full VERF-Light
check with a 300k splat map (render at the estimate and the test image, flow, geometry),
and the real files rendered from views around their centroid (PNG in results/).

    .venv/bin/python benchmarks/gaussians_render.py [--counts 10000 100000 300000 1000000 3000000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from verf.camera import Intrinsics  # noqa: E402
from verf.evaluation.machine import machine_info  # noqa: E402
from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats  # noqa: E402
from verf.poses import look_at  # noqa: E402

K = Intrinsics(400.0, 400.0, 251.5, 188.5, 504, 378)
OUT = ROOT / "benchmarks" / "results"


def synthetic(n: int, seed: int = 0) -> GaussianSplats:
    """n Gaussians on the walls, floor and objects of a 8 x 7 x 3 box (surface-like, as trained maps are)."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, n)
    p = rng.uniform([-4, -3.5, 0], [4, 3.5, 3], size=(n, 3))
    p[face == 0, 0], p[face == 1, 0] = -4, 4
    p[face == 2, 1], p[face == 3, 1] = -3.5, 3.5
    p[face == 4, 2], p[face == 5, 2] = 0, 3
    # Scale so that the surfaces are just covered: area 2*(56+24+21) m^2 over n disks.
    s = np.sqrt(202.0 / n) * 0.6
    scales = s * np.exp(rng.normal(0, 0.3, (n, 3)))
    return GaussianSplats(p, rng.normal(size=(n, 4)), scales, rng.uniform(0.3, 1.0, n),
                          rng.normal(0, 0.3, (n, 16, 3)))


VIEW = look_at(np.array([2.5, -2.0, 1.2]), np.array([-2.0, 1.5, 1.0]), up=(0, 0, 1.0))


def first_call_seconds(cache_dir: str) -> float:
    code = ("import time,numpy as np,sys;sys.path.insert(0,%r);"
            "from benchmarks.gaussians_render import synthetic,K,VIEW;from verf.maps.gaussians import GaussianMap;"
            "m=GaussianMap(synthetic(10000));t=time.perf_counter();m.render(K,VIEW);print(time.perf_counter()-t)") % str(ROOT)
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def light_check_seconds(n: int, repeats: int) -> dict:
    from verf.monitors import VerfLight

    m = GaussianMap(synthetic(n))
    photo = m.render(K, VIEW)
    est = VIEW.copy()
    est[:3, 3] += [0.03, 0.0, 0.02]
    mon = VerfLight()
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        v = mon.check(photo, est, K, 0.05, m)
        times.append(time.perf_counter() - t)
    return {"gaussians": n, "median_s": float(np.median(times[1:])), "all_s": times[1:],
            "verdict": v.to_dict().get("verified"), "confidence": v.to_dict().get("confidence")}


def real_file_renders() -> list[dict]:
    from verf.io import load_map, write_image

    shared = ROOT.parent / "shared" / "data" / "gaussian_splatting"
    rows = []
    if not shared.is_dir():
        return rows
    for name in ("point_cloud_iter7000.ply", "model.splat"):
        m = load_map(str(shared / name))
        c = np.median(m.splats.means.astype(np.float64), axis=0)
        views = [("origin", look_at(np.zeros(3), np.array([0, 0, 1.0]), up=(0, -1.0, 0)))]
        for k in range(4):
            a = 2 * np.pi * k / 4
            views.append((f"ring{k}", look_at(c + 500 * np.array([np.sin(a), 0, -np.cos(a)]), c, up=(0, -1.0, 0))))
        views.append(("above", look_at(c + np.array([0, -500.0, 1.0]), c, up=(0, 0, 1.0))))
        imgs = []
        for vname, T in views:
            t = time.perf_counter()
            r = m.render_full(K, T)
            dt = time.perf_counter() - t
            imgs.append(r.rgb)
            rows.append({"file": name, "view": vname, "gaussians": len(m), "visible": r.n_visible,
                         "coverage_alpha>0.5": float((r.alpha > 0.5).mean()), "rgb_mean": r.rgb.mean((0, 1)).tolist(),
                         "rgb_std": float(r.rgb.std()), "seconds": dt})
        grid = np.concatenate([np.concatenate(imgs[:3], 1), np.concatenate(imgs[3:], 1)], 0)
        write_image(OUT / f"gaussians_real_{Path(name).stem}.png", grid)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 100_000, 300_000, 1_000_000, 3_000_000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(OUT / "gaussians_render.json"))
    ap.add_argument("--skip-light", action="store_true")
    ap.add_argument("--skip-real", action="store_true", help="do not re-render the real files")
    ap.add_argument("--merge", action="store_true",
                    help="merge these rows into the existing --out (rows of the same count and threads are replaced; "
                         "each row keeps the command and load it was measured with)")
    args = ap.parse_args()
    load_before = os.getloadavg()
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        first_cold = first_call_seconds(d)  # empty cache: numba compiles (and fills the cache)
        first_warm = first_call_seconds(d)  # the cache is warm: numba loads the compiled kernels
    rows = []
    for n in args.counts:
        s = synthetic(n)
        for th in args.threads:
            m = GaussianMap(s, GaussianRenderConfig(threads=th))
            r = m.render_full(K, VIEW)
            times, stages = [], []
            for _ in range(args.repeats):
                t = time.perf_counter()
                r = m.render_full(K, VIEW)
                times.append(time.perf_counter() - t)
                stages.append(r.seconds)
            med = {k: float(np.median([st[k] for st in stages])) for k in stages[0]}
            rows.append({"gaussians": n, "threads": th, "median_s": float(np.median(times)), "min_s": float(min(times)),
                         "stages_median_s": med, "visible": r.n_visible, "intersections": r.n_intersections,
                         "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                         "load_average": os.getloadavg(), "command": " ".join([Path(sys.executable).name] + sys.argv)})
            print(json.dumps(rows[-1]), flush=True)
        del s
    light = None if args.skip_light else light_check_seconds(300_000, args.repeats)
    real = None if args.skip_real else real_file_renders()
    res = {"command": " ".join([Path(sys.executable).name] + sys.argv), "machine": machine_info(),
           "load_average_at_start": load_before, "load_average_at_end": os.getloadavg(), "image": [K.width, K.height],
           "first_call_s": {"cold_cache_compile": first_cold, "warm_cache_load": first_warm},
           "renders": rows, "verf_light_check_300k": light, "real_files": real}
    from verf.evaluation.provenance import MONITORS, SCENES, provenance, write_results
    deps = MONITORS + SCENES
    old = json.loads(Path(args.out).read_text()) if args.merge and Path(args.out).is_file() else None
    if old is not None and (old.get("provenance") or {}).get("source_sha256") != provenance(deps, __file__)["source_sha256"]:
        print(f"{args.out} was measured on other code: not merged, overwritten")
        old = None
    if old is not None:
        new_keys = {(r["gaussians"], r["threads"]) for r in rows}
        merged = [r for r in old.get("renders", []) if (r["gaussians"], r["threads"]) not in new_keys] + rows
        merged.sort(key=lambda r: (r["gaussians"], r["threads"]))
        old.setdefault("merged_runs", []).append({k: res[k] for k in ("command", "load_average_at_start",
                                                                       "load_average_at_end", "first_call_s")})
        old["renders"] = merged
        if light is not None:
            old["verf_light_check_300k"] = light
        if real is not None:
            old["real_files"] = real
        res = old
        rows = merged
    write_results(args.out, res, deps, script=__file__, indent=1)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for th in sorted({r["threads"] for r in rows}):
            pts = [(r["gaussians"], r["median_s"]) for r in rows if r["threads"] == th]
            ax.loglog(*zip(*pts), "o-", label=f"{th} thread{'s' if th > 1 else ''}")
        ax.axhline(0.5, color="grey", ls="--", lw=0.8, label="0.5 s bar (300k)")
        ax.set_xlabel("Gaussians")
        ax.set_ylabel("render time at 504x378 (s, median)")
        ax.set_title("numba splat rasteriser, CPU")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(Path(args.out).with_suffix(".png"), dpi=120)
    except Exception as e:  # plotting is a nicety
        print("plot failed:", e)
    print(json.dumps({k: res[k] for k in ("first_call_s", "verf_light_check_300k")}, indent=1))


if __name__ == "__main__":
    main()
