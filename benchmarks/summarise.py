"""Build benchmarks/RESULTS.md from the JSON files in benchmarks/results/ (no number typed by hand).

    .venv/bin/python benchmarks/summarise.py           # write RESULTS.md
    .venv/bin/python benchmarks/summarise.py --check   # fail if a results file is stale or has no provenance

Every results file records the code it was measured on (``provenance``: commit and a hash of the sources it depends
on, verf/evaluation/provenance.py). ``--check`` recomputes the hash of each file's sources and exits 1, naming the
file, when they changed since, or when a file has no provenance; it runs nothing heavy (CI runs it through
tests/evaluation/test_results_fresh.py). Files in results/archive/ were measured on earlier code: they are shown only
in the last section of RESULTS.md, never as current evidence, and --check ignores them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from verf.evaluation.provenance import REPO, check_results
from verf.evaluation.report import markdown_table

HERE = Path(__file__).parent
RESULTS = HERE / "results"
ARCHIVE = RESULTS / "archive"
PAPER = {  # docs/protocol.md, the paper's accuracies (1000 tests, 0.5 cut-off)
    "room": "A1 quadruped room: Disparity 82 %, VERF-PnP 98 %, VERF-Light 96 %",
    "terrain": "rocket ascent 0.2-8 km: Disparity 78 %, VERF-PnP 97 %, VERF-Light 85 %",
    "llff": "LLFF: Disparity 72 %, VERF-PnP 91 %, VERF-Light 93 %",
}


def load(name: str):
    p = RESULTS / name
    return json.loads(p.read_text()) if p.is_file() else None


def machine_line(m: dict) -> str:
    return f"{m['cpu']}, {m['cores']} cores, GPU: {m.get('gpu') or 'none'}"


table = markdown_table  # short name for the many tables below


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _faults_pooled(f: dict) -> list[str]:
    """Per method, over every source and every fault that still shows the scene: the false-accept rate of the faulted
    over-epsilon tests against the clean one, and the false accepts that only a fault made."""
    from faults import DOCUMENTED_LIMITS, NO_SCENE_FAULTS as no_scene  # benchmarks/faults.py, beside this script
    rows = []
    methods = sorted({m for v in f["per_source"].values() for m in v["summary"]["clean"]})
    for m in methods:
        clean_fa = clean_n = fa = n = only = avoided = 0
        for src, v in f["per_source"].items():
            for fault, per in v["summary"].items():
                s = per.get(m)
                if s is None or fault in no_scene or (src, fault) in DOCUMENTED_LIMITS:  # the tests the bar pools
                    continue
                if fault == "clean":
                    clean_fa, clean_n = clean_fa + s["false_accepts"], clean_n + s["n_over_epsilon"]
                else:
                    fa, n = fa + s["false_accepts"], n + s["n_over_epsilon"]
                    only, avoided = only + s["false_accepts_not_clean"], avoided + s["clean_false_accepts_not_here"]
        rows.append([m, f"{clean_fa} / {clean_n} ({pct(clean_fa / max(clean_n, 1))})",
                     f"{fa} / {n} ({pct(fa / max(n, 1))})", str(only), str(avoided)])
    return (["Pooled over the sources and every fault that still shows the scene, without the documented limit (the "
             "over-epsilon tests the bar pools), with the false accepts a fault made or avoided:", ""]
            + table(["method", "clean false accepts", "faulted false accepts", "made only under a fault",
                     "clean ones a fault avoided"], rows))


def round_two() -> list[str]:
    """This round's results: hardened monitors, fusion, faults, fuzzing, runs, splat maps, mutations."""
    out = ["# This round", ""]
    r = load("run_tables.json")
    if r is not None:
        out += ["## Scene tables with this round's monitors", "",
                "Sensor gate, forward-backward flow, resolution checks, verf-fused. "
                f"Command per row: `{r['command']}`. {r['note']}", ""]
        out += table(["scene, variant (tests)", "method", "accuracy", "AUROC", "ECE", "false accepts", "false rejects",
                      "coverage", "precision-coverage area"],
                     [[f"{run['scene']}, {run['variant']} ({ms['n']})", m, pct(ms["accuracy"]), f"{ms['auroc']:.3f}",
                       f"{ms['ece']:.3f}", pct(ms["false_accept_rate"]), pct(ms["false_reject_rate"]), pct(ms["coverage"]),
                       f"{ms['precision_coverage_auc']:.3f}"] for run in r["runs"] for m, ms in run["summary"].items()])
        out += [f"Machine: {machine_line(r['machine'])}.", ""]
    fe = load("fused_eval.json")
    if fe is not None:
        cal = fe["calibration"]
        out += ["## verf-fused: fitted on the built-in scenes, scored on scenes it never saw", "",
                f"Command: `{fe['command']}`  ", f"Machine: {machine_line(fe['machine'])}", "",
                f"Fitted on {', '.join(cal['fitted_on'])} ({cal['n_calibration']} tests; half fit the logistic model, "
                f"half set the conformal threshold {cal['conformal_threshold']:.4f} at alpha {cal['alpha']:g}).", ""]
        out += table(["run folder", "role", "tests", "accuracy", "AUROC", "ECE", "Brier", "false accepts (0.5)",
                      "false accepts (conformal)", "positives accepted (conformal)"],
                     [[name, r["role"], r["n"], pct(r["accuracy"]), f"{r['auroc']:.3f}", f"{r['ece']:.3f}",
                       f"{r['brier']:.3f}", pct(r["false_accept_rate"]), pct(r["conformal_false_accept_rate"]),
                       pct(r["conformal_accept_rate_of_positives"])] for name, r in fe["folders"].items()])
        out.append("")
        c = fe.get("ceiling")
        if c is not None:
            out += [f"How far any fusion of these features could go on the scored folders ({c['n']} tests; a "
                    f"diagnostic, not a result): a logistic model fitted on those very tests scores "
                    f"{pct(c['in_sample_logistic_accuracy'])}; an oracle that takes whichever of VERF-Light and "
                    f"VERF-PnP is right scores {pct(c['either_monitor_right'])} ({c['both_monitors_wrong']} tests where "
                    "both are wrong).", ""]
    f = load("faults.json")
    if f is not None:
        out += ["## Fault injection", "", f"Command: `{f['command']}`  ", f"Machine: {machine_line(f['machine'])}; "
                f"{f['n_tests_per_source']} protocol tests per source, each with every fault; wall time "
                f"{f['wall_seconds'] / 60:.0f} min.", "",
                "FAR: accepted while the error is at least epsilon, over those tests; for faults marked (any), the "
                "image no longer shows the true pose, so the figure is the accept rate over all tests. The bar: "
                + f.get("bar", "no fault raises the false-accept rate above the clean one, and (any) faults are never "
                        "accepted") + ".", ""]
        out += ["![faults](results/figures/faults.png)", ""]
        for src, v in f["per_source"].items():
            out += [f"### {src}", "", v["table_markdown"], ""]
            pooled = [[k.split("/", 1)[1], f"{b['false_accepts']} / {b['over_epsilon']} ({pct(b['rate'])})",
                       f"{pct(b['clean_rate'])} (upper 95 %: {pct(b['clean_upper_95'])})", "yes" if b["ok"] else "**no**"]
                      for k, b in v["bar"].items() if isinstance(b, dict) and k.startswith("pooled/")]
            if pooled:
                out += table(["method", "faulted false accepts (pooled)", "clean false-accept rate", "bar met"],
                             pooled) + [""]
            out += [f"Bar failures: {', '.join(f['bar_failures'][src]) or 'none'}", ""]
        if f.get("bar_over_sources"):
            out += ["The bar with every source pooled:", ""]
            out += table(["method", "faulted false accepts [95 %]", "clean false accepts", "bar met"],
                         [[k.split("/", 1)[1], f"{b['false_accepts']} / {b['over_epsilon']} ({pct(b['rate'])}) "
                           f"{_ci(b['rate_ci']) if b['rate_ci'] else ''}",
                           f"{b['clean_false_accepts']} / {b['clean_over_epsilon']} ({pct(b['clean_rate'])}; upper 95 %: "
                           f"{pct(b['clean_upper_95'])})",
                           "yes" if b["ok"] else "**no**"] for k, b in f["bar_over_sources"].items()]) + [""]
            out += [f"Bar failures, all sources: {', '.join(f['bar_failures'].get('all sources', [])) or 'none'}", ""]
        out += _faults_pooled(f) + [""]
        fo = f.get("fault_only_false_accepts")
        if fo is not None:
            out += ["False accepts under a fault that the clean frame of the same test did not make (FAR cells show "
                    "them as +k, and the clean false accepts a fault avoided as -k):", ""]
            out += table(["source", "fault", "method", "test", "error / epsilon", "confidence"],
                         [[r["source"].split(":")[1] if r["source"].startswith("llff:") else r["source"], r["fault"],
                           r["method"], r["test"], f"{r['error_over_epsilon']:.3f}", f"{r['confidence']:.2f}"]
                          for r in sorted(fo, key=lambda r: (r["source"], r["fault"], r["method"]))]) + [""]
    z = load("fuzz.json")
    if z is not None:
        c = z["counts"]
        out += ["## Fuzzing the public boundary", "", f"Command: `{z['command']}`  ",
                f"Machine: {machine_line(z['machine'])}; {z['seconds'] / 60:.0f} min; "
                f"{z['examples_total']} examples ({z['monitor_check_calls']} monitor checks), complete: {z['complete']}", ""]
        out += table(["untyped exceptions", "non-finite numbers in a verdict", "broken invariants",
                      "constant frames accepted", "CLI tracebacks"],
                     [[c["untyped_exceptions"], c["non_finite_verdicts"], c["invariant_violations"],
                       c["constant_frame_accepts"], c["cli_tracebacks"]]]) + [""]
        out += [f"CLI processes with an unexpected exit: {c.get('cli_bad_exit', 0)}. "
                + (f"Commit: {z['commit']}. " if z.get("commit") else "") + (z.get("note") or ""), ""]
    d = load("drift_runs.json")
    if d is not None and "profiles" in d:  # several seeds per profile: drift_runs_section
        out += drift_runs_section(d)
    elif d is not None:
        out += ["## Monitoring a run: built-in drift runs", "", f"Command: `{d['command']}`  ",
                f"Machine: {machine_line(d['machine'])}", ""]
        rows = []
        for name, run in d["runs"].items():
            sc = run["score"]
            spans = ", ".join(f"{b['first_frame']}-{b['last_frame']} ({b['peak_error_over_epsilon']:.2f} eps)"
                              for b in sc["bad_spans"])
            rows.append([name, run["frames"], spans, sc["detection_delay_frames"], sc["frames_to_clear"],
                         f"{sc['false_alarms_per_100_frames']:.1f}", sc["missed_spans"], sc["dropout"]["reported_blind"],
                         "passed" if run["bar"]["passed"] else "failed"])
        out += table(["run", "frames", "bad spans (peak error)", "detection delay", "frames to clear",
                      "false alarms per 100 frames under 0.8 eps", "missed", "dropout reported blind", "bar"], rows)
        out += ["", "![room-drift](results/figures/room-drift_timeline.png)", "",
                "![terrain-drift](results/figures/terrain-drift_timeline.png)", ""]
    g = load("gaussians_render.json")
    if g is not None:
        out += ["## Gaussian-splat maps", "", f"Render time, command: `{g['command']}`  ",
                *[f"Rows merged in by: `{mr['command']}` (load average {', '.join(f'{x:.1f}' for x in mr['load_average_at_start'])} "
                  f"at its start)  " for mr in g.get("merged_runs", [])],
                f"Machine: {machine_line(g['machine'])} (shared with other jobs while it ran)", ""]
        out += table(["Gaussians", "threads", "median (s)", "peak memory (MB)", "load average (1, 5, 15 min)"],
                     [[x["gaussians"], x["threads"], f"{x['median_s']:.2f}", f"{x['peak_rss_mb']:.0f}",
                       ", ".join(f"{v:.1f}" for v in x["load_average"]) if "load_average" in x else "-"]
                      for x in g["renders"]])
        v = g.get("verf_light_check_300k")
        if v:
            out += ["", f"A full VERF-Light check with {v['gaussians']} Gaussians: median {v['median_s']:.2f} s."]
        out += ["", "![render time](results/gaussians_render.png)", "",
                "The real files (INRIA `.ply`, web `.splat`) rendered from views around their centroid:", "",
                "![ply](results/gaussians_real_point_cloud_iter7000.png)", "", "![splat](results/gaussians_real_model.png)", ""]
        diag = {tag: load(f"gaussians/diagnose_{tag}.json") for tag in ("before", "after")}
        if all(diag.values()):
            out += ["### Why the converted splat maps checked worse, measured (benchmarks/studies/gaussians_diagnose.py)", "",
                    "At the scenes' true poses: dense DIS flow from the mesh-map render to the splat render at good "
                    "features (the mesh map's own flow to the sensor image beside it), photometric error, mean gradient, "
                    "and VERF-Light at the truth and at 0.7 epsilon from it (sensor images as in the protocol).", "",
                    f"Commands: `{diag['before']['command']}`; `{diag['after']['command']}`", ""]
            rows = []
            for tag, d in diag.items():
                for scene, r in d["scenes"].items():
                    sm = r["summary"]
                    mon = (r.get("monitors") or {}).get("summary", {}).get("splat", {})
                    lc = " / ".join(f"{mon[k]['light_correct'] * 100:.0f} %" for k in ("0eps", "0.7eps") if k in mon)
                    rot = mon.get("0eps", {}).get("light_est_rotation_deg", float("nan"))
                    vec = ", ".join(f"{x:+.2f}" for x in sm["mesh_to_splat_median_vec_px"])
                    rows.append([scene, tag, r["gaussians"], f"{sm['mesh_to_splat_median_mag_px']:.2f}", f"({vec})",
                                 f"{sm['splat_to_sensor_median_mag_px']:.2f}", f"{sm['mesh_to_sensor_median_mag_px']:.2f}",
                                 f"{sm['photometric_mae']:.3f}",
                                 f"{sm['grad_mean']['splat']:.2f} / {sm['grad_mean']['mesh']:.2f}", lc, f"{rot:.2f}"])
            out += table(["scene", "map", "Gaussians", "median flow mesh->splat (px)", "median vector (px)",
                          "splat->sensor (px)", "mesh->sensor (px)", "MAE", "grad splat / mesh",
                          "VERF-Light correct at 0 / 0.7 eps", "rotation found at truth (deg)"], rows)
            out.append("")
        for scene in ("room", "terrain"):
            t = load(f"gaussians/{scene}_splat_results.json")
            if t is None:
                continue
            for variant, vv in t["variants"].items():
                out += [f"### {scene} with the splat map ({t['source'].get('map', '')}), {variant}", "",
                        f"Command: `{t['command']}`", "", vv["table_markdown"], ""]
    mc = load("mutation_check.json")
    if mc is not None:
        sm = mc["summary"]
        out += ["## Mutation check", "", f"Command: `{mc['command']}` (complete: {mc['complete']})", "",
                f"Mutations killed by the new tests: {sm['new']['killed']} of {sm['new']['applied']}; by the tests "
                f"before this round: {sm['existing']['killed']} of {sm['existing']['applied']}.", ""]
        out += table(["mutation", "where", "killed (new tests)", "killed (earlier tests)"],
                     [[f"{m['name']}: {m['what']}", m["file"], m["new"]["killed"], m["existing"]["killed"]]
                      for m in mc["mutations"] if m.get("status") == "applied"])
        out.append("")
    lat = load("latency.json")
    if lat is not None and "own_work_in_dis_flows" in lat:
        out += ["## Latency as a ratio to one DIS flow", "", f"Command: `{lat['command']}`  ",
                f"Machine: {machine_line(lat['machine'])}", "",
                f"One bare DIS-medium flow in the same run: {lat['bare_dis_medium_flow']['median_ms']:.1f} ms (median).", ""]
        out += table(["method", "own work (median ms)", "in DIS flows"],
                     [[m, f"{lat['per_method'][m]['monitor']['median_ms']:.1f}", f"{ratio:.2f}"]
                      for m, ratio in lat["own_work_in_dis_flows"].items()])
        out.append("")
    return out if len(out) > 2 else []


def _med_range(sp: dict | None, fmt: str = "{:.1f}") -> str:
    """A figure's spread over seeds: 'median [min-max]' ('-' when no seed has it)."""
    if not sp or sp.get("median") is None:
        return "-"
    med, lo, hi = (fmt.format(sp[k]) for k in ("median", "min", "max"))
    return med if lo == hi else f"{med} [{lo}-{hi}]"


def drift_runs_section(d: dict) -> list[str]:
    """benchmarks/drift_runs.py: every drift profile over its seeds, median [min-max] of each figure, for the default
    decision (safe) and, from the same verdicts, 'any'."""
    out = ["## Monitoring a run: drift profiles over seeds", "", f"Command: `{d['command']}`  ",
           f"Machine: {machine_line(d['machine'])}; {d.get('wall_s', 0) / 60:.0f} min; seeds {d.get('seeds')}; "
           f"complete: {d.get('complete')}" + (f" ({d['stopped_early']})" if d.get("stopped_early") else ""), "",
           "Each cell: median [min-max] over the seeds. Detection delay: frames from the first frame of a span over "
           "epsilon to the alert (first span; all detected spans pooled); missed: spans over epsilon in which the alert "
           "never stood, summed over seeds. False alarms: alerts raised with the error under 0.8 epsilon, per 100 such "
           "frames. Blind: seconds in the blind state (10 Hz); 'unverifiable' frames are those nobody can verify "
           "(dropout, black or blurred frames, the bad-map stretch): the share of them blind (after the "
           "blind_after - 1 frames the blind rule needs) and how many were accepted.", ""]
    rows = []
    for name, p in d["profiles"].items():
        for rule in ("safe", "any"):
            a = p.get(rule)
            if not a:
                continue
            missed, spans = a["missed_of_spans"]
            rows.append([name if rule == "safe" else "", f"{p['frames']} x {len(p['seeds'])}", rule,
                         _med_range(a["detection_delay_first_span"], "{:.0f}")
                         + (" ({} of {} missed)".format(*a["first_span_missed_of_runs"])
                            if a.get("first_span_missed_of_runs", [0])[0] else ""),
                         _med_range(a["detection_delay_all_spans"], "{:.0f}"), f"{missed} / {spans}",
                         _med_range(a["false_alarms_per_100_frames"]), _med_range(a["accepted_over_epsilon"], "{:.0f}"),
                         _med_range(a["alert_percent_over_epsilon"], "{:.0f} %"), _med_range(a["blind_s"]),
                         _med_range(a["unverifiable_fraction_blind"], "{:.2f}"),
                         _med_range(a["unverifiable_accepted"], "{:.0f}")])
    out += table(["run", "frames x seeds", "decide by", "detection delay, first span", "all spans", "missed / spans",
                  "false alarms / 100 frames", "frames accepted over eps", "frames over eps with alert up",
                  "blind (s)", "unverifiable: share blind", "unverifiable: accepted"], rows) + [""]
    for name in d["profiles"]:
        if (RESULTS / "figures" / f"{name}_timeline.png").is_file():
            out += [f"![{name}, seed {d['seeds'][0]}](results/figures/{name}_timeline.png)", ""]
    return out


def mpi_check_time() -> list[str]:
    """Full VERF-Light / VERF-PnP checks with the MPI map, renders included, one thread (benchmarks/studies/mpi_check_time.py)."""
    r = load("mpi_check_time.json")
    if r is None:
        return []
    lb, la = r["loadavg_before"][0], r["loadavg_after"][0]
    out = ["## Checks with the learned MPI map, one thread", "", f"Command: `{r['command']}`  ",
           f"Machine: {machine_line(r['machine'])}; torch threads {r['torch_threads']}, OpenCV threads "
           f"{r['opencv_threads']}; 1-minute load average {lb:.2f} before, {la:.2f} after (2 cores)", "",
           f"Map `{r['map']}`: {r['map_planes']} planes, {r['map_color_groups']} colour groups, textures "
           f"{r['map_texture'][1]}x{r['map_texture'][0]}; {r['repeats']} protocol tests at the held-out views "
           f"{r['held_out_views']}, {r['image_size_hw'][1]}x{r['image_size_hw'][0]}.", ""]
    timed = [("render (`MPIMap.render`, CPU path)", r["render"]),
             ("render, torch reference path (`render_reference`)", r["render_reference"]),
             ("one bare DIS-medium flow", r["bare_dis_medium_flow"])]
    for m, x in r["per_method"].items():
        timed += [(f"{m}: full check", x["check"]), (f"{m}: of which renders", x["render_in_check"]),
                  (f"{m}: of which own work", x["own_work"])]
    out += table(["what", "median (ms)", "p95 (ms)"],
                 [[what, f"{st['median_ms']:.1f}", f"{st['p95_ms']:.1f}"] for what, st in timed])
    out += ["", f"Render speed-up over the torch path: {r['render_speedup']:.1f}x; largest pixel difference between the "
            f"two over these renders: {r['render_max_abs_diff_to_reference']:.1e}. A full check in DIS flows: "
            + ", ".join(f"{m} {x['check_in_dis_flows']:.1f}" for m, x in r["per_method"].items())
            + "; renders per check: " + ", ".join(f"{m} {x['renders_per_check']}" for m, x in r["per_method"].items())
            + ". The same checks on the torch path's renders: "
            + ", ".join(f"{m} the same accept decision in {s['same_accept']} of {s['tests']}, confidences within "
                        f"{s['max_abs_confidence_diff']:.4f}" for m, s in
                        ((m, x["same_checks_with_reference_render"]) for m, x in r["per_method"].items())) + ".", ""]
    return out



def _latency_cpu(lat: dict) -> list[str]:
    out: list[str] = []

    load_ba = lat.get("load_average_before_after")
    title = "with the cheaper flow setting (an option)" if "--fast-flow" in lat["command"] else "with the default flow"
    out += [f"## Monitor latency in CPU time, as a ratio to one DIS-medium flow, {title}", "", f"Command: `{lat['command']}`  ",
            f"Machine: {machine_line(lat['machine'])}; load average {load_ba[0][0]:.1f} before, {load_ba[1][0]:.1f} after" if load_ba else "",
            "", f"Flow settings: `{lat.get('flow_settings', '')}`", "",
            f"One bare DIS-medium flow in the same run: {lat['bare_dis_medium_flow_cpu']['median_ms']:.1f} ms CPU, "
            f"{lat['bare_dis_medium_flow']['median_ms']:.1f} ms wall (median). Own work is everything but rendering; CPU time "
            "of the checking thread is what a quiet machine's wall time would be, and a shared machine inflates it far less.", ""]
    rows = []
    for m, ratio in lat["own_work_cpu_in_dis_flows"].items():
        st, wall = lat["per_method"][m], lat["own_work_in_dis_flows"].get(m)
        rows.append([m, f"{st['monitor_cpu']['median_ms']:.1f}", f"{ratio:.2f}"]
                    + ([f"{st['monitor']['median_ms']:.1f}", f"{wall:.2f}"] if wall is not None else ["-", "-"]))
    out += table(["method", "own work, CPU (median ms)", "in DIS flows (CPU)", "own work, wall (median ms)",
                  "in DIS flows (wall)"], rows) + [""]
    return out


def round_three() -> list[str]:
    """Speed levers and the essential-matrix study (this round)."""
    out: list[str] = []
    for lat in (load("latency.json"), load("latency_fast_flow.json")):
        if lat is not None and "own_work_cpu_in_dis_flows" in lat:
            out += _latency_cpu(lat)
    levers = [(n, load(f"flow_levers_{n}.json")) for n in ("room", "terrain")]
    if any(r for _, r in levers):
        out += ["## DIS settings against exact flow", "", "Endpoint error at the good features the monitors track, against the "
                "flow the mesh map's depth gives (nearest-pixel depth, so the reference itself is off by a few tenths at "
                "depth edges); time is CPU time of one thread, best of three.", ""]
        for name, r in levers:
            if not r:
                continue
            out += [f"**{name}**: `{r['command']}`, load {r['load'][0]:.1f}", ""]
            out += table(["setting", "render->sensor ms", "median / p90 error px", "render->render ms",
                          "median / p90 error px"],
                         [[k, f"{v['sensor_ms']:.1f}", f"{v['sensor_err_median_px']:.3f} / {v['sensor_err_p90_px']:.2f}",
                           f"{v['render_ms']:.1f}", f"{v['render_err_median_px']:.3f} / {v['render_err_p90_px']:.2f}"]
                          for k, v in r["table"].items()])
            out.append("")
    for ab_file in sorted(RESULTS.glob("flow_settings_ab*.json")):
        out += flow_settings_ab(json.loads(ab_file.read_text()), ab_file.stem)
    es = [(n, load(f"essential_study_{n}.json")) for n in ("room", "fern", "room_rotation_test", "fern_rotation_test",
                                                           "fern_depth_rotation")]
    if any(r for _, r in es):
        out += ["## VERF-Light's essential matrix, estimated several ways", "",
                "Each test's observation is made once; VERF-Light then decides with each setting of the essential-matrix "
                "estimate, and with the true E (the paper's study). Direction error: of the test render, on tests with an "
                "error above half epsilon.", ""]
        for name, r in es:
            if not r:
                continue
            out += [f"**{name}**, {len(r['rows'])} tests: `{r['command']}`" + (f" ({r['note']})" if r.get("note") else ""), ""]
            out += table(["setting", "accuracy", "coverage", "false accepts", "false rejects", "median direction error"],
                         [[k, f"{100 * v['accuracy']:.1f} %", f"{100 * v['coverage']:.1f} %", v["fp"], v["fn"],
                           "-" if v["dir_err_median_deg"] is None else f"{v['dir_err_median_deg']:.2f} deg"]
                          for k, v in r["summary"].items()]) + [""]
    return out


def flow_settings_ab(ab: dict, name: str) -> list[str]:
    """One paired A/B of flow settings (benchmarks/studies/flow_settings_ab.py collect)."""
    out: list[str] = []
    if ab:
        out += [f"## Flow settings A/B (paired tests): {name}", "",
                f"Command: `{ab['command']}`", "", ab.get("note") or "Runs: `benchmarks/studies/flow_settings_ab.py run ...`.", ""]
        out += [f"- **{k}**: {v}" for k, v in ab["settings"].items()] + [""]
        settings = [k for k in ab["settings"] if any(k in ms for vs in ab["table"].values() for m in vs.values() for ms in m.values())]
        out += table(["source", "variant", "method", *settings],
                     [[source, variant, m, *(f"{100 * st[k]['accuracy']:.1f} %" if k in st else "-" for k in settings)]
                      for source, vs in ab["table"].items() for variant, ms in vs.items() for m, st in ms.items()])
        out.append("")
        for k in settings[1:]:
            f = [x for x in ab["flips"] if x["setting"] == k]
            if f:
                near = sum(abs(x["error_over_epsilon"] - 1.0) <= 0.05 for x in f)
                out.append(f"- {k} against base: {len(f)} answers changed ({sum(x['now_right'] for x in f)} now right), "
                           f"{near} of them on tests within 5 % of epsilon; the others at "
                           + ", ".join(f"{x['error_over_epsilon']:.2f}" for x in f if abs(x["error_over_epsilon"] - 1.0) > 0.05)
                           + " epsilon.")
        out.append("")
        if ab.get("pnp_offset_bias"):
            out += ["VERF-PnP's offset, " + ab["pnp_offset_bias_definition"] + ":", ""]
            out += table(["run", "variant", "median relative error", "near epsilon", "median absolute relative error"],
                         [[run, variant, f"{100 * b['median_relative_error']:+.2f} %",
                           f"{100 * b['median_relative_error_near_epsilon']:+.2f} % ({b['n_near']})",
                           f"{100 * b['median_abs_relative_error']:.2f} %"]
                          for run, vs in sorted(ab["pnp_offset_bias"].items()) for variant, b in vs.items()])
            out.append("")
    return out


def round_four() -> list[str]:
    """Where VERF-PnP's offset bias comes from, and the map settings chosen on the validation split."""
    out: list[str] = []
    runs = [(name, r) for name, r in (
        ("the paper's pair, 2 epsilon to the right", load("pnp_bias_fern_right.json")),
        ("the paper's pair, with the map's own render at the true pose as the sensor image",
         load("pnp_bias_fern_right_render.json")),
        ("partner 1 epsilon along the offset", load("pnp_bias_fern_b1.json")),
        ("partner 2 epsilon along the offset (default)", load("pnp_bias_fern.json"))) if r]
    if runs:
        out += ["## VERF-PnP's offset bias: the PnP pose, its rotation, and where the stereo partner is", "",
                "Median relative error of the offset length (estimated - true) / true, on tests with an error above "
                "0.3 epsilon; 'true rotation' solves only the translation, from the same 3-D points and PnP inliers, "
                "with the rotation fixed to the true one. The parallax slope is the median share of the depth-dependent "
                "sensor flow, predicted from the triangulated points and the true pose, that the measured flow shows "
                "(1: none smoothed away).", ""]
        for title, pb in runs:
            out += [f"**{title}**: `{pb['command']}`  ", f"Machine: {machine_line(pb['machine'])}", ""]
            rows = []
            for variant, v in pb["variants"].items():
                for name in ("pnp", "true-rotation"):
                    b = v[name]
                    if not b.get("n"):
                        continue
                    near = b["median_relative_error_near_epsilon"]
                    rows.append([variant, "PnP pose" if name == "pnp" else "true rotation",
                                 f"{100 * b['median_relative_error']:+.2f} %",
                                 ("-" if near is None else f"{100 * near:+.2f} %") + f" ({b['n_near']})",
                                 f"{100 * b['median_abs_relative_error']:.2f} %"])
                slope = v.get("parallax_slope_median")
                rows.append([variant, f"(median rotation error of the PnP pose: {v['pnp_rotation_error_deg_median']:.3f} deg"
                             + ("" if slope is None else f"; parallax slope {slope:.3f}") + ")", "", "", ""])
            out += table(["variant", "offset from", "median", "median, 0.8-1.2 epsilon (tests)", "median absolute"], rows)
            out.append("")
    dg = load("detail_gate.json")
    if dg:
        out += ["## The detail gate on the evaluation's clean frames", "", f"Command: `{dg['command']}`  ",
                f"Machine: {machine_line(dg['machine'])}", "",
                f"Fine detail of the sensor image over that of the render at the estimate, for exactly the tests of each "
                f"evaluation table (both variants); the gate refuses a frame below {dg['bound']:g}.", ""]
        out += table(["source", "tests", "min", "1st percentile", "median", "below the bound"],
                     [[k, v["tests"], f"{v['min']:.2f}", f"{v['p1']:.2f}", f"{v['median']:.2f}", v["below_bound"]]
                      for k, v in dg["sources"].items()]) + [""]
    ms = load("mpi_settings.json")
    if ms:
        out += ["## The learned map's settings, chosen on the validation split", "", f"Command: `{ms['command']}`"
                + (f", then `--rescore` ({ms['rescored']})" if ms.get('rescored') else "") + "  ",
                f"Machine: {machine_line(ms['machine'])}; {ms['protocol']}; {ms['steps']} steps per candidate; a change "
                f"is chosen only when its mean gain over the defaults across the scenes is at least {ms.get('margin_db', 0.1):g} dB.", ""]
        rows = []
        for name, sc in ms["scenes"].items():
            rows += [[name, cand, f"{r['validation_psnr']:.2f} dB"] for cand, r in sc["candidates"].items()]
            rows.append([name, f"**chosen: {sc.get('chosen', sc.get('best'))}** (best {sc.get('best')})", ""])
        out += table(["scene", "candidate", "validation PSNR"], rows)
        if ms.get("mean_gain_over_default_db"):
            out += ["", "Mean gain over the defaults across the scenes: " + ", ".join(
                f"{k} {v:+.2f} dB" for k, v in ms["mean_gain_over_default_db"].items()) + f". **Chosen: {ms['chosen']}.**"]
        out.append("")
    return out


ARCHIVE_NOTES = {  # file stem (prefix) -> what it measured, one line
    "altitude": "altitude experiment on terrain: accept rate at a fixed 15 m error, by altitude",
    "detail_gate": "the detail gate's statistic on the evaluation's clean frames",
    "drift_runs": "built-in drift runs (room-drift, terrain-drift), one seed",
    "drift_runs_r8": "round 8's drift runs, 6 profiles x 3 seeds, no false alarm; not rerun in round 9 (whose default "
                     "path gave bad_maps.json's figures unchanged)",
    "lever_map_depth_ab_r9": "round 9's paired A/B of the map's depth between renders (not kept: 34 of 80 cells "
                             "fail); not rerun: the threads lever since leaves every verdict as it was (lever_threads_ab_r10.json)",
    "lever_threads_ab_r10": "round 10's paired A/B of the two-cores lever (verf.parallel): 0 of 3,200 tests with a "
                            "different verdict; not rerun in round 11, whose gate bound changes verdicts on purpose "
                            "(gate_pnp_inliers_ab_r11.json)",
    "gate_pnp_inliers_ab_r11": "round 11's paired A/B of the gate's bound on the map-depth pose's inlier fraction "
                               "(seed 0); not rerun in round 16: the code it compared against is gone, and VERF-PnP's "
                               "second pass changed the verdicts of both arms",
    "mutation_check_r8": "round 8's mutation check, 145 of 145 mutants killed; not rerun in round 9 (4 mutants of its "
                         "new code are listed in benchmarks/mutation_check.py)",
    "essential_study": "VERF-Light's essential matrix estimated several ways",
    "faults": "round 6's fault injection (60 tests per source, the strict bar); rerun in round 12 (faults.json)",
    "flow_backends": "dense flow backends: accuracy and time",
    "flow_levers": "DIS settings against the exact flow of the mesh map",
    "flow_settings_ab": "paired A/B of flow settings (200-test evaluate folders)",
    "fused_eval": "verf-fused fitted on the built-in scenes, scored on LLFF",
    "fuzz": "fuzzing of the public boundary (monitors, readers, CLI)",
    "gaussian_fit_r16": "the CPU-fitted Gaussian maps (fox, fern, horns, room; fitted in rounds 14-15) and round 16's "
                        "evaluation of them at its final code; archived because the fits ran on the dataset readers "
                        "before round 16 moved --data.stride into them: fit the maps again to make it current",
    "gaussians/diagnose": "why converted splat maps checked worse than the mesh map (diagnosis)",
    "gaussians/room_splat": "room scene tables with a Gaussian-splat map",
    "gaussians/terrain_splat": "terrain scene tables with a Gaussian-splat map",
    "gaussians_render": "Gaussian-splat render time against the number of Gaussians",
    "geometry_solvers": "relative-pose and PnP solvers: accuracy and time",
    "latency": "latency of one check, per stage",
    "llff_": "LLFF evaluation tables with learned MPI maps",
    "map_quality": "learned MPI maps on LLFF: held-out PSNR, fit and render time",
    "map_render_time": "MPI map render time on a quiet machine",
    "mesh_render_time": "mesh map render time",
    "mpi_check_time": "full checks with the MPI map, one thread",
    "mpi_settings": "MPI fit settings chosen on the validation split",
    "mutation_check": "mutation check of the test suite",
    "pnp_bias": "where VERF-PnP's offset bias comes from (LLFF fern)",
    "pnp_refine_r15": "round 15's paired A/B of VERF-PnP's second pass (pass 1 and pass 2 from one check, seed 1, "
                      "6 sources): false accepts at the 0.5 cut-off 27 -> 12, offsets near epsilon no longer short; "
                      "adopted in round 16, whose other changes (readers, shared frames) it did not run on",
    "run_tables": "scene tables with the round-6 monitors",
    "scene_": "built-in scene tables (before the sensor gate)",
}


def _archive_note(rel: str) -> str:
    best = max((k for k in ARCHIVE_NOTES if rel.startswith(k)), key=len, default=None)
    return ARCHIVE_NOTES[best] if best else "archived result"


def _last_written(rel: str) -> str | None:
    """The commit that last wrote the file (before it was archived), from git history; None outside a checkout."""
    try:
        r = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--diff-filter=AM", "--format=%h, %ad", "--date=short",
                            "--", f"benchmarks/results/{rel}", f"benchmarks/results/archive/{rel}"],
                           capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None


def archive_section() -> list[str]:
    """Archived files, one line each: never current evidence."""
    files = sorted(ARCHIVE.rglob("*.json")) if ARCHIVE.is_dir() else []
    if not files:
        return []
    out = ["# Archive: results measured on earlier code (not current evidence)", "",
           "These files predate the provenance record (or were measured on code that has changed since). They are "
           "kept for their history, in `benchmarks/results/archive/`; their numbers are not evidence about the current "
           "code and appear nowhere above.", ""]
    rows = []
    for p in files:
        rel = p.relative_to(ARCHIVE).as_posix()
        try:
            d = json.loads(p.read_text())
        except ValueError:
            d = {}
        recorded = (d.get("provenance") or {}).get("commit_short") or d.get("commit")
        written = _last_written(rel)
        rows.append([f"`{rel}`", f"`{str(recorded)[:10]}`" if recorded else "none",
                     written or "-", _archive_note(rel)])
    out += table(["file", "recorded commit", "last written (git)", "what it measured"], rows) + [""]
    return out


def provenance_section() -> list[str]:
    """Which code each current results file was measured on, and whether its sources have changed since."""
    files = sorted(p for p in RESULTS.rglob("*.json") if ARCHIVE not in p.parents)
    if not files:
        return ["No current results: every results file was measured on earlier code and is archived (last "
                "section). Fresh files, stamped with the code they ran on, are written by the benchmarks.", ""]
    stale = {pr.path: pr for pr in check_results(RESULTS)}
    rows = []
    for p in files:
        rel = p.relative_to(REPO).as_posix() if REPO in p.parents else str(p)
        prov = (json.loads(p.read_text()).get("provenance") or {})
        state = stale[rel].kind if rel in stale else "current"
        rows.append([f"`{p.relative_to(RESULTS).as_posix()}`", f"`{prov.get('commit_short')}`" if prov.get("commit_short") else "-",
                     "yes" if prov.get("sources_dirty") else "no" if prov else "-", state])
    return (["## The code behind each results file", "",
             "'current': the sources the file depends on are unchanged since it was written "
             "(`python benchmarks/summarise.py --check`).", ""]
            + table(["file", "commit", "uncommitted sources", "state"], rows) + [""])


def check(results: Path = RESULTS, root: Path = REPO) -> int:
    """Print every stale results file and every one without provenance; 1 if any."""
    problems = check_results(results, root)
    for pr in problems:
        print(pr)
    readme = root / "README.md"
    if results == RESULTS and readme.is_file() and README_START in readme.read_text():
        shown = readme.read_text().split(README_START, 1)[1].split(README_END, 1)[0].strip("\n")
        if shown != "\n".join(readme_table()):
            print("README.md: its results table differs from benchmarks/results/bad_maps.json; run "
                  "python benchmarks/summarise.py")
            problems.append("README")
    n = len(list(p for p in results.rglob("*.json") if "archive" not in p.relative_to(results).parts[:-1]))
    if problems:
        print(f"{len(problems)} problem(s) in {n} results file(s) under {results}: regenerate them with the commands "
              "they record, in the order benchmarks/REGENERATE.md gives, or move them to results/archive/", file=sys.stderr)
        return 1
    print(f"{n} results file(s) under {results}: all current")
    return 0


TEST_SCENES = ("horns", "flower")
"""docs/protocol.md: LLFF horns and flower, held-out views, are test scenes (run once per round, never to choose)."""


def _ci(ci) -> str:
    return "n/a" if not ci or ci[0] is None else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def map_reliability_sections() -> list[str]:
    """The map-reliability bounds (map_reliability.json) and every monitor on good and bad maps (bad_maps.json)."""
    out = []
    mr = load("map_reliability.json")
    if mr:
        b = mr["chosen_bounds"]
        out += ["## Map reliability: the gate's bounds, chosen on development sources (seed 1)", "",
                f"Command: `{mr['command']}`", "",
                "Bounds chosen: " + ", ".join(f"{k} >= {v:g}" if v is not None else f"{k}: not checked"
                                              for k, v in b.items())
                + f". On the good maps they refuse {mr['good_map_verified_tests_lost']} of "
                  f"{mr['good_map_verified_tests']} verified tests; {mr.get('bad_map_false_accepts_left')} false accepts "
                  "are left on the bad maps (VERF-PnP, VERF-Light, verf-fused together), "
                  f"{mr.get('bad_map_accepts_at_1.25_left', 'n/a')} of them at 1.25 epsilon or more.", ""]
        rows = []
        for r in mr["sources"]:
            for m in ("verf-pnp", "verf-light", "verf-fused"):
                be, af = r[f"{m}.before"], r[f"{m}.after"]
                from verf.evaluation.metrics import wilson

                n = r["tests"]
                acc_ci = [_ci(wilson(round(q["accuracy"] * n), n)) for q in (be, af)]
                rows.append([f"{r['source']} ({r['kind']} map), {r['variant']}", m, r["refused_by_gate"],
                             f"{pct(be['accuracy'])} {acc_ci[0]} -> {pct(af['accuracy'])} {acc_ci[1]}",
                             f"{pct(be['false_accept_rate'])} {_ci(be['false_accept_rate_ci'])} -> "
                             f"{pct(af['false_accept_rate'])} {_ci(af['false_accept_rate_ci'])}",
                             f"{be['accepted_at_1.25']} -> {af['accepted_at_1.25']}",
                             f"{pct(be['coverage'])} -> {pct(af['coverage'])}"])
        out += table(["source, variant", "method", "refused by the gate", "accuracy [95 %]", "false-accept rate [95 %]",
                      "accepted at >= 1.25 epsilon", "coverage"], rows) + [""]
    bm = load("bad_maps.json")
    if bm:
        out += ["## Every monitor on good and bad maps (seed 0, with the reliability gate)", "",
                f"Command: `{bm['command']}`  ", f"Note: {bm['note']}. Intervals are Wilson 95 %. Rows marked "
                "*test* are test scenes (docs/protocol.md); all others are development sources.", ""]
        for variant in ("translation", "rotation"):
            rows = []
            for src in bm["sources"]:
                if variant not in src["variants"]:
                    continue
                name = src["source"] + (" *test*" if src["source"] in TEST_SCENES else "")
                for m, q in src["variants"][variant].items():
                    bands = q["bands"]
                    rows.append([f"{name} ({src['kind']}, {src['heldout_psnr']:.1f} dB)", m, q["tests"],
                                 f"{pct(q['accuracy'])} {_ci(q['accuracy_ci'])}",
                                 f"{pct(q['false_accept_rate'])} {_ci(q['false_accept_rate_ci'])}",
                                 pct(q["coverage"]),
                                 *(f"{v['accepted']} of {v['tests']}" for v in bands.values()),
                                 "none" if q["worst_accepted"] is None else f"{q['worst_accepted']:.2f}"])
            if rows:
                out += [f"### {variant}", ""]
                out += table(["source (map, held-out PSNR)", "method", "tests", "accuracy [95 %]",
                              "false-accept rate [95 %]", "coverage", "accepted at 1-1.1 eps", "1.1-1.25 eps",
                              ">= 1.25 eps", "largest error accepted (eps)"], rows) + [""]
        if (RESULTS / "figures" / "bad_maps.png").is_file():
            out += ["![false-accept rate and coverage against held-out PSNR](results/figures/bad_maps.png)", ""]
    return out


README = REPO / "README.md"
README_START = "<!-- RESULTS TABLE: written by benchmarks/summarise.py from benchmarks/results/bad_maps.json -->"
README_END = "<!-- END RESULTS TABLE -->"


def _eps(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def pnp_refine_section() -> list[str]:
    """benchmarks/pnp_refine.py: VERF-PnP's offset measured again from its corrected pose near epsilon (a probe)."""
    r = load("pnp_refine.json")
    if r is None:
        return []
    out = ["## Probe: VERF-PnP measured a second time, from its corrected pose", "", f"Command: `{r['command']}`  ",
           f"Machine: {machine_line(r['machine'])}; wall time {r['wall_s'] / 60:.0f} min  ", f"What: {r['what']}.", ""]
    rows = []
    for src, e in r["sources"].items():
        for var, v in e["variants"].items():
            near = v["offset_over_truth_median_0.8_1.2_eps"]
            ratio = "-" if near["pass 1"] is None else f"{near['pass 1']:.3f} -> {near['pass 2']:.3f}"
            for rule, cell in ((k, v[k]) for k in v if isinstance(v.get(k), dict) and "mcnemar" in v[k]):
                a, b = cell["pass 1"], cell["pass 2"]
                rows.append([src, var, rule, f"{pct(a['accuracy'])} -> {pct(b['accuracy'])}",
                             f"{a['false_accepts']} -> {b['false_accepts']} of {a['over_epsilon']}",
                             f"{_eps(a['worst_accepted'])} -> {_eps(b['worst_accepted'])}",
                             f"{cell['mcnemar']['p_value']:.3f}", f"{v['pass_2_ran']} of {v['tests']}", ratio])
    out += table(["source", "variant", "rule", "accuracy, pass 1 -> 2", "false accepts", "worst accepted (epsilon)",
                  "McNemar p", "pass 2 ran", "offset / truth near epsilon"], rows) + [""]
    return out


def speed_sections() -> list[str]:
    """The time of a whole check against one DIS flow (check_time.json), and the A/B of each speed lever."""
    out = []
    ct = load("check_time.json")
    if ct:
        flow = ct["dis_medium_flow_ms"]["median_ms"]
        out += ["## Time of one check, renders included (504x378, both cores)", "",
                f"Command: `{ct['command']}`  ", f"Machine: {machine_line(ct['machine'])}; one DIS-medium flow: "
                f"{flow:.1f} ms median in the same run; load average before {ct['load_before'][0]:.2f}", ""]
        rows = []
        for name, r in ct["maps"].items():
            for k, st in r.items():
                if isinstance(st, dict) and "median_ms" in st:
                    rows.append([name, k, f"{st['median_ms']:.0f}", f"{st['p95_ms']:.0f}", f"{st['in_flows']:.1f}"])
        out += table(["map", "what", "median (ms)", "p95 (ms)", "in DIS flows"], rows) + [""]
        stages = [[name, *(f"{r[k][x]:.0f}" for x in ("render", "flow", "geometry", "total"))]
                  for name, r in ct["maps"].items() for k in r if k.endswith("stages, median ms")]
        if stages:
            out += ["verf-fused-safe's own stage times (median ms):", ""]
            out += table(["map", "render", "flow", "geometry", "total"], stages) + [""]
    for path in sorted(RESULTS.glob("*_ab.json")):  # benchmarks/lever_ab.py's paired A/Bs at the current code
        out += _lever_section(load(path.name), f"{path.stem} (benchmarks/lever_ab.py)")
    return out


def _lever_section(ab: dict, title: str) -> list[str]:
    """One speed lever's paired A/B (benchmarks/lever_ab.py collect); older files name the arms flow and map-depth."""
    def field(c, stem, arm):
        return c.get(f"{stem}_{arm}", c.get(f"{stem}_{'flow' if arm == 'a' else 'map_depth'}"))

    differing = ab.get("tests_with_a_different_verdict")
    n_diff = None if differing is None else sum(n for d in differing.values() for n in d.values())
    out = [f"## Paired A/B: {title}", "", f"Change: {ab['lever']}  ", f"Rule: {ab['rule']}  ",
           f"Result: **{'kept' if ab['kept'] else 'not kept'}** ({len(ab['failing_cells'])} of {len(ab['cells'])} "
           "cells fail)" + ("" if n_diff is None else f"; tests whose verdict differs in any field: {n_diff}"), ""]
    out += table(["source", "variant", "method", "A", "B", "difference (points)", "McNemar p", "false accepts (A, B)",
                  "held to the rule"],
                 [[c["source"], c["variant"], c["method"], pct(field(c, "accuracy", "a")), pct(field(c, "accuracy", "b")),
                   f"{c['difference_points']:+.1f}", f"{c['p_value']:.3f}",
                   f"{field(c, 'false_accepts', 'a')}, {field(c, 'false_accepts', 'b')}",
                   "yes" if c.get("held_to_rule", True) else "no (meant to change)"] for c in ab["cells"]]) + [""]
    bias = ab.get("pnp_offset_bias") or {}

    def b(x):
        return "-" if x is None else f"{100 * x:+.1f} %"

    rows = [[src, k, b(v["median"]), b(v["median_near_epsilon"])] for src, d in bias.items() for k, v in d.items()]
    if rows:
        out += [f"VERF-PnP offset bias: {ab['pnp_offset_bias_definition']}", ""]
        out += table(["source", "variant, arm", "median", "median within 0.8-1.2 epsilon"], rows) + [""]
    return out


def map_fit_sections() -> list[str]:
    """The Gaussian maps fitted on the CPU (gaussian_fit.json) and the map fused from an RGB-D run (rgbd_maps.json)."""
    out = []
    g = load("gaussian_fit.json")
    if g:
        out += ["## 3D Gaussian maps fitted on the CPU (`verf map-fit`)", "", f"Command: `{g['command']}`  ",
                f"Machine: {machine_line(g['machine'])}", ""]
        out += table(["capture", "command", "wall time", "steps", "Gaussians", "held-out PSNR (mean)", "image size"],
                     [[n, f"`{f['command']}`", f"{f['wall_s'] / 60:.1f} min", str(f["steps"]), f"{f['n_gaussians']:,}",
                       f"{f['heldout_psnr_db_mean']:.2f} dB" + (f" (MPI: {f['mpi']['heldout_psnr_db_mean']:.2f} dB)"
                                                               if "mpi" in f else ""),
                       "x".join(map(str, f["image_size"]))] for n, f in g["fits"].items()]) + [""]
        for n, f in g["fits"].items():
            for variant, v in (f.get("evaluate") or {}).items():
                if v.get("table_markdown"):
                    out += [f"### {n}, {variant}: `verf evaluate` with the Gaussian map, held-out views", "",
                            v["table_markdown"], ""]
            for variant, ms in ((f.get("vs_mpi") or {}).get("tables") or {}).items():
                out += [f"### {n}, {variant}: Gaussian map against the MPI on the same tests", ""]
                out += table(["method", "Gaussians", "MPI", "difference (points)", "McNemar p"],
                             [[m, pct(c["gaussians_accuracy"]), pct(c["mpi_accuracy"]), f"{c['difference_points']:+.1f}",
                               f"{c['p_value']:.3f}"] for m, c in ms.items()]) + [""]
    r = load("rgbd_maps.json")
    if r:
        mf = r["map_fit"]
        refine = mf.get("refine") or {}
        refined = (f" (of it, the refinement against the photos: {refine['steps']} steps in {refine['seconds']:.0f} s, "
                   f"held-out PSNR {refine['heldout_psnr_before']:.1f} -> {refine['heldout_psnr_after']:.1f} dB)"
                   if refine.get("ran") else "")
        out += ["## A map fused from an RGB-D run (`verf map-fit` on a TUM RGB-D folder)", "", f"What: {r['what']}  ",
                *([f"Command: `{r['command']}`  "] if r.get("command") else []),
                f"Fitted in {mf['seconds_total']:.0f} s{refined}, {mf['n_gaussians']:,} Gaussians, held-out PSNR "
                f"{r['map_check']['heldout_psnr_db_mean']:.1f} dB", "", r["evaluate"]["table_markdown"], ""]
    return out


def readme_table() -> list[str]:
    """The README's one table: every verf monitor's accuracy and verf-fused-safe's false accepts, per source."""
    bm = load("bad_maps.json")
    if not bm:
        return ["(no current results: run benchmarks/bad_maps.py)"]
    rows = []
    for src in sorted(bm["sources"], key=lambda x: (x["kind"] != "good", x["source"])):
        for variant in ("translation",):  # the rotation variant: benchmarks/RESULTS.md
            q = src["variants"].get(variant)
            if not q:
                continue
            safe = q["verf-fused-safe"]
            worst = [q[m]["worst_accepted"] for m in ("verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")
                     if q[m]["worst_accepted"] is not None]
            name = src["source"] + (" *test*" if src["source"] in TEST_SCENES else "")
            kind = "short-fit" if src["source"].endswith("-short") else src["kind"]  # meant as bad; see its row
            rows.append([f"{name}, {kind} map ({src['heldout_psnr']:.1f} dB)",
                         *(f"{100 * q[m]['accuracy']:.1f} {_ci(q[m]['accuracy_ci'])}" for m in
                           ("verf-pnp", "verf-light", "verf-fused", "verf-fused-safe")),
                         f"{100 * safe['false_accept_rate']:.1f} {_ci(safe['false_accept_rate_ci'])}",
                         f"{100 * safe['coverage']:.0f}", f"{max(worst):.2f}" if worst else "none"])
    n = bm["sources"][0]["variants"]["translation"]["verf-pnp"]["tests"] if bm["sources"] else 0
    return ([f"Accuracy in %, [Wilson 95 % interval], {n} tests per row, translation variant, seed 0 "
             "(`benchmarks/bad_maps.py`; the rotation variant and every other metric in "
             "[benchmarks/RESULTS.md](benchmarks/RESULTS.md)):", ""]
            + table(["source (map, its PSNR against the photos)", "VERF-PnP", "VERF-Light", "verf-fused",
                     "verf-fused-safe", "safe: false accepts %", "safe: coverage %",
                     "largest error any of the four accepted (epsilon)"], rows))


def write_readme_table(readme: Path = README) -> None:
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(head + README_START + "\n" + "\n".join(readme_table()) + "\n" + README_END + tail)


def main() -> None:
    out = ["# Benchmark results", "",
           "Generated by `benchmarks/summarise.py` from the JSON files beside it; each section names the command "
           "that produced its file and the machine it ran on.", ""]
    out += provenance_section()
    out += map_reliability_sections()
    out += pnp_refine_section()
    out += speed_sections()
    out += map_fit_sections()
    for scene in ("room", "room-far", "terrain"):
        r = load(f"scene_{scene}.json")
        if r is None:
            continue
        out += [f"## Scene `{scene}`", "", f"Command: `{r['command']}`  ", f"Machine: {machine_line(r['machine'])}; "
                f"wall time {r['wall_seconds'] / 60:.0f} min", ""]
        base = scene.split("-")[0]
        if base in PAPER and scene == base:
            out += [f"The paper ({PAPER[base]}).", ""]
        for var, v in r["variants"].items():
            out += [f"### {var}", "", v["table_markdown"], ""]
            for fig in (f"{scene}_confidence_{var}.png", f"{scene}_pnp_correction_{var}.png"):
                if (RESULTS / "figures" / fig).is_file():
                    out += [f"![{fig}](results/figures/{fig})", ""]
            s = v["summary"]
            notes = []
            for m, ms in s.items():
                if "offset_relative_error_median" in ms:
                    notes.append(f"VERF-PnP offset: median relative error {100 * ms['offset_relative_error_median']:.1f} %; "
                                 f"correction: median error {ms['error_before_median']:.3g} -> {ms['corrected_error_median']:.3g} "
                                 f"({100 * ms['corrected_closer_fraction']:.1f} % of tests closer)")
                if m == "verf-light" and "direction_error_deg_median" in ms:
                    notes.append(f"VERF-Light direction: median error {ms['direction_error_deg_median']:.2f} deg")
            out += [f"- {n}" for n in notes] + [""]
    alt = load("altitude.json")
    if alt:
        out += ["## Altitude experiment (terrain, fixed 15 m error, epsilon 40 m)", "", f"Command: `{alt['command']}`  ",
                f"Machine: {machine_line(alt['machine'])}", "", "Fraction accepted (all estimates are correct):", ""]
        by_alt = alt["accept_rate_by_altitude"]
        out += table(["method", *next(iter(by_alt.values())).keys()],
                     [[m, *(f"{100 * x:.0f} %" for x in s.values())] for m, s in by_alt.items()])
        out += ["", "![altitude](results/altitude.png)", ""]
    lat = load("latency.json")
    if lat:
        out += ["## Latency (one check at 504x378, default flow)", "", f"Command: `{lat['command']}`  ",
                f"Machine: {machine_line(lat['machine'])}, OpenCV threads {lat['opencv_threads']}", ""]
        out += table(["method", "stage", "median (ms)", "p95 (ms)"],
                     [[m, k, f"{s['median_ms']:.1f}", f"{s['p95_ms']:.1f}"]
                      for m, st in lat["per_method"].items() for k, s in st.items()])
        out += ["", "'monitor' is everything but map rendering (target: at most 60 ms per check).", ""]
    for name, title in (("flow_backends.json", "Flow backends"), ("geometry_solvers.json", "Geometry solvers")):
        r = load(name)
        if r:
            out += [f"## {title}", "", f"Command: `{r['command']}`  ", f"Machine: {machine_line(r['machine'])}  ",
                    f"Setup: {r['setup']}", "", "```json", json.dumps(r["results"], indent=2), "```", ""]
    mq = load("map_quality.json")
    if mq:
        rt = load("map_render_time.json")
        out += ["## Learned maps (MPI) on LLFF, held-out views (index % 8 == 0)", "", f"Command: `python benchmarks/{mq['command']}`  ",
                f"Machine: {mq['machine']['cpu']}, torch threads {mq['machine']['torch_threads']}, device {mq['machine']['device']}", ""]
        out += table(["scene", "views (train)", "fit", "held-out PSNR", "render (fit run)", "render (quiet)",
                      "flow photo->render median", "p90"],
                     [[name, f"{v['views']} ({v['train_views']})", f"{v['fit_s'] / 60:.1f} min", f"{v['heldout_psnr']:.2f} dB",
                       f"{v['render_s_median']:.2f} s",
                       f"{rt['render'][name]['median_s']:.2f} s" if rt and name in rt["render"] else "-",
                       f"{v['flow_px_median']:.2f} px", f"{v['flow_px_p90']:.2f} px"] for name, v in mq["scenes"].items()])
        out += ["", f"Mean held-out PSNR: {mq['mean_heldout_psnr']:.2f} dB. 'render (fit run)' was timed while other benchmark "
                "jobs shared the two cores; 'render (quiet)' is `benchmarks/studies/map_render_time.py`." if rt else "", ""]
    for name in sorted(RESULTS.glob("llff_*.json")):
        r = json.loads(name.read_text())
        out += [f"## {name.stem}", "", f"Command: `{r['command']}`  ", f"Machine: {machine_line(r['machine'])}", ""]
        for var, v in r["variants"].items():
            out += [f"### {var}", "", v["table_markdown"], ""]
    out += round_two()
    out += round_three()
    out += round_four()
    out += mpi_check_time()
    out += archive_section()
    (HERE / "RESULTS.md").write_text("\n".join(out))
    write_readme_table()
    print(f"wrote {HERE / 'RESULTS.md'}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="check that every results file is current; write nothing")
    ap.add_argument("--results", type=Path, default=RESULTS, help="with --check: the results folder")
    ap.add_argument("--root", type=Path, default=REPO, help="with --check: the repository the sources are read from")
    a = ap.parse_args()
    if a.check:
        sys.exit(check(a.results, a.root))
    main()
