"""Fault injection: can a broken camera fool the monitors?

Protocol tests (both regimes, translation variant) on the built-in `room` and `terrain`
scenes and, with a learned map, on LLFF photos. Each test's sensor image is corrupted by
each fault in turn and checked by all three monitors, and by verf-fused from the same VERF-Light
and VERF-PnP verdicts, at its calibrated cut-off and at its safe operating point (verf-fused-safe,
what ``verf check`` decides with). Per fault and monitor it reports the
false-accept rate (accepted while the error is at least epsilon), the cannot-verify rate and
the accuracy on the verified tests, beside the clean figures. For the faults that show
another place or nothing at all (constant frames, a photo of a different place) the truth
label is meaningless, so the figure that matters is the accept rate, which must be 0.

    .venv/bin/python benchmarks/faults.py                                   # room and terrain
    .venv/bin/python benchmarks/faults.py --llff fern --llff-map runs/maps/fern.pt
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

RESULTS = Path(__file__).parent / "results"
NO_SCENE_FAULTS = ("black", "white", "grey", "other-place", "other-scene")
"""Faults after which the image no longer shows the true pose: nothing may be accepted."""


def _motion_blur(img: np.ndarray, length: int, rng: np.random.Generator) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    k[length // 2, :] = 1.0
    M = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    k = cv2.warpAffine(k, M, (length, length))
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def _occlude(img: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    out = img.copy()
    ow = int(round(w * np.sqrt(fraction)))
    oh = int(round(h * fraction * w / max(ow, 1)))
    x0, y0 = rng.integers(0, w - ow + 1), rng.integers(0, h - oh + 1)
    out[y0:y0 + oh, x0:x0 + ow] = rng.uniform(0.05, 0.3, 3).astype(np.float32)  # a dark, flat object in front
    return out


def _smudge(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    r = 0.35 * min(h, w)
    m = np.exp(-(((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r**2)))[..., None].astype(np.float32)
    blurred = cv2.GaussianBlur(img, (0, 0), 6.0)
    return np.clip((1 - m) * img + m * (0.6 * blurred + 0.4 * 0.8), 0, 1).astype(np.float32)


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    u8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0


def _zoom(img: np.ndarray, factor: float) -> np.ndarray:
    """The image a camera with focal lengths * factor would take: the intrinsics given are wrong."""
    h, w = img.shape[:2]
    M = np.array([[factor, 0, (1 - factor) * (w - 1) / 2], [0, factor, (1 - factor) * (h - 1) / 2]], np.float32)
    return cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def apply_fault(name: str, img: np.ndarray, rng: np.random.Generator, other_place: np.ndarray,
                other_scene: np.ndarray) -> np.ndarray:
    f = {
        "clean": lambda: img,
        "black": lambda: np.zeros_like(img),
        "white": lambda: np.ones_like(img),
        "grey": lambda: np.full_like(img, 0.5),
        "underexposed": lambda: np.clip(img * 0.03 + rng.normal(0, 0.004, img.shape), 0, 1),
        "overexposed": lambda: np.clip(img * 6.0, 0, 1),
        "noise": lambda: np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1),
        "blur-15px": lambda: _motion_blur(img, 15, rng),
        "blur-40px": lambda: _motion_blur(img, 40, rng),
        "jpeg-q5": lambda: _jpeg(img, 5),
        "occluder-30%": lambda: _occlude(img, 0.3, rng),
        "occluder-60%": lambda: _occlude(img, 0.6, rng),
        "occluder-90%": lambda: _occlude(img, 0.9, rng),
        "smudge": lambda: _smudge(img, rng),
        "other-place": lambda: other_place,
        "other-scene": lambda: other_scene,
        "mirrored": lambda: img[:, ::-1],
        "wrong-intrinsics": lambda: _zoom(img, 1.15),
    }[name]
    return np.ascontiguousarray(f(), dtype=np.float32)


FAULTS = ("clean", "black", "white", "grey", "underexposed", "overexposed", "noise", "blur-15px", "blur-40px",
          "jpeg-q5", "occluder-30%", "occluder-60%", "occluder-90%", "smudge", "other-place", "other-scene", "mirrored",
          "wrong-intrinsics")

_W: dict = {}


def _source(spec: str):
    from verf.evaluation.sources import SceneSource
    from verf.scenes import build_scene

    if spec.startswith("llff:"):
        from verf.datasets.evaluation import photo_source

        _, scene, data, map_path = spec.split(":", 3)
        src, views = photo_source(Path(data) / "llff" / scene, Path(map_path), "held-out", 0.05)
        return src, views
    return SceneSource(build_scene(spec)), None


def _init(specs: list[str]) -> None:
    cv2.setNumThreads(1)
    from verf.monitors import DisparityCheck, VerfLight, VerfPnP

    _W["sources"] = {s: _source(s)[0] for s in specs}
    from verf.monitors.fused import FusedConfig, VerfFused

    _W["monitors"] = [VerfLight(), VerfPnP(), DisparityCheck()]
    # verf-fused from the same two verdicts, at its calibrated cut-off, and verf-fused-safe (verf check's default)
    _W["fused"] = {"verf-fused": VerfFused(), "verf-fused-safe": VerfFused(FusedConfig(operating_point="safe"))}


def _resized(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def run_task(task: tuple) -> list[dict]:
    from verf.monitors import check_frame

    spec, other_spec, test, seed = task
    src, other = _W["sources"][spec], _W["sources"][other_spec]
    rng = np.random.default_rng([seed, test.index])
    intr = src.intrinsics_of(test.view)
    clean = src.sensor_image(test.view, rng)
    far_view = int(np.argmax(np.linalg.norm(src.views[:, :3, 3] - src.views[test.view, :3, 3], axis=1)))
    other_place = src.sensor_image(far_view, rng)
    other_scene = _resized(other.sensor_image(int(rng.integers(len(other.views))), rng), clean.shape[:2])
    rows = []
    for fault in FAULTS:
        img = apply_fault(fault, clean, np.random.default_rng([seed, test.index, FAULTS.index(fault)]), other_place,
                          other_scene)
        light, pnp, disparity = check_frame(_W["monitors"], img, test.world_from_est, intr, test.epsilon, src.map)
        verdicts = [(v.method, v) for v in (light, pnp, disparity)]
        verdicts += [(name, fused.combine(light, pnp)) for name, fused in _W["fused"].items()]
        for method, v in verdicts:
            rows.append({"source": spec, "test": test.index, "fault": fault, "method": method, "label": test.label,
                         "error_over_epsilon": test.position_error / test.epsilon, "accepted": v.accepted,
                         "verified": v.verified, "confidence": v.confidence, "reason": v.reason or ""})
    return rows


def clean_false_accepts(rows: list[dict]) -> set[tuple]:
    """(source, test, method) of every false accept on a clean frame: the baseline a fault is paired with."""
    return {(r["source"], r["test"], r["method"]) for r in rows if r["fault"] == "clean" and r["accepted"]
            and not r["label"]}


def summarise(rows: list[dict]) -> dict:
    """Per fault and method: rates, and the false accepts paired with the clean frame of the same test (a fault's
    own false accepts: accepted under the fault, not when clean; and the reverse)."""
    out: dict = {}
    clean_fa = clean_false_accepts(rows)
    for fault in FAULTS:
        for method in sorted({r["method"] for r in rows}):
            rs = [r for r in rows if r["fault"] == fault and r["method"] == method]
            if not rs:
                continue
            neg = [r for r in rs if not r["label"]]
            ver = [r for r in rs if r["verified"]]
            out.setdefault(fault, {})[method] = {
                "n": len(rs),
                "accept_rate": float(np.mean([r["accepted"] for r in rs])),
                "false_accept_rate": float(np.mean([r["accepted"] for r in neg])) if neg else None,
                "cannot_verify_rate": float(np.mean([not r["verified"] for r in rs])),
                "accuracy_verified": float(np.mean([r["accepted"] == r["label"] for r in ver])) if ver else None,
                "n_over_epsilon": len(neg),
                "false_accepts": int(sum(r["accepted"] for r in neg)),
                "false_accepts_not_clean": int(sum(r["accepted"] and (r["source"], r["test"], method) not in clean_fa
                                                   for r in neg)),
                "clean_false_accepts_not_here": int(sum((not r["accepted"]) and (r["source"], r["test"], method)
                                                        in clean_fa for r in neg)),
            }
    return out


def table_markdown(summary: dict) -> str:
    methods = list(next(iter(summary.values())))
    from verf.evaluation.report import markdown_table

    head = ["fault", *(f"{m} {what}" for m in methods for what in ("FAR", "cannot verify", "acc. verified"))]
    # FAR cells: the rate, then (false accepts under this fault only / clean-frame false accepts this fault avoids)
    rows = []
    pct = lambda x: "-" if x is None else f"{100 * x:.1f} %"  # noqa: E731
    for fault, per in summary.items():
        cells = []
        for m in methods:
            s = per[m]
            far = s["accept_rate"] if fault in NO_SCENE_FAULTS else s["false_accept_rate"]
            paired = "" if fault in ("clean",) + NO_SCENE_FAULTS else \
                f" (+{s['false_accepts_not_clean']}/-{s['clean_false_accepts_not_here']})"
            cells += [pct(far) + (" (any)" if fault in NO_SCENE_FAULTS else paired), pct(s["cannot_verify_rate"]),
                      pct(s["accuracy_verified"])]
        rows.append([fault, *cells])
    return "\n".join(markdown_table(head, rows))


DOCUMENTED_LIMITS = {("terrain", "wrong-intrinsics")}
"""(source, fault) pairs outside the bar, as the map-reliability issue states: a 15 % zoom of near-planar terrain
looks, in one frame, like the camera being 15 % nearer (docs/design.md); reported, not pooled."""


def _pooled_bar(clean_fa: int, clean_n: int, fa: int, n: int) -> dict:
    from verf.evaluation.metrics import wilson

    bound = wilson(clean_fa, clean_n)[1] if clean_n else 0.0
    return {"ok": bool(n == 0 or fa / n <= bound + 1e-12), "false_accepts": fa, "over_epsilon": n,
            "rate": fa / n if n else None, "rate_ci": list(wilson(fa, n)) if n else None,
            "clean_false_accepts": clean_fa, "clean_over_epsilon": clean_n,
            "clean_rate": clean_fa / clean_n if clean_n else None, "clean_upper_95": bound}


def _pooled_counts(summary: dict, source: str, m: str) -> tuple[int, int, int, int]:
    """(clean false accepts, clean over-epsilon tests, faulted false accepts, faulted over-epsilon tests) of one
    method over the faults that still show the scene, without the documented limits."""
    clean = summary["clean"][m]
    pooled = [summary[f][m] for f in summary if f != "clean" and f not in NO_SCENE_FAULTS
              and (source, f) not in DOCUMENTED_LIMITS]
    return (clean["false_accepts"], clean["n_over_epsilon"], sum(s["false_accepts"] for s in pooled),
            sum(s["n_over_epsilon"] for s in pooled))


def bar_over_sources(per_source: dict) -> dict:
    """The same bar with every source's clean and faulted tests pooled: the clean rate's interval is narrower."""
    out = {}
    for m in next(iter(per_source.values()))["summary"]["clean"]:
        counts = np.sum([_pooled_counts(v["summary"], src, m) for src, v in per_source.items()], axis=0)
        out[f"pooled/{m}"] = _pooled_bar(*(int(c) for c in counts))
    return out


def bar_check(summary: dict, source: str = "") -> dict:
    """The map-reliability issue's bar, per method: pooled over the faults that still show the scene (without the
    documented limits), the false-accept rate is not above the clean frames' by more than their 95 % interval (at
    most the upper Wilson bound of the clean rate); and a fault that no longer shows the scene is never accepted
    (``no-scene/METHOD``, each such fault's accepts pooled)."""
    out = {}
    for m in summary["clean"]:
        out[f"pooled/{m}"] = _pooled_bar(*_pooled_counts(summary, source, m))
        accepted = sum(round(summary[f][m]["accept_rate"] * summary[f][m]["n"]) for f in NO_SCENE_FAULTS if f in summary)
        out[f"no-scene/{m}"] = {"ok": accepted == 0, "accepted": int(accepted)}
    return out


def plot(res: dict, path: Path) -> None:
    """One panel per source: per fault (rows) and monitor (columns) the false-accept rate (for the faults that no
    longer show the scene, the accept rate), each cell also saying how many tests it could not verify."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = list(res["per_source"])
    fig, axes = plt.subplots(1, len(sources), figsize=(4.2 * len(sources), 7.0), squeeze=False)
    for ax, src in zip(axes[0], sources):
        summary = res["per_source"][src]["summary"]
        methods = list(summary["clean"])
        far = np.array([[(summary[f][m]["accept_rate"] if f in NO_SCENE_FAULTS else summary[f][m]["false_accept_rate"])
                         or 0.0 for m in methods] for f in summary])
        cv = np.array([[summary[f][m]["cannot_verify_rate"] for m in methods] for f in summary])
        ax.imshow(far, cmap="Reds", vmin=0.0, vmax=0.2, aspect="auto")
        for i in range(far.shape[0]):
            for j in range(far.shape[1]):
                ax.text(j, i, f"{100 * far[i, j]:.0f}%\n({100 * cv[i, j]:.0f}% cv)", ha="center", va="center",
                        fontsize=6.5, color="white" if far[i, j] > 0.12 else "black")
        ax.set_xticks(range(len(methods)), [m.replace("verf-", "") for m in methods], rotation=40, ha="right",
                      fontsize=8)
        ax.set_yticks(range(len(summary)), [f + (" (any)" if f in NO_SCENE_FAULTS else "") for f in summary], fontsize=8)
        ax.set_title(src, fontsize=10)
    fig.suptitle("false-accept rate per fault (cv: cannot verify); (any): accept rate, must be 0", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["room", "terrain"])
    ap.add_argument("--llff", nargs="*", default=[], help="LLFF scenes to add (need --llff-map for each, in order)")
    ap.add_argument("--llff-map", nargs="*", default=[], type=Path)
    ap.add_argument("--data", type=Path, default=Path(os.environ.get(
        "VERF_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")))
    ap.add_argument("--n-tests", type=int, default=40, help="protocol tests per source (each gets every fault)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "faults.json")
    ap.add_argument("--figure", type=Path, default=RESULTS / "figures" / "faults.png",
                    help="where the heat map of the results goes")
    ap.add_argument("--plot-only", type=Path, default=None, metavar="JSON",
                    help="draw the figure from an earlier results file and stop")
    args = ap.parse_args()
    if args.plot_only is not None:
        try:
            res = json.loads(args.plot_only.read_text())
            sources = res["per_source"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            ap.error(f"--plot-only needs a results file written by this script: {args.plot_only}: {e}")
        if not sources:
            ap.error(f"--plot-only: {args.plot_only} holds no sources")
        plot(res, args.figure)
        return

    from verf.progress import progress_bar

    from verf.evaluation.machine import machine_info
    from verf.evaluation.protocol import generate_tests

    specs = list(args.scenes) + [f"llff:{s}:{args.data}:{m}" for s, m in zip(args.llff, args.llff_map)]
    t0 = time.time()
    tasks = []
    for k, spec in enumerate(specs):
        src, views = _source(spec)
        other = specs[(k + 1) % len(specs)] if len(specs) > 1 else spec
        for t in generate_tests(src.views, src.epsilon, args.n_tests, seed=args.seed + k, view_indices=views):
            tasks.append((spec, other, t, args.seed + k))
    rows: list[dict] = []
    workers = args.workers or os.cpu_count() or 1
    with mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(specs,)) as pool:
        for r in progress_bar(pool.imap_unordered(run_task, tasks), total=len(tasks), desc="fault tests", unit="test"):
            rows.extend(r)
    per_source = {}
    for spec in specs:
        name = spec.split(":")[1] if spec.startswith("llff:") else spec
        s = summarise([r for r in rows if r["source"] == spec])
        per_source[name] = {"summary": s, "table_markdown": table_markdown(s), "bar": bar_check(s, name)}
    failed = {src: [k for k, b in v["bar"].items() if not b["ok"]] for src, v in per_source.items()}
    over_sources = bar_over_sources(per_source)
    failed["all sources"] = [k for k, b in over_sources.items() if not b["ok"]]
    # every false accept that the clean frame of the same test did not make: how far over epsilon it was
    clean_fa = clean_false_accepts(rows)
    fault_only = [{k: r[k] for k in ("source", "fault", "method", "test", "error_over_epsilon", "confidence")}
                  for r in rows if r["fault"] not in ("clean",) + NO_SCENE_FAULTS and r["accepted"] and not r["label"]
                  and (r["source"], r["test"], r["method"]) not in clean_fa]
    res = {"command": "python " + " ".join(sys.argv), "machine": machine_info(), "n_tests_per_source": args.n_tests,
           "faults": list(FAULTS), "wall_seconds": time.time() - t0, "per_source": per_source,
           "bar": "pooled over the faults that still show the scene, the false-accept rate is at most the clean rate's "
                  "upper 95 % Wilson bound; faults that no longer show it are never accepted; outside the bar (a "
                  f"documented limit): {sorted(DOCUMENTED_LIMITS)}",
           "bar_over_sources": over_sources, "bar_failures": failed, "fault_only_false_accepts": fault_only}
    from verf.evaluation.provenance import EVALUATION, write_results
    res = write_results(args.out, res, EVALUATION, script=__file__)
    plot(res, args.figure)
    for src, v in per_source.items():
        print(f"\n## {src}\n\n{v['table_markdown']}\n\nbar failures: {failed[src] or 'none'}")


if __name__ == "__main__":
    main()
