"""Why the splat map of the built-in scenes checks worse than their mesh map: measure, don't guess.

For each scene, at the true poses of a spread of its views, render the mesh map (what the
mesh-map tables use), the converted splat map, and the sensor image (the world's render
through the sensor model), and measure between them:

- dense DIS flow (the monitors' flow) from the mesh render to the splat render at good
  features of the mesh render: the median flow vector and magnitude, and an affine fit
  ``flow = b + A (p - c)`` over the image (a constant ``b`` of ~0.5 px is a pixel-centre
  bug, a non-zero ``trace(A)`` a focal/scale bug);
- the same from the splat render to the sensor image and from the mesh render to the
  sensor image (what VERF-Light's |v_gt| sees at a true estimate), so the splat's extra
  flow can be told from the sensor's own noise;
- photometric difference (mean |mesh - splat| over pixels both cover), per-channel mean
  (colour bias), coverage (splat alpha where the mesh hits), relative depth error;
- sharpness: mean gradient magnitude of the grey image, and the power in the high band
  (Laplacian energy) of each image.

With ``--runs`` it also reads per-test monitor fields from evaluation runs (results.json):
VERF-Light's median_flow_test_px and verdicts at true (inside-epsilon) estimates.

    .venv/bin/python benchmarks/studies/gaussians_diagnose.py [--scenes room terrain] [--views 12] [--tag NAME]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from verf.evaluation.machine import machine_info  # noqa: E402
from verf.flow.classical import DISFlow, to_gray_u8  # noqa: E402
from verf.flow.features import good_features, sample_flow  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "gaussians"


def _affine(pts: np.ndarray, flow: np.ndarray, centre: np.ndarray) -> dict:
    """Least-squares ``flow = b + A (p - c)``, robust to outliers by one trimmed refit."""
    X = np.concatenate([np.ones((len(pts), 1)), pts - centre], axis=1)
    keep = np.ones(len(pts), bool)
    for _ in range(2):
        coef, *_ = np.linalg.lstsq(X[keep], flow[keep], rcond=None)
        res = np.linalg.norm(flow - X @ coef, axis=1)
        keep = res <= max(np.percentile(res, 80), 1e-6)
    b = coef[0]
    A = coef[1:].T  # 2x2: d flow_i / d p_j
    return {"offset_px": b.tolist(), "A": A.tolist(), "scale_per_1000px": float(0.5 * np.trace(A) * 1000),
            "rotation_per_1000px": float(0.5 * (A[1, 0] - A[0, 1]) * 1000)}


def _flow_stats(dis: DISFlow, a: np.ndarray, b: np.ndarray, pts: np.ndarray, centre: np.ndarray) -> dict:
    f = sample_flow(dis.flow(a, b), pts)
    back = sample_flow(dis.flow(b, a), pts + f)
    fb = np.linalg.norm(f + back, axis=1)
    ok = fb < 1.0  # the monitors' forward-backward check
    f = f[ok]
    p = pts[ok]
    mag = np.linalg.norm(f, axis=1)
    out = {"n": int(ok.sum()), "median_vec_px": np.median(f, axis=0).tolist() if len(f) else [np.nan, np.nan],
           "mean_vec_px": f.mean(0).tolist() if len(f) else [np.nan, np.nan],
           "median_mag_px": float(np.median(mag)) if len(f) else np.nan,
           "p90_mag_px": float(np.percentile(mag, 90)) if len(f) else np.nan}
    if len(f) >= 10:
        out["affine"] = _affine(p, f, centre)
    return out


def _sharpness(img: np.ndarray, mask: np.ndarray) -> dict:
    import cv2

    g = to_gray_u8(img).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    lap = cv2.Laplacian(g, cv2.CV_32F)
    m = mask & (cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    return {"grad_mean": float(np.hypot(gx, gy)[m].mean()), "laplacian_rms": float(np.sqrt((lap[m] ** 2).mean()))}


def render_with_sort_key(gm, K, world_from_cam, key_jitter: np.ndarray | None):
    """The numba render with the per-tile order by ``depth + key_jitter`` instead of depth (a diagnostic:
    random jitter of a few disk sizes breaks the systematic order among coplanar neighbours and keeps the
    occlusion between surfaces far apart)."""
    from verf.maps import _splat_kernel as kern
    from verf.poses import invert

    s = gm.splats
    n = len(s)
    W, H = int(K.width), int(K.height)
    xy, depth, conic, rgb = np.empty((n, 2)), np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    box, n_tiles = np.empty((n, 4), np.int64), np.empty(n, np.int64)
    cw = np.ascontiguousarray(invert(world_from_cam), dtype=np.float64)
    kern.preprocess(s.means, s.quats, s.scales, s.opacities, s.sh, s.sh_degree, cw, float(K.fx), float(K.fy),
                    float(K.cx), float(K.cy), W, H, float(gm.config.near), float(gm.config.far), float(gm.config.eps2d),
                    xy, depth, conic, rgb, box, n_tiles)
    vis = np.flatnonzero(n_tiles)
    key = depth[vis] + (key_jitter[vis] if key_jitter is not None else 0.0)
    order = vis[np.argsort(key, kind="stable")]
    offsets, ids = kern.bin_tiles(order, box, n_tiles, W, H)
    out_rgb, out_d, out_a = np.empty((H, W, 3)), np.empty((H, W)), np.empty((H, W))
    kern.rasterise(offsets, ids, xy, conic, s.opacities, rgb, depth, box, W, H, gm._bg, 16, out_rgb, out_d, out_a)
    return np.clip(out_rgb, 0, 1).astype(np.float32)


def convention_check(K) -> dict:
    """Single small isotropic Gaussians at known points: the rendered intensity centroid against K's projection."""
    from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, GaussianSplats

    rng = np.random.default_rng(1)
    errs = []
    for _ in range(8):
        u, v = rng.uniform(60, K.width - 60), rng.uniform(60, K.height - 60)
        z = 2.0
        p = np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
        sg = 1.5 * z / K.fx  # 1.5 px
        g = GaussianSplats(p[None], np.array([[1.0, 0, 0, 0]]), np.full((1, 3), sg), np.array([0.9]),
                           np.full((1, 1, 3), (1.0 - 0.5) / 0.28209479177387814))
        img = GaussianMap(g, GaussianRenderConfig(background=(0, 0, 0), near=1e-3)).render(K, np.eye(4))[..., 0]
        ys, xs = np.mgrid[0:K.height, 0:K.width]
        w = img.astype(np.float64)
        errs.append([float((w * xs).sum() / w.sum() - u), float((w * ys).sum() / w.sum() - v)])
    e = np.asarray(errs)
    return {"centroid_minus_projection_px_mean": e.mean(0).tolist(), "max_abs_px": float(np.abs(e).max())}


def diagnose_scene(name: str, n_views: int, seed: int = 0, splat_map=None, jitter_sizes: float = 4.0,
                   monitors: bool = True) -> dict:
    from verf.maps.gaussians_from_mesh import cached_scene_splat_map
    from verf.scenes import build_scene

    scene = build_scene(name)
    K = scene.intrinsics
    t0 = time.perf_counter()
    gm = splat_map or cached_scene_splat_map(scene, threads=0)
    t_load = time.perf_counter() - t0
    dis = DISFlow()
    rng = np.random.default_rng(seed)
    idx = np.unique(np.linspace(0, len(scene.views) - 1, n_views).round().astype(int))
    centre = np.array([K.cx, K.cy])
    per_view = []
    for v in idx:
        T = scene.views[v]
        mesh = scene.map.render(K, T)
        mdepth = scene.map.render_depth(K, T)
        t = time.perf_counter()
        sr = gm.render_full(K, T)
        t_render = time.perf_counter() - t
        sensor = scene.sensor_image(T, np.random.default_rng(seed * 1000 + int(v)))
        world = scene.world.render(K, T)
        hit = np.isfinite(mdepth)
        both = hit & (sr.alpha > 0.99)
        pts = good_features(mesh)
        d = np.abs(mesh - sr.rgb)[both]
        rel_depth = np.abs(sr.depth[both] - mdepth[both]) / mdepth[both]
        row = {
            "view": int(v), "render_s": t_render, "n_visible": sr.n_visible, "features": int(len(pts)),
            "flow_mesh_to_splat": _flow_stats(dis, mesh, sr.rgb, pts, centre),
            "flow_mesh_to_sensor": _flow_stats(dis, mesh, sensor, pts, centre),
            "flow_splat_to_sensor": _flow_stats(dis, sr.rgb, sensor, good_features(sr.rgb), centre),
            "flow_mesh_to_world": _flow_stats(dis, mesh, world, pts, centre),
            "photometric_mae": float(d.mean()) if d.size else np.nan,
            "colour_bias_splat_minus_mesh": (sr.rgb[both] - mesh[both]).mean(0).tolist() if both.any() else None,
            "coverage_alpha_gt_0.99": float((sr.alpha[hit] > 0.99).mean()) if hit.any() else np.nan,
            "coverage_alpha_gt_0.5": float((sr.alpha[hit] > 0.5).mean()) if hit.any() else np.nan,
            "median_rel_depth_err": float(np.median(rel_depth)) if rel_depth.size else np.nan,
            "sharpness": {"mesh": _sharpness(mesh, hit), "splat": _sharpness(sr.rgb, hit),
                          "world": _sharpness(world, hit), "sensor": _sharpness(sensor, hit)},
        }
        if jitter_sizes > 0:
            # Same Gaussians, but coplanar neighbours in random order (sort key jittered by a few disk sizes).
            jit = np.random.default_rng(5).uniform(-1, 1, len(gm.splats)) * jitter_sizes * gm.splats.scales.max(1)
            shuffled = render_with_sort_key(gm, K, T, jit)
            row["flow_mesh_to_splat_random_order"] = _flow_stats(dis, mesh, shuffled, pts, centre)
            row["photometric_mae_random_order"] = float(np.abs(mesh - shuffled)[both].mean()) if both.any() else np.nan
        per_view.append(row)
        f = row["flow_mesh_to_splat"]
        print(f"{name} view {v}: mesh->splat median {np.round(f['median_vec_px'], 3)} |{f['median_mag_px']:.3f}| px, "
              f"affine b {np.round(f.get('affine', {}).get('offset_px', [np.nan] * 2), 3)}, "
              f"scale {f.get('affine', {}).get('scale_per_1000px', np.nan):.2f}/1000px; "
              f"mesh->sensor |{row['flow_mesh_to_sensor']['median_mag_px']:.3f}|, "
              f"splat->sensor |{row['flow_splat_to_sensor']['median_mag_px']:.3f}| px; "
              f"MAE {row['photometric_mae']:.4f}; grad mesh {row['sharpness']['mesh']['grad_mean']:.2f} "
              f"splat {row['sharpness']['splat']['grad_mean']:.2f} sensor {row['sharpness']['sensor']['grad_mean']:.2f}; "
              f"cover {row['coverage_alpha_gt_0.99']:.3f}; {t_render:.2f} s", flush=True)
        if "flow_mesh_to_splat_random_order" in row:
            f = row["flow_mesh_to_splat_random_order"]
            print(f"   random order among neighbours: mesh->splat median {np.round(f['median_vec_px'], 3)} "
                  f"|{f['median_mag_px']:.3f}| px, MAE {row['photometric_mae_random_order']:.4f}", flush=True)

    def med(key, sub):
        vals = [r[key][sub] for r in per_view if sub in r[key]]
        return float(np.nanmedian(np.asarray(vals, float), axis=0).tolist()) if np.ndim(vals[0]) == 0 else \
            np.nanmedian(np.asarray(vals, float), axis=0).tolist()

    summary = {
        "mesh_to_splat_median_vec_px": med("flow_mesh_to_splat", "median_vec_px"),
        "mesh_to_splat_median_mag_px": med("flow_mesh_to_splat", "median_mag_px"),
        "mesh_to_splat_affine_offset_px": np.median([r["flow_mesh_to_splat"]["affine"]["offset_px"] for r in per_view
                                                     if "affine" in r["flow_mesh_to_splat"]], axis=0).tolist(),
        "mesh_to_splat_scale_per_1000px": float(np.median([r["flow_mesh_to_splat"]["affine"]["scale_per_1000px"]
                                                           for r in per_view if "affine" in r["flow_mesh_to_splat"]])),
        "mesh_to_sensor_median_mag_px": med("flow_mesh_to_sensor", "median_mag_px"),
        "splat_to_sensor_median_mag_px": med("flow_splat_to_sensor", "median_mag_px"),
        "mesh_to_sensor_median_vec_px": med("flow_mesh_to_sensor", "median_vec_px"),
        "splat_to_sensor_median_vec_px": med("flow_splat_to_sensor", "median_vec_px"),
        "photometric_mae": float(np.nanmedian([r["photometric_mae"] for r in per_view])),
        "colour_bias": np.median([r["colour_bias_splat_minus_mesh"] for r in per_view if r["colour_bias_splat_minus_mesh"]],
                                 axis=0).tolist(),
        "coverage_alpha_gt_0.99": float(np.nanmedian([r["coverage_alpha_gt_0.99"] for r in per_view])),
        "median_rel_depth_err": float(np.nanmedian([r["median_rel_depth_err"] for r in per_view])),
        "grad_mean": {k: float(np.median([r["sharpness"][k]["grad_mean"] for r in per_view]))
                      for k in ("mesh", "splat", "world", "sensor")},
        "render_s_median": float(np.median([r["render_s"] for r in per_view])),
    }
    if "flow_mesh_to_splat_random_order" in per_view[0]:
        summary["random_order_mesh_to_splat_median_vec_px"] = med("flow_mesh_to_splat_random_order", "median_vec_px")
        summary["random_order_mesh_to_splat_median_mag_px"] = med("flow_mesh_to_splat_random_order", "median_mag_px")
    mon = monitors_at_poses(scene, gm, idx, seed) if monitors else None
    if mon:
        print(json.dumps(mon["summary"], indent=1), flush=True)
    return {"scene": name, "gaussians": len(gm), "convention_check": convention_check(K), "monitors": mon, "load_or_convert_s": t_load, "views": idx.tolist(),
            "summary": summary, "per_view": per_view}


def monitors_at_poses(scene, gm, idx, seed: int = 0, fractions=(0.0, 0.7, 1.4)) -> dict:
    """VERF-Light and VERF-PnP on the sensor image of each view, with the estimate at the truth moved by
    ``fraction * epsilon`` in a random direction, against the mesh map and the splat map: what the monitors
    see (median |v_gt| at the estimate, the rotation the essential matrix finds where there is none,
    confidence) when only the map differs."""
    from verf.monitors.light import VerfLight
    from verf.monitors.pnp import VerfPnP

    light, pnp = VerfLight(), VerfPnP()
    K, eps = scene.intrinsics, scene.epsilon
    rng = np.random.default_rng(seed + 11)
    out = {"mesh": [], "splat": []}
    for v in idx:
        T = scene.views[v]
        img = scene.sensor_image(T, np.random.default_rng(seed * 1000 + int(v)))
        for frac in fractions:
            d = rng.normal(size=3)
            E = T.copy()
            E[:3, 3] += d / np.linalg.norm(d) * frac * eps
            for name, m in (("mesh", scene.map), ("splat", gm)):
                lv = light.check(img, E, K, eps, m)
                pv = pnp.check(img, E, K, eps, m)
                out[name].append({"view": int(v), "error_over_epsilon": frac, "light_confidence": lv.confidence,
                                  "light_accepted": lv.accepted, "light_verified": lv.verified,
                                  "light_median_flow_gt_px": lv.extras.get("median_flow_gt_px"),
                                  "light_median_flow_test_px": lv.extras.get("median_flow_test_px"),
                                  "light_est_rotation_deg": lv.rotation_error_deg,
                                  "pnp_confidence": pv.confidence, "pnp_accepted": pv.accepted,
                                  "pnp_offset_over_epsilon": (pv.offset_norm / eps) if pv.offset_norm is not None else None})
    summary = {}
    for name, rows in out.items():
        s = {}
        for frac in fractions:
            rr = [r for r in rows if r["error_over_epsilon"] == frac]
            want = frac < 1.0
            s[f"{frac:g}eps"] = {
                "light_correct": float(np.mean([r["light_accepted"] == want for r in rr if r["light_verified"]] or [np.nan])),
                "pnp_correct": float(np.mean([r["pnp_accepted"] == want for r in rr])),
                "light_median_flow_gt_px": float(np.nanmedian([r["light_median_flow_gt_px"] or np.nan for r in rr])),
                "light_median_flow_test_px": float(np.nanmedian([r["light_median_flow_test_px"] or np.nan for r in rr])),
                "light_est_rotation_deg": float(np.nanmedian([r["light_est_rotation_deg"] if r["light_est_rotation_deg"] is not None else np.nan for r in rr])),
                "light_confidence_median": float(np.median([r["light_confidence"] for r in rr])),
                "pnp_offset_over_epsilon_median": float(np.nanmedian([r["pnp_offset_over_epsilon"] if r["pnp_offset_over_epsilon"] is not None else np.nan for r in rr])),
            }
        summary[name] = s
    return {"summary": summary, "rows": out}


def monitor_view(run_dir: Path) -> dict | None:
    """Per-test monitor fields of an evaluation run: what the monitors saw at inside-epsilon estimates."""
    p = run_dir / "results.json"
    if not p.is_file():
        return None
    d = json.loads(p.read_text())
    out = {"run": str(run_dir), "command": d.get("command"), "variants": {}}
    for variant, v in d["variants"].items():
        rows = v["rows"]
        res = {}
        for m in ("verf-light", "verf-pnp", "disparity"):
            ins = [r for r in rows if r["label"]]
            outs = [r for r in rows if not r["label"]]
            fn = [r for r in ins if r[f"{m}.verified"] and not r[f"{m}.accepted"]]
            fp = [r for r in outs if r[f"{m}.verified"] and r[f"{m}.accepted"]]
            res[m] = {
                "inside": len(ins), "false_negatives": len(fn), "false_positives": len(fp),
                "fn_error_over_epsilon_median": float(np.median([r["error_over_epsilon"] for r in fn])) if fn else None,
                "fn_error_over_epsilon_max": float(max(r["error_over_epsilon"] for r in fn)) if fn else None,
                "fp_error_over_epsilon": sorted(round(r["error_over_epsilon"], 3) for r in fp),
                "fn_confidence_median": float(np.median([r[f"{m}.confidence"] for r in fn])) if fn else None,
                "est_rotation_deg_inside_median": float(np.nanmedian([r[f"{m}.est_rotation_deg"] or np.nan for r in ins])),
            }
            if m == "verf-light":
                res[m]["median_flow_test_px_inside_median"] = float(np.nanmedian(
                    [r["verf-light.median_flow_test_px"] or np.nan for r in ins]))
        out["variants"][variant] = res
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["room", "terrain"])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--tag", default="", help="suffix of the results file (e.g. 'after')")
    ap.add_argument("--ply", nargs="*", default=[], help="scene=path: diagnose this .ply instead of the cached conversion")
    ap.add_argument("--no-monitors", action="store_true", help="skip running the monitors at near-true poses")
    ap.add_argument("--jitter-sizes", type=float, default=4.0, help="random-order experiment (0: skip)")
    ap.add_argument("--runs", nargs="*", default=[], help="evaluation run folders to summarise per test")
    a = ap.parse_args()
    load = os.getloadavg()
    res = {"command": " ".join([Path(sys.executable).name] + sys.argv), "machine": machine_info(),
           "load_before": load, "scenes": {}, "runs": {}}
    plys = dict(x.split("=", 1) for x in a.ply)
    for s in a.scenes:
        gm = None
        if s in plys:
            from verf.maps.gaussians import GaussianMap, GaussianRenderConfig, load_ply
            from verf.maps.gaussians_from_mesh import default_config
            from verf.scenes import build_scene

            sc = build_scene(s)
            gm = GaussianMap(load_ply(plys[s]), GaussianRenderConfig(
                background=tuple(float(x) for x in sc.map.mesh.background), near=1e-3 * default_config(sc).max_spacing))
        res["scenes"][s] = diagnose_scene(s, a.views, splat_map=gm, jitter_sizes=a.jitter_sizes,
                                        monitors=not a.no_monitors)
        res["scenes"][s]["ply"] = plys.get(s, "cached conversion (verf.maps.gaussians_from_mesh.cached_scene_splat_map)")
        print(json.dumps(res["scenes"][s]["summary"], indent=1), flush=True)
    for r in a.runs:
        mv = monitor_view(Path(r))
        if mv:
            res["runs"][r] = mv
            print(json.dumps(mv, indent=1))
    res["load_after"] = os.getloadavg()
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"diagnose{'_' + a.tag if a.tag else ''}.json"
    from verf.evaluation.provenance import MONITORS, SCENES, write_results
    write_results(path, res, MONITORS + SCENES, script=__file__, indent=1)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
