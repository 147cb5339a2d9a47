"""Mutation check: do the tests notice when verf is broken?

Each mutation is one exact source edit that plants a bug a person could plausibly make (an inverted
confidence, a flipped sign, an off-by-one, swapped axes, a skipped check, ...). The package is exported
into a scratch folder (``git archive`` of a commit, by default HEAD; never the checkout itself), the
mutation is applied there, and a targeted selection of tests runs against the mutated copy, stopping at
the first failure (``-x``). A mutation whose original text is missing from its file, or occurs more than
once, is refused loudly (``--dry-run`` checks every one without running a test).

Two selections per mutation:

- ``existing``: tests that were in the suite before this check (``tests``);
- ``new``: the tests this check added where the existing ones let a mutation through
  (``tests/**/test_*_mutants.py``; ``new_tests``), run only when the existing ones did not kill it.

A mutation is *killed* when a selected test fails (or the run crashes or times out). A test that fails on
the unmutated copy cannot count: every test that killed a mutation is run again on the clean copy at the
end, and a mutation whose killer fails there too is run again without it. A mutation that survives both
selections carries a ``note`` saying why (an equivalent mutation, or a benign one).

    .venv/bin/python benchmarks/mutation_check.py                    # all mutations, HEAD
    .venv/bin/python benchmarks/mutation_check.py --dry-run          # check that every mutation applies
    .venv/bin/python benchmarks/mutation_check.py --only alert-k-off-by-one pnp-offset-sign
    .venv/bin/python benchmarks/mutation_check.py --only NAME... --update   # rerun some rows of the results file

Writes benchmarks/results/mutation_check.json (with the command, the commit, the machine and the
provenance of the exported code).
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
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


@dataclass(frozen=True)
class Mutation:
    name: str
    area: str
    path: str
    old: str
    """Exact original text; it must occur exactly once in ``path``."""
    new: str
    why: str
    tests: tuple[str, ...]
    """pytest arguments (files, node ids, ``-k`` expressions) of existing tests aimed at this code, fastest killers
    first."""
    new_tests: tuple[str, ...] = ()
    """pytest arguments of this check's own tests (``tests/**/test_*_mutants.py``) aimed at it."""
    note: str = ""
    """Why the mutation survives, when it does (equivalent or benign)."""


def M(name, area, path, old, new, why, tests, new_tests=(), note=""):
    return Mutation(name, area, path, old, new, why, tuple(tests), tuple(new_tests), note)


def k(*files_then_expr: str) -> tuple[str, ...]:
    """Test files and a ``-k`` expression: ``k("a.py", "b.py", "expr")``."""
    *files, expr = files_then_expr
    return (*files, "-k", expr)


# --------------------------------------------------------------------------------------------- the mutations
# Source files.
L, P, D = "verf/monitors/light.py", "verf/monitors/pnp.py", "verf/monitors/disparity.py"
S = "verf/monitors/stereo.py"
G, GP, MT = "verf/geometry/epipolar.py", "verf/geometry/pnp.py", "verf/evaluation/metrics.py"
F, C, RL = "verf/monitors/fused.py", "verf/monitors/common.py", "verf/monitors/reliability.py"
AL, FR, SC = "verf/monitoring/alerts.py", "verf/monitoring/frames.py", "verf/monitoring/scoring.py"
SK, PO = "verf/maps/_splat_kernel.py", "verf/poses.py"
CM, TD = "verf/datasets/colmap.py", "verf/datasets/tum_rgbd.py"
LF, TJ, IN, TUM = "verf/datasets/llff.py", "verf/datasets/transforms_json.py", "verf/datasets/inria_cameras.py", \
    "verf/monitoring/tum.py"

# Tests that were in the suite before this check.
GEO = "tests/monitors/test_monitors_geometry.py::"
GOOD_FRAME = "tests/monitors/test_sensor_faults.py::test_a_good_frame_is_still_verified"
METRICS = ("tests/evaluation/test_protocol_metrics.py", "tests/evaluation/test_metric_properties.py")
GEOMETRY = ("tests/geometry/test_two_view.py", "tests/geometry/test_geometry_properties.py")
FUSED = k("tests/monitors/test_fused.py", "tests/monitors/test_fused_safe.py", "not shares_one_observation")
GATES = k("tests/monitors/test_sensor_faults.py", "gate or constant or blurrier")
RELIABILITY = k("tests/monitors/test_reliability.py", "not good_map and not pnp_support_is_measured")
BAD_MAP = ("tests/monitors/test_reliability.py::test_good_map_passes_and_a_bad_map_cannot_verify",)
ALERTS = ("tests/monitoring/test_alerts.py",)
SPLAT = k("tests/maps/test_gaussians.py", "reference or saturating or pixel_centres or opaque_plane or gsplat or compositing")
POSES = ("tests/test_poses.py",)
COLMAP = ("tests/datasets/test_colmap.py", "-m", "not slow")
TUM_RGBD = ("tests/datasets/test_tum_rgbd.py", "-m", "not slow")
LOADERS = k("tests/datasets/test_loaders.py", "not real_fox")
DRIFT = k("tests/monitoring/test_drift_profiles.py", "hand_made or missed_span or blind_time or faulty or spread")

# This check's tests.
N_FUSED = "tests/monitors/test_fused_mutants.py"
N_GATES = "tests/monitors/test_gates_mutants.py"
N_MON = "tests/monitors/test_monitors_mutants.py"
N_ALERTS = "tests/monitoring/test_alerts_mutants.py"
N_POSES = "tests/test_poses_mutants.py"
N_METRICS = "tests/evaluation/test_metrics_mutants.py"
N_SPLAT = "tests/maps/test_splat_kernel_mutants.py"
N_READERS = "tests/datasets/test_readers_mutants.py"
N_RELIABILITY = "tests/monitors/test_reliability_mutants.py"
N_HYSTERESIS = "tests/monitoring/test_hysteresis_mutants.py"

MUTATIONS = [
    # ---- metrics (issue 8)
    M("auroc-inverted", "metrics", MT, "ranks = rankdata(s)", "ranks = rankdata(-s)", "scores ranked backwards", METRICS),
    M("auroc-ties-ordinal", "metrics", MT, "ranks = rankdata(s)", "ranks = rankdata(s, method='ordinal')",
      "ties broken by order instead of counting half", METRICS),
    M("ece-signed", "metrics", MT, "abs(y[m].mean() - s[m].mean())", "(y[m].mean() - s[m].mean())", "signed gaps cancel",
      METRICS),
    M("ece-nine-bins", "metrics", MT, "bins = np.minimum((s * n_bins).astype(int), n_bins - 1)",
      "bins = np.minimum((s * (n_bins - 1)).astype(int), n_bins - 1)", "bin edges off", METRICS),
    M("brier-absolute", "metrics", MT, "np.mean((s - y) ** 2)", "np.mean(np.abs(s - y))", "mean absolute error", METRICS),
    M("confusion-fp-fn-swapped", "metrics", MT, "int(np.sum(~y & a)), int(np.sum(y & ~a))",
      "int(np.sum(y & ~a)), int(np.sum(~y & a))", "FP and FN swapped", METRICS),
    M("accuracy-tp-fp", "metrics", MT, "(self.tp + self.tn) / self.n", "(self.tp + self.fp) / self.n", "wrong sum", METRICS),
    # ---- metrics (this round: intervals, paired tests, bands)
    M("wilson-centre-uncorrected", "metrics", MT, "centre = (p + z * z / (2 * n)) / (1 + z * z / n)", "centre = p",
      "Wilson interval centred on k / n (the normal interval's centre)", METRICS),
    M("wilson-one-sided-z", "metrics", MT, "z = float(norm.ppf(0.5 + level / 2))", "z = float(norm.ppf(level))",
      "a one-sided z for a two-sided interval", METRICS),
    M("mcnemar-one-sided", "metrics", MT, "float(binomtest(only_a, only_a + only_b, 0.5).pvalue)",
      "float(binomtest(only_a, only_a + only_b, 0.5, alternative='greater').pvalue)", "one-sided p-value", METRICS),
    M("mcnemar-counts-both-wrong", "metrics", MT, "only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))",
      "only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & ~b))", "pairs both got wrong counted as b right", METRICS),
    M("bands-edges-flipped", "metrics", MT, "m = (e >= lo) & (e < hi)", "m = (e > lo) & (e <= hi)",
      "band edges open below, closed above", METRICS),
    M("worst-accepted-any-error", "metrics", MT, "over = (e >= 1.0) & a", "over = a",
      "the worst accepted error counts estimates within epsilon too", METRICS, (N_METRICS,)),
    M("false-accept-ci-over-all-tests", "metrics", MT, '"false_accept_rate_ci": wilson(c.fp, c.fp + c.tn)',
      '"false_accept_rate_ci": wilson(c.fp, c.n)', "false-accept interval over every test, not the negatives",
      METRICS, (N_METRICS,)),
    # ---- geometry (issue 8)
    M("cheirality-sign", "geometry", G, "return np.isfinite(l1) & np.isfinite(l2) & (l1 > 0) & (l2 > 0)",
      "return np.isfinite(l1) & np.isfinite(l2) & (l1 < 0) & (l2 < 0)", "behind both cameras counts as in front", GEOMETRY),
    M("centre-direction-sign", "geometry", G, "c = -self.R.T @ self.t", "c = self.R.T @ self.t",
      "camera 2's centre in camera 1 flipped", GEOMETRY),
    M("essential-rotation-transposed", "geometry", G, "return skew(np.asarray(t, dtype=np.float64).reshape(3)) @ R",
      "return skew(np.asarray(t, dtype=np.float64).reshape(3)) @ R.T", "E = [t]x R^T", GEOMETRY),
    M("epipolar-projection-sign", "geometry", G, "p2[:, 0] - a * d, p2[:, 1] - b * d", "p2[:, 0] + a * d, p2[:, 1] + b * d",
      "moves away from the line", GEOMETRY),
    M("sampson-one-sided", "geometry", G, "den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2",
      "den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2", "point-to-line distance in image 2 only", GEOMETRY),
    M("triangulation-sign", "geometry", G, "at = -(a @ t)", "at = (a @ t)", "one normal-equation term's sign", GEOMETRY),
    M("normalise-fx-for-y", "geometry", G, "y = (points[:, 1] - K[1, 2]) / K[1, 1]", "y = (points[:, 1] - K[1, 2]) / K[0, 0]",
      "fy ignored", GEOMETRY),
    M("points-at-infinity-transposed", "geometry", G, "x = normalise(p1, K1) @ R.T @ K2.T", "x = normalise(p1, K1) @ R @ K2.T",
      "R^T instead of R", GEOMETRY),
    M("pnp-solver-translation-sign", "geometry", GP, "R, t = np.asarray(pose.R), np.asarray(pose.t).reshape(3)",
      "R, t = np.asarray(pose.R), -np.asarray(pose.t).reshape(3)", "poselib's t negated", GEOMETRY),
    # ---- poses and frame conventions
    M("invert-translation-unrotated", "poses", PO, "return make_pose(R.T, -R.T @ t)", "return make_pose(R.T, -t)",
      "inverse's translation not rotated", POSES),
    M("llff-axes-wrong-rotation", "poses", PO,
      "_OPENCV_FROM_LLFF_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])",
      "_OPENCV_FROM_LLFF_AXES = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])",
      "LLFF axes mapped by another proper rotation (up for down, forward for back)", POSES),
    M("opengl-axes-wrong", "poses", PO, "_OPENCV_FROM_OPENGL_AXES = np.diag([1.0, -1.0, -1.0])",
      "_OPENCV_FROM_OPENGL_AXES = np.diag([-1.0, 1.0, -1.0])", "OpenGL x and y flips swapped (still a rotation)", POSES),
    M("nearest-rotation-reflection", "poses", PO, "D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])",
      "D = np.eye(3)", "SVD projection can return a reflection", POSES, (N_POSES,)),
    M("check-pose-accepts-reflection", "poses", PO, "abs(det - 1.0) > ROTATION_TOLERANCE",
      "abs(abs(det) - 1.0) > ROTATION_TOLERANCE", "det -1 accepted as a rotation", POSES),
    M("look-at-image-up", "poses", PO, "y = np.cross(z, x)  # down in the image", "y = np.cross(x, z)  # down in the image",
      "look_at's image y points up", POSES),
    M("project-fx-for-fy", "poses", PO, "np.array([K[0, 0], K[1, 1]])", "np.array([K[0, 0], K[0, 0]])",
      "project ignores fy", POSES, (N_POSES,)),
    M("axis-angle-sign", "poses", PO, "np.sin(angle_rad) * Kx", "-np.sin(angle_rad) * Kx",
      "Rodrigues rotates the other way", POSES, (N_POSES,)),
    M("tum-quaternion-scalar-first", "poses", TUM, "tx, ty, tz, qx, qy, qz, qw = (float(v) for v in values)",
      "tx, ty, tz, qw, qx, qy, qz = (float(v) for v in values)", "TUM quaternion read scalar first",
      ("tests/monitoring/test_tum.py",)),
    # ---- dataset readers
    M("colmap-principal-point-sign", "datasets", CM,
      "K = Intrinsics(fx, fy, cx + COLMAP_TO_OPENCV_PIXEL, cy + COLMAP_TO_OPENCV_PIXEL, camera.width, camera.height)",
      "K = Intrinsics(fx, fy, cx - COLMAP_TO_OPENCV_PIXEL, cy - COLMAP_TO_OPENCV_PIXEL, camera.width, camera.height)",
      "COLMAP principal point shifted +0.5 instead of -0.5", COLMAP),
    M("colmap-pose-not-inverted", "datasets", CM, "poses.append(np.linalg.inv(T))", "poses.append(T)",
      "cam_from_world taken as world_from_cam", COLMAP),
    M("colmap-opencv-p1-p2-swapped", "datasets", CM, "fx, fy, cx, cy, dist[0], dist[1], dist[2], dist[3] = p",
      "fx, fy, cx, cy, dist[0], dist[1], dist[3], dist[2] = p", "OPENCV model's tangential terms swapped", COLMAP),
    M("colmap-near-far-along-y", "datasets", CM, "z = (xyz - T[:3, 3]) @ T[:3, 2]\n        z = z[z > 0]\n        if len(z)",
      "z = (xyz - T[:3, 3]) @ T[:3, 1]\n        z = z[z > 0]\n        if len(z)", "depth bounds along the camera's y axis",
      COLMAP, (N_READERS,)),
    M("colmap-aspect-unchecked", "datasets", CM, "if abs(w / K.width - h / K.height) > 0.01 * (w / K.width):",
      "if False:", "images of another aspect ratio accepted", COLMAP),
    M("colmap-write-pixel-sign", "datasets", CM,
      "params = [K.fx, K.fy, K.cx - COLMAP_TO_OPENCV_PIXEL, K.cy - COLMAP_TO_OPENCV_PIXEL]",
      "params = [K.fx, K.fy, K.cx + COLMAP_TO_OPENCV_PIXEL, K.cy + COLMAP_TO_OPENCV_PIXEL]",
      "write_colmap shifts the principal point the wrong way", COLMAP),
    M("tum-rgbd-depth-bilinear", "datasets", TD, "interpolation=cv2.INTER_NEAREST", "interpolation=cv2.INTER_LINEAR",
      "depth undistorted bilinearly (invents depth at edges)", TUM_RGBD),
    M("tum-rgbd-keep-either", "datasets", TD, "keep = np.nonzero((d_idx >= 0) & (p_idx >= 0))[0]",
      "keep = np.nonzero((d_idx >= 0) | (p_idx >= 0))[0]", "a frame with depth or a pose is kept", TUM_RGBD),
    M("tum-rgbd-distortion-order", "datasets", TD, 'DIST_KEYS = ("k1", "k2", "p1", "p2", "k3")',
      'DIST_KEYS = ("k1", "k2", "k3", "p1", "p2")', "distortion read in COLMAP-like order, not OpenCV's", TUM_RGBD),
    M("tum-rgbd-near-far-counts-holes", "datasets", TD, "        z = d[d > 0]\n        near_far.append",
      "        z = d.ravel()\n        near_far.append", "missing depth (0) counted in the bounds", TUM_RGBD),
    M("tum-rgbd-pose-by-frame-index", "datasets", TD, "world_from_cam=traj.world_from_cam[p_idx[keep]]",
      "world_from_cam=traj.world_from_cam[keep]", "pose row i for colour frame i, not the one paired in time", TUM_RGBD),
    M("llff-principal-point-corner", "datasets", LF,
      "cx, cy = float(W) / 2 + COLMAP_TO_OPENCV_PIXEL, float(H) / 2 + COLMAP_TO_OPENCV_PIXEL",
      "cx, cy = float(W) / 2, float(H) / 2", "LLFF principal point in COLMAP's pixel convention", LOADERS),
    M("llff-scale-from-far", "datasets", LF, "return float(1.0 / (NERF_BOUND_FACTOR * np.min(bounds[:, 0])))",
      "return float(1.0 / (NERF_BOUND_FACTOR * np.min(bounds[:, 1])))", "NeRF scale from the far bounds", LOADERS),
    M("transforms-principal-point-corner", "datasets", TJ, 'cx = float(params.get("cx", w / 2.0)) + COLMAP_TO_OPENCV_PIXEL',
      'cx = float(params.get("cx", w / 2.0))', "transforms.json cx not moved to OpenCV pixel centres", LOADERS),
    M("transforms-camera-angle-full", "datasets", TJ, 'fl_x = 0.5 * w / math.tan(0.5 * float(params["camera_angle_x"]))',
      'fl_x = 0.5 * w / math.tan(float(params["camera_angle_x"]))', "the field of view taken as the half angle", LOADERS),
    M("inria-principal-point-corner", "datasets", IN, "return Intrinsics(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0, w, h)",
      "return Intrinsics(fx, fy, w / 2.0, h / 2.0, w, h)", "INRIA principal point at W / 2 in OpenCV pixels",
      ("tests/datasets/test_inria_cameras.py",)),
    M("inria-rotation-transposed", "datasets", IN, "T[:3, :3], T[:3, 3] = R, c", "T[:3, :3], T[:3, 3] = R.T, c",
      "INRIA rotation read as world-to-camera", ("tests/datasets/test_inria_cameras.py",)),
    # ---- verf-fused
    M("fused-logistic-sign", "fusion", F, "return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0",
      "return 1.0 / (1.0 + math.exp(z)) if z > -700 else 0.0", "logistic of -z", FUSED),
    M("fused-offset-not-clipped", "fusion", F, "min(d, 4.0), min(rot, 5.0)])", "d, min(rot, 5.0)])",
      "VERF-PnP's offset feature unclipped (the fit saw at most 4 epsilon)", FUSED, (N_FUSED,)),
    M("fused-rotation-from-light-first", "fusion", F,
      "rot = pnp.rotation_error_deg if pnp.verified else (light.rotation_error_deg if light.verified else None)",
      "rot = light.rotation_error_deg if light.verified else (pnp.rotation_error_deg if pnp.verified else None)",
      "rotation feature from VERF-Light when both verified", FUSED, (N_FUSED,)),
    M("fused-offset-in-map-units", "fusion", F, "d = pnp.offset_norm / pnp.epsilon if pnp.offset_norm is not None else None",
      "d = pnp.offset_norm if pnp.offset_norm is not None else None", "offset feature in map units, not epsilon",
      FUSED, (N_FUSED,)),
    M("fused-conformal-accepts-at-threshold", "fusion", F,
      'accepted = p > self.cutoff if self.config.operating_point in ("conformal", "safe") else p >= self.cutoff',
      "accepted = p >= self.cutoff", "conformal point accepts at its threshold (the bound counts scores above it)",
      FUSED, (N_FUSED,)),
    M("fused-calibrated-uses-conformal-threshold", "fusion", F,
      'return self.calibration.conformal_threshold if self.config.operating_point in ("conformal", "safe") else 0.5',
      "return self.calibration.conformal_threshold", "the calibrated point cuts at the conformal threshold",
      FUSED, (N_FUSED,)),
    M("fused-safe-disagreement-ignored", "fusion", F, "if light.verified and light.accepted != pnp.accepted:", "if False:",
      "safe accepts when the monitors disagree", FUSED),
    M("fused-safe-pnp-bound-flipped", "fusion", F, "if pnp.confidence < c.safe_pnp_confidence:",
      "if pnp.confidence > c.safe_pnp_confidence:", "safe refuses the confident frames", FUSED),
    M("fused-safe-light-alone", "fusion", F,
      '        if not pnp.verified:\n            return ("too close to call: verf-pnp could not verify',
      '        if False:\n            return ("too close to call: verf-pnp could not verify',
      "safe accepts on VERF-Light alone", FUSED),
    M("fused-times-reuse-count", "fusion", F, "once = once + reused.times * (reused.uses - 1)",
      "once = once + reused.times * reused.uses", "shared work subtracted once too often", FUSED),
    M("fused-neither-becomes-either", "fusion", F, "if not light.verified and not pnp.verified:",
      "if not light.verified or not pnp.verified:", "one unverified monitor makes the fusion unverified", FUSED),
    M("fused-counts-from-light", "fusion", F, "src = pnp if pnp.verified else light", "src = light if light.verified else pnp",
      "the fused verdict's counts and rotation from VERF-Light when both verified", FUSED, (N_FUSED,)),
    # ---- the sensor gate and the detail gate
    M("gate-contrast-flipped", "gates", C, "if contrast < config.min_contrast:", "if contrast > config.min_contrast:",
      "refuses contrasty frames, passes flat ones", GATES),
    M("gate-saturation-never", "gates", C, "bright = np.count_nonzero(gray >= 250) / gray.size",
      "bright = np.count_nonzero(gray > 255) / gray.size", "no pixel ever counts as saturated", GATES),
    M("gate-texture-skipped", "gates", C, "if textured < config.min_textured_fraction:", "if False:",
      "no texture check", GATES),
    M("gate-noise-estimate-tenth", "gates", C, "return float(np.sqrt(np.pi / 2.0) * np.mean(np.abs(r)) / 6.0)",
      "return float(np.sqrt(np.pi / 2.0) * np.mean(np.abs(r)) / 60.0)", "noise estimate 10x too small", GATES),
    M("gate-corners-skipped", "gates", C, "if corners < config.min_corners:", "if False:", "no corner count", GATES,
      (N_GATES,)),
    M("detail-ratio-flipped", "gates", C, "if ratio < config.min_detail_ratio:", "if ratio > config.min_detail_ratio:",
      "refuses sharp frames, passes blurred ones", GATES),
    M("detail-ratio-inverted", "gates", C, "ratio = detail(to_gray_u8(image) if gray is None else gray) / ref",
      "ratio = ref / detail(to_gray_u8(image) if gray is None else gray)", "render's detail over the image's", GATES),
    M("detail-gate-off-ignored", "gates", C, "    if config.min_detail_ratio is None:\n        return None\n    ref = detail",
      "    if False:\n        return None\n    ref = detail", "min_detail_ratio=None does not switch the gate off", GATES),
    M("detail-gate-not-called", "gates", C, "            why = detail_gate(sensor_image, obs.render, gate, gray)",
      "            why = None", "observe skips the detail gate", GATES),
    # ---- the forward-backward check and tracking
    M("fb-round-trip-sign", "forward-backward", C, "round_trip = w + w_back", "round_trip = w - w_back",
      "round trip is forward minus backward", (GOOD_FRAME,), (N_GATES,)),
    M("fb-check-or", "forward-backward", C, "        keep &= (np.sum(round_trip**2, axis=1)",
      "        keep |= (np.sum(round_trip**2, axis=1)", "the consistency test ORed with the inside mask (never drops)",
      (GOOD_FRAME,), (N_GATES,)),
    M("fb-relative-term-dropped", "forward-backward", C, "forward_backward_px**2 + 0.01 * (",
      "forward_backward_px**2 + 0.0 * (", "no 1 % allowance for large motion", (GOOD_FRAME,), (N_GATES,)),
    M("fb-absolute-term-unsquared", "forward-backward", C, "<= settings.forward_backward_px**2 + 0.01",
      "<= settings.forward_backward_px + 0.01", "0.7 px compared with a squared residual", (GOOD_FRAME,), (N_GATES,)),
    M("fb-backward-at-source", "forward-backward", C,
      "w_back = sample_flow(flow.flow(obs.sensor_image, obs.render), p_sensor)",
      "w_back = sample_flow(flow.flow(obs.sensor_image, obs.render), pts)",
      "backward flow sampled at the source point, not its target", (GOOD_FRAME,), (N_GATES,)),
    M("fb-noise-sqrt2-inverted", "forward-backward", C, "/ np.sqrt(2.0))", "* np.sqrt(2.0))",
      "flow noise from the round trip 2x too large", (GOOD_FRAME,), (N_GATES,)),
    M("track-inside-off-by-one", "forward-backward", C, "(p1[:, 0] <= intr.width - 1)", "(p1[:, 0] <= intr.width)",
      "a point past the last pixel column counts as inside", (GOOD_FRAME,), (N_GATES,)),
    M("consistent-fraction-dropped", "forward-backward", C,
      "if k < max(min_features, settings.min_consistent_fraction * n):", "if k < min_features:",
      "min_consistent_fraction ignored", (GOOD_FRAME, "tests/monitors/test_sensor_faults.py::"
                                          "test_a_photo_of_another_place_is_never_accepted"), (N_GATES,)),
    # ---- the map-reliability gate
    M("ncc-not-zero-mean", "reliability", RL, "a -= a.mean(axis=1, keepdims=True)", "pass",
      "the render's patches not centred", RELIABILITY),
    M("ncc-variance-gate-one-sided", "reliability", RL, "ok = (sa > 0.25 * a.shape[1]) & (sb > 0.25 * a.shape[1])",
      "ok = sa > 0.25 * a.shape[1]", "a flat photo patch is correlated (0 / 0)", RELIABILITY),
    M("ncc-not-normalised", "reliability", RL, "np.sqrt(sa[ok] * sb[ok])", "(sa[ok] * sb[ok])",
      "correlation divided by the product of variances", RELIABILITY),
    M("agree-anticorrelated", "reliability", RL, "agree = ncc >= AGREE_NCC", "agree = np.abs(ncc) >= AGREE_NCC",
      "an inverted patch counts as agreeing", RELIABILITY, (N_GATES,)),
    M("support-over-consistent", "reliability", RL, '"support": float(agree.sum() / n)',
      '"support": float(agree.sum() / max(len(points), 1))', "support over the consistent matches, not the features",
      RELIABILITY, (N_GATES,)),
    M("spread-rows-by-width", "reliability", RL, "cy = np.clip((pts[:, 1] / height * GRID).astype(int), 0, GRID - 1)",
      "cy = np.clip((pts[:, 1] / width * GRID).astype(int), 0, GRID - 1)", "grid rows scaled by the width",
      RELIABILITY, (N_GATES,)),
    M("map-failure-nan-passes", "reliability", RL, "if not v >= bound:", "if v < bound:",
      "a NaN signal passes the gate", RELIABILITY, (N_GATES,)),
    M("map-failure-none-bound", "reliability", RL, "if bound is None or v is None:", "if v is None:",
      "a bound of None is compared", RELIABILITY),
    M("reliability-gate-off-refuses", "reliability", RL,
      "(map_failure(signals, config) if config.gate and signals else None)",
      "(map_failure(signals, config) if signals else None)", "gate=False still refuses", RELIABILITY,
      (N_RELIABILITY,)),
    M("light-reliability-gate-skipped", "reliability", L,
      "        if why is not None:\n            verdict = unverified(self.name, obs.epsilon, why, cfg.cutoff",
      "        if False:\n            verdict = unverified(self.name, obs.epsilon, why, cfg.cutoff",
      "VERF-Light decides on an unreliable map", BAD_MAP),
    M("pnp-reliability-gate-skipped", "reliability", P,
      "if why is not None and depth.n_valid >= self.config.stereo.min_points:", "if False:",
      "VERF-PnP decides on an unreliable map", BAD_MAP),
    # ---- the alert rule, hysteresis and the blind state
    M("alert-k-strict", "alerts", AL, "sum(self.window) >= cfg.k", "sum(self.window) > cfg.k", "k+1 of n raise", ALERTS),
    M("alert-clear-m-strict", "alerts", AL, "self.clean_run >= cfg.m", "self.clean_run > cfg.m", "m+1 clean frames clear",
      ALERTS),
    M("alert-window-kept-after-clear", "alerts", AL, "self.window.clear()", "pass",
      "old rejections survive the clear", ALERTS, (N_HYSTERESIS,)),
    M("alert-reject-keeps-clean-run", "alerts", AL, "self.clean_run = 0 if rejected else self.clean_run + 1",
      "self.clean_run = self.clean_run if rejected else self.clean_run + 1", "a rejection does not reset the clean run",
      ALERTS),
    M("blind-run-not-reset", "alerts", AL, "            self.blind_run = 0\n            if self.blind:",
      "            if self.blind:", "a verified frame does not reset the cannot-verify run", ALERTS, (N_ALERTS,)),
    M("cannot-verify-counts-clean", "alerts", AL, "            self.blind_run += 1",
      "            self.blind_run += 1\n            self.clean_run += 1", "cannot-verify frames count towards clearing",
      ALERTS),
    M("unchecked-counts-as-accept", "alerts", AL, 'elif decision in ("accept", "reject"):', "else:",
      "an unchecked frame (None) counts as accepted", ALERTS, (N_ALERTS,)),
    M("alert-window-one-longer", "alerts", AL, "deque(maxlen=config.n)", "deque(maxlen=config.n + 1)",
      "window of n+1 verified frames", ALERTS),
    M("alert-k-above-n-allowed", "alerts", AL, "if self.k > self.n:", "if self.k > self.n + 1:",
      "k = n + 1 (an alert that can never rise) accepted", ALERTS),
    M("decide-any-all-swapped", "alerts", FR, 'ok = all(votes) if decide_by == "any" else any(votes)',
      'ok = any(votes) if decide_by == "any" else all(votes)', "'any' and 'all' swapped", ALERTS),
    M("decide-unverified-votes", "alerts", FR, 'votes = [v["accepted"] for v in verdicts.values() if v["verified"]]',
      'votes = [v["accepted"] for v in verdicts.values()]', "an unverified verdict votes reject", ALERTS),
    M("decide-fused-unverified-accepts", "alerts", FR,
      '        if not fused["verified"]:\n            return "cannot-verify"\n        return "accept" if fused["accepted"]',
      '        return "accept" if fused["accepted"]', "an unverified fused verdict is a decision", ALERTS),
    M("frames-safe-not-fused", "alerts", FR, 'if fuse is None and self.config.decide_by == "safe":',
      'if fuse is None and self.config.decide_by == "fused":', "decide_by 'safe' never fuses (acts as 'any')",
      ALERTS, (N_ALERTS,)),
    # ---- drift scoring
    M("spans-last-dropped", "scoring", SC, "    if start is not None:\n        out.append((start, len(flags)))", "    pass",
      "a span running to the end of the run is lost", ALERTS),
    M("bad-at-epsilon-not-bad", "scoring", SC, "bad = np.nan_to_num(e, nan=0.0) >= 1.0\n    good = ",
      "bad = np.nan_to_num(e, nan=0.0) > 1.0\n    good = ",
      "an error of exactly epsilon is not bad", ALERTS, (N_ALERTS,)),
    M("no-truth-counts-good", "scoring", SC, "good = np.nan_to_num(e, nan=np.inf) < GOOD_BELOW",
      "good = np.nan_to_num(e, nan=0.0) < GOOD_BELOW", "frames without ground truth count as good", ALERTS, (N_ALERTS,)),
    M("delay-plus-one", "scoring", SC, "delay = int(up[0]) if len(up) else None", "delay = int(up[0]) + 1 if len(up) else None",
      "detection delay one frame too long", ALERTS),
    M("clear-counted-from-last-bad", "scoring", SC, "after = np.nonzero(~alert[b:])[0]",
      "after = np.nonzero(~alert[b - 1:])[0]", "time to clear counted from the last bad frame", ALERTS),
    M("false-alarm-alert-frames", "scoring", SC, "false_alarms = int(np.sum(raised & good))",
      "false_alarms = int(np.sum(alert & good))", "every good frame under an alert is a false alarm", ALERTS),
    M("false-alarm-before-crossing-inclusive", "scoring", SC, 'alert[: first["first_frame"]].any()',
      'alert[: first["first_frame"] + 1].any()', "an alert at the crossing counts as before it", ALERTS, (N_ALERTS,)),
    M("dropout-lag-blind-after", "scoring", SC, "lag = blind_after - 1", "lag = blind_after",
      "the blind state may come one frame later than the rule", ALERTS, (N_ALERTS,)),
    M("bar-delay-strict", "scoring", SC, 'and first["detection_delay_frames"] <= max_delay),',
      'and first["detection_delay_frames"] < max_delay),', "an alert 3 frames after the crossing fails the bar",
      ALERTS, (N_ALERTS,)),
    M("blind-span-lag-ignored", "scoring", SC, "after_lag = blind[a + lag:b]", "after_lag = blind[a:b]",
      "an unverifiable span's blind fraction counts the frames the blind rule needs", DRIFT),
    M("blind-outside-counts-all", "scoring", SC, '"frames_blind_outside_unverifiable": int(np.sum(blind & ~expected)),',
      '"frames_blind_outside_unverifiable": int(blind.sum()),', "blind frames inside unverifiable spans counted as "
      "outside", DRIFT),
    M("headline-alert-share-all-frames", "scoring", SC, "100.0 * float(np.sum(alert & bad)) / int(bad.sum())",
      "100.0 * float(np.sum(alert)) / int(bad.sum())", "alert share over epsilon counts alerts on good frames", DRIFT),
    # ---- the splat kernel: projection and compositing
    M("splat-camera-centre-sign", "splat", SK, "ccx = -(R00 * t0 + R10 * t1 + R20 * t2)", "ccx = (R00 * t0 + R10 * t1 + R20 * t2)",
      "view direction for SH from a wrong camera centre", SPLAT),
    M("splat-jacobian-sign", "splat", SK, "j00, j02 = fx / z, -fx * txz / z", "j00, j02 = fx / z, fx * txz / z",
      "EWA Jacobian's x-z term sign", SPLAT),
    M("splat-no-lowpass-y", "splat", SK, "c11 = b10 * b10 + b11 * b11 + b12 * b12 + eps2d",
      "c11 = b10 * b10 + b11 * b11 + b12 * b12", "0.3 px dilation on x only", SPLAT),
    M("splat-conic-offdiag-sign", "splat", SK, "conic[g, 1] = -c01 / det", "conic[g, 1] = c01 / det",
      "inverse covariance's off-diagonal sign", SPLAT),
    M("splat-pixel-corner", "splat", SK, "u = fx * x / z + cx", "u = fx * x / z + cx + 0.5",
      "projected mean in corner-origin pixels", SPLAT),
    M("splat-quaternion-entry", "splat", SK, "m01 = 2.0 * (qx * qy - qw * qz) * sy", "m01 = 2.0 * (qx * qy + qw * qz) * sy",
      "one rotation-matrix entry of the quaternion transposed", SPLAT),
    M("splat-box-axes", "splat", SK, "rx = SIGMA_EXTENT * math.sqrt(c00)", "rx = SIGMA_EXTENT * math.sqrt(c11)",
      "pixel box's x radius from the y variance", SPLAT, (N_SPLAT,)),
    M("splat-no-near-cull", "splat", SK, "if not (z > near and z < far):", "if not (z < far):",
      "Gaussians behind the camera are drawn", SPLAT),
    M("splat-alpha-max-one", "splat", SK, "ALPHA_MAX = 0.99", "ALPHA_MAX = 1.0", "no 0.99 opacity clamp", SPLAT,
      (N_SPLAT,)),
    M("splat-weight-without-transmittance", "splat", SK, "w = alpha * Ti\n                acc[i, 0]",
      "w = alpha\n                acc[i, 0]", "compositing weight ignores what is in front", SPLAT),
    M("splat-depth-unweighted", "splat", SK, "acc[i, 3] += w * z", "acc[i, 3] += w", "depth accumulates weights, not depths",
      SPLAT),
    M("splat-sh1-sign", "splat", SK, "r += -SH_C1 * y * sh[g, 1, c]", "r += SH_C1 * y * sh[g, 1, c]",
      "degree-1 SH y term sign", SPLAT),
    M("splat-stop-after-crossing", "splat", SK,
      "                    n_done += 1\n                    continue\n                w = alpha * Ti",
      "                    n_done += 1\n                w = alpha * Ti",
      "the Gaussian that takes T below 1e-4 is still composited", SPLAT),
    # ---- VERF-Light (issue 8)
    M("light-confidence-inverted", "monitors", L, "q = float(np.mean(ndtr((v_test - v_gt) / sigma)))",
      "q = 1.0 - float(np.mean(ndtr((v_test - v_gt) / sigma)))", "q -> 1 - q",
      (GOOD_FRAME, GEO + "test_confidence_high_below_and_low_above_epsilon[light]")),
    M("light-direction-sign", "monitors", L, "dir_world = obs.world_from_est[:3, :3] @ rel.centre2_in_cam1",
      "dir_world = -(obs.world_from_est[:3, :3] @ rel.centre2_in_cam1)", "direction to the truth flipped",
      (GEO + "test_light_direction_matches_the_true_offset",)),
    M("light-test-image-2eps", "monitors", L, "T_est[:3, 3] + eps * dir_world)", "T_est[:3, 3] + 2.0 * eps * dir_world)",
      "test image rendered 2 epsilon away", (GEO + "test_light_with_rotation_error_decides_as_well_as_without",)),
    M("light-sigma-x10", "monitors", L, "sigma_px: float = 0.5", "sigma_px: float = 5.0", "sigma 0.5 px -> 5 px",
      (GEO + "test_confidence_high_below_and_low_above_epsilon[light]",)),
    M("light-cutoff-0.05", "monitors", L, 'cutoff: float = 0.5\n    """Accept the estimate when confidence >= cutoff."""',
      'cutoff: float = 0.05\n    """Accept the estimate when confidence >= cutoff."""', "cut-off 0.5 -> 0.05",
      (GEO + "test_paper_light_without_compensation_suffers_from_rotation",)),
    M("light-sampson-filter-disabled", "monitors", L,
      "keep = sampson_distance(F, pts, p_test) < threshold_px", "keep = np.ones(len(pts), bool)",
      "no Sampson filter on the test pairs", (GEO + "test_light_keeps_only_test_pairs_that_fit_the_known_geometry",)),
    M("light-test-cheirality-disabled", "monitors", L,
      "keep &= cheirality_mask(test_from_est_R, test_from_est_t, normalise(pts, K), normalise(p_test, K))", "pass",
      "no cheirality filter on the test pairs", (GEO + "test_light_keeps_only_test_pairs_that_fit_the_known_geometry",)),
    M("light-rotation-transposed", "monitors", L, "make_pose(T_est[:3, :3] @ R_rel.T,", "make_pose(T_est[:3, :3] @ R_rel,",
      "test image given the inverse of the implied rotation",
      (GEO + "test_light_takes_its_rotation_from_the_map_depth_pose",
       GEO + "test_light_with_rotation_error_decides_as_well_as_without")),
    M("light-map-depth-rotation-transposed", "monitors", L, "relative_pose_given_rotation(sol.R, obs.points,",
      "relative_pose_given_rotation(sol.R.T, obs.points,", "the map-depth pose's rotation inverted",
      (GEO + "test_light_takes_its_rotation_from_the_map_depth_pose",
       GEO + "test_light_with_rotation_error_decides_as_well_as_without")),
    # ---- VERF-PnP (issue 8)
    M("pnp-confidence-inverted", "monitors", P, "float(ndtr((eps - d) / sigma))", "float(ndtr((d - eps) / sigma))",
      "P(|offset| < eps) -> P(|offset| > eps)", (GOOD_FRAME, GEO + "test_confidence_high_below_and_low_above_epsilon[pnp]")),
    M("pnp-epsilon-x2", "monitors", P, "float(ndtr((eps - d) / sigma))", "float(ndtr((2.0 * eps - d) / sigma))",
      "offset compared to 2 epsilon", (GEO + "test_pnp_correction_validated_by_light",)),
    M("pnp-sigma-x10", "monitors", P, "sigma_rel: float = 0.1", "sigma_rel: float = 1.0", "sigma 0.1 eps -> 1 eps",
      (GEO + "test_confidence_high_below_and_low_above_epsilon[pnp]",)),
    M("pnp-cutoff-0.05", "monitors", P, "cutoff: float = 0.5", "cutoff: float = 0.05", "cut-off 0.5 -> 0.05",
      (GEO + "test_pnp_correction_validated_by_light",), (N_MON,),
      note="tests/monitors/test_end_to_end_accuracy.py (test_verdicts_are_finite_and_follow_the_cutoff) kills it too, "
           "in about 90 s of fixture; the targeted selection here leaves it to this check's faster test"),
    M("pnp-offset-sign", "monitors", P, "offset_est = -sol.R.T @ sol.t", "offset_est = sol.R.T @ sol.t",
      "offset (and direction) flipped; its length unchanged", (GEO + "test_pnp_offset_and_correction",)),
    M("pnp-offset-frame", "monitors", P, "offset_world = T_est[:3, :3] @ offset_est", "offset_world = offset_est",
      "offset reported in the camera frame as if it were the world's", (GEO + "test_pnp_offset_and_correction",)),
    M("pnp-stereo-partner-opposite", "monitors", S, "world_from_partner[:3, 3] += baseline * (T_est[:3, :3] @ direction)",
      "world_from_partner[:3, 3] -= baseline * (T_est[:3, :3] @ direction)",
      "stereo partner rendered opposite to where it is triangulated",
      (GEO + "test_stereo_partner_lies_along_the_offset_and_the_pose_is_the_same_either_way",
       GEO + "test_confidence_high_below_and_low_above_epsilon[pnp]")),
    # ---- Disparity Check (issue 8)
    M("disparity-confidence-inverted", "monitors", D, "q = 2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px)))",
      "q = 1.0 - 2.0 * (1.0 - float(ndtr(disparity / cfg.sigma_px)))", "q -> 1 - q",
      (GEO + "test_disparity_check_separates_at_room_scale",)),
    M("disparity-sigma-x10", "monitors", D, "sigma_px: float = 4.0", "sigma_px: float = 40.0", "sigma 4 px -> 40 px",
      (GEO + "test_scene_scale_changes_the_disparity_check_only",)),
    # ---- the map's depth between two renders (issue 22)
    M("map-depth-fx-fy-swapped", "map-depth", C, "X = np.stack([(pts[:, 0] - K.cx) / K.fx * z, (pts[:, 1] - K.cy) / K.fy * z, z]",
      "X = np.stack([(pts[:, 0] - K.cx) / K.fy * z, (pts[:, 1] - K.cy) / K.fx * z, z]",
      "render points back-projected with the focal lengths swapped", ("tests/monitors/test_map_depth.py",)),
    M("map-depth-behind-kept", "map-depth", C, "front = valid & (Y[:, 2] > 1e-9)", "front = valid",
      "points behind the other camera are projected as if in front", ("tests/monitors/test_map_depth.py",)),
    M("mpi-depth-unweighted", "map-depth", "verf/maps/mpi.py", "depth[v, u] += r[u - u0, 0] * (num / den - depth[v, u])",
      "depth[v, u] = num / den", "each plane overwrites the depth instead of compositing it by its alpha",
      k("tests/maps/test_mpi.py", "depth")),
    M("map-depth-nan-kept", "map-depth", "verf/maps/base.py", "depth[~(np.isfinite(depth) & (depth > 0))] = np.inf",
      "depth[depth <= 0] = np.inf", "NaN depth from a map is taken as a surface", ("tests/monitors/test_map_depth.py",)),
]


# --------------------------------------------------------------------------------------------- running them
SCRIPT = "benchmarks/mutation_check.py"
ORDER = ("metrics", "geometry", "poses", "datasets", "fusion", "gates", "forward-backward", "reliability", "alerts",
         "scoring", "splat", "monitors")  # the fast ones first: a stopped run keeps the most rows


def export(ref: str, dest: Path) -> str:
    """A clean copy of the repository at ``ref`` in dest; returns the commit hash."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    commit = subprocess.run(["git", "rev-parse", ref], cwd=REPO, check=True, capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", commit], cwd=REPO, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return commit


def test_files(args: tuple[str, ...]) -> list[str]:
    """The test files a pytest selection names (the values of -k / -m excluded)."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in ("-k", "-m"):
            skip = True
        elif not a.startswith("-"):
            out.append(a.split("::", 1)[0])
    return out


def _node_id(case: ET.Element, work: Path) -> str:
    """A pytest node id from a junit testcase (classname 'tests.monitors.test_x', name 'test_y[param]')."""
    parts = (case.get("classname") or "").split(".")
    for cut in range(len(parts), 0, -1):  # the longest prefix that is a file; the rest would be a class
        path = "/".join(parts[:cut]) + ".py"
        if (work / path).is_file():
            return "::".join([path, *parts[cut:], case.get("name") or ""])
    return f"{'/'.join(parts)}.py::{case.get('name')}"


def run_pytest(work: Path, args: tuple[str, ...], deselect: list[str], timeout: float, stop_first: bool = True) -> dict:
    """One pytest process on the copy in ``work``; rc, the failed node ids, seconds and the output's tail."""
    junit = work / ".mutation_junit.xml"
    shutil.rmtree(work / ".hypothesis", ignore_errors=True)
    junit.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "pytest", *args, *(["-x"] if stop_first else []), "-q", "-p", "no:cacheprovider",
           "--hypothesis-seed=0", f"--junitxml={junit}"] + [a for d in deselect for a in ("--deselect", d)]
    env = dict(os.environ, PYTHONPATH=str(work), PYTHONDONTWRITEBYTECODE="1")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
        rc, tail = proc.returncode, (proc.stdout + proc.stderr)[-1500:]
    except subprocess.TimeoutExpired as e:
        rc, tail = -1, f"timed out after {timeout:g} s\n" + ((e.stdout or b"")[-800:].decode("utf-8", "replace")
                                                            if isinstance(e.stdout, bytes) else str(e.stdout or "")[-800:])
    failed, ran = [], 0
    if junit.exists():
        try:
            for case in ET.parse(junit).getroot().iter("testcase"):
                ran += 1
                if case.find("failure") is not None or case.find("error") is not None:
                    failed.append(_node_id(case, work))
        except ET.ParseError:
            pass
    return {"rc": rc, "failed": failed, "tests_run": ran, "seconds": round(time.perf_counter() - t0, 1), "tail": tail}


def killed_by(r: dict) -> bool | None:
    """pytest's exit status as a verdict: 0 survived; 1 (a test failed), 2 (an error, e.g. at import), a crash or a
    timeout killed; 4 or 5 (bad arguments, no test collected) say nothing: None."""
    if r["rc"] == 0:
        return False
    if r["rc"] in (1, 2) or r["rc"] < 0 or r["rc"] > 5:
        return True
    return None


def check_snippets(work: Path, mutations: list[Mutation]) -> list[str]:
    """What is wrong with the mutations against the copy in ``work`` (empty: all apply)."""
    problems, names = [], set()
    for m in mutations:
        if m.name in names:
            problems.append(f"{m.name}: the name is used twice")
        names.add(m.name)
        path = work / m.path
        if not path.is_file():
            problems.append(f"{m.name}: {m.path} does not exist")
            continue
        text = path.read_text()
        count = text.count(m.old)
        if count != 1:
            problems.append(f"{m.name}: the original text occurs {count} times in {m.path} (it must occur once): {m.old!r}")
            continue
        if m.old == m.new:
            problems.append(f"{m.name}: the replacement is the original")
        try:
            compile(text.replace(m.old, m.new), m.path, "exec")
        except SyntaxError as e:
            problems.append(f"{m.name}: the mutated {m.path} does not compile ({e.msg}, line {e.lineno})")
        for f in test_files(m.tests) + test_files(m.new_tests):
            if not (work / f).is_file():
                problems.append(f"{m.name}: test file {f} does not exist")
        if not m.tests:
            problems.append(f"{m.name}: no tests selected")
        for f in test_files(m.new_tests):
            if not Path(f).name.endswith("_mutants.py"):
                problems.append(f"{m.name}: new_tests must be this check's tests (test_*_mutants.py), got {f}")
    return problems


def _relevant(path: str, row_tests: set[str]) -> bool:
    """Whether a row's verdict depends on this file: all of the package and the test helpers, and of the test
    files only those it ran (a test file it never ran cannot change its verdict; nor can this script, whose
    mutation definition the row records and is compared separately)."""
    if path == SCRIPT:
        return False
    name = path.rsplit("/", 1)[-1]
    if path.startswith("tests/") and name.startswith("test_") and name.endswith(".py"):
        return path in row_tests
    return True


def still_current(row: dict, m: Mutation | None, then: dict, now: dict) -> str | None:
    """Why a row of an earlier run does not hold for the code now, or None when it does. then, now: path -> hash."""
    if m is None:
        return "the mutation is no longer in the list"
    if (row.get("original"), row.get("replacement"), row.get("file"), row.get("tests"), row.get("new_tests")) != \
            (m.old, m.new, m.path, list(m.tests), list(m.new_tests)):
        return "its definition changed"
    tests = set(test_files(tuple(row.get("tests") or ())) + test_files(tuple(row.get("new_tests") or ())))
    changed = sorted(f for f in set(then) | set(now) if _relevant(f, tests) and then.get(f) != now.get(f))
    return f"changed since: {', '.join(changed[:5])}" if changed else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default="HEAD", help="commit to export and mutate (default HEAD)")
    ap.add_argument("--work", default="/tmp/mutation_work", help="scratch folder (deleted and re-created)")
    ap.add_argument("--only", nargs="*", help="run only these mutations (names)")
    ap.add_argument("--areas", nargs="*", choices=ORDER, help="run only the mutations of these areas")
    ap.add_argument("--dry-run", action="store_true", help="check that every mutation applies and compiles; run nothing")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per pytest run")
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/mutation_check.json"))
    ap.add_argument("--update", action="store_true",
                    help="replace only the rows of the mutations run in an existing --out file; the other rows are "
                         "kept only while the code they depend on is unchanged")
    args = ap.parse_args()

    from verf.evaluation.machine import machine_info
    from verf.evaluation.provenance import ALL_CODE, TESTS, provenance, relative_paths
    from verf.monitors.base import strict_jsonable

    work = Path(args.work)
    commit = export(args.ref, work)
    known = {m.name: m for m in MUTATIONS}
    if args.only and set(args.only) - set(known):
        sys.exit(f"unknown mutation names {sorted(set(args.only) - set(known))}; known: {', '.join(known)}")
    mutations = sorted((m for m in MUTATIONS if (not args.only or m.name in args.only)
                        and (not args.areas or m.area in args.areas)), key=lambda m: ORDER.index(m.area))
    problems = check_snippets(work, MUTATIONS)
    if problems:
        print(f"{len(problems)} mutation(s) do not apply at {commit[:10]}:", *problems, sep="\n  ", file=sys.stderr)
        sys.exit(1)
    if args.dry_run:
        by_area = {a: sum(m.area == a for m in MUTATIONS) for a in ORDER}
        print(f"all {len(MUTATIONS)} mutations apply once and compile at {commit[:10]}: {by_area}")
        return

    if (work / SCRIPT).read_text() != Path(__file__).read_text():
        sys.exit(f"{SCRIPT} differs from its version at {commit[:10]}: commit it first, so that the results record "
                 "the mutations that were run")
    # the code under test is the clean export of the ref, hashed before any mutation or test run touches it
    prov = {**provenance(ALL_CODE + TESTS + (SCRIPT,), root=work),
            "commit": commit, "commit_short": commit[:10], "dirty": False, "sources_dirty": False}
    probe = subprocess.run([sys.executable, "-c", "import verf; print(verf.__file__)"], cwd=work,
                           env=dict(os.environ, PYTHONPATH=str(work)), capture_output=True, text=True, check=True)
    if not Path(probe.stdout.strip()).resolve().is_relative_to(work.resolve()):
        sys.exit(f"the mutated copy is not the package under test (imports {probe.stdout.strip()})")

    kept: list[dict] = []
    previous = json.loads(Path(args.out).read_text()) if args.update and Path(args.out).exists() else None
    if previous is not None:
        then = previous.get("provenance", {}).get("files", {})
        now = {f: h for f, h in prov["files"].items()}
        run_now = {m.name for m in mutations}
        for row in previous["mutations"]:
            if row["name"] in run_now:
                continue
            why = still_current(row, known.get(row["name"]), then, now)
            if why is not None:
                sys.exit(f"cannot keep the earlier row {row['name']} ({why}); run it again (--only) or run all")
            kept.append(row)
    t_start = time.perf_counter()
    verification: dict = {"killing_tests_rerun_clean": 0, "failing_on_clean_copy": []}

    def write(results: list[dict], done: bool) -> dict:
        rows = sorted(kept + results, key=lambda r: [m.name for m in MUTATIONS].index(r["name"]))
        applied = [r for r in rows if r["status"] == "applied"]
        either = [r for r in applied if r["existing"]["killed"] or r["new"]["killed"]]
        summary = {
            "existing": {"killed": sum(bool(r["existing"]["killed"]) for r in applied), "applied": len(applied)},
            "new": {"killed": sum(bool(r["new"]["killed"]) for r in applied),
                    "applied": sum(r["new"]["killed"] is not None for r in applied)},
            "either": {"killed": len(either), "applied": len(applied),
                       "fraction": round(len(either) / len(applied), 4) if applied else None},
            "survivors": [r["name"] for r in applied if r not in either],
            "by_area": {a: {"killed": sum(r in either for r in applied if r["area"] == a),
                            "applied": sum(r["area"] == a for r in applied)} for a in ORDER},
        }
        out = {
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "commit": commit,
            "rows_from_earlier_runs": sorted({r["commit"][:10] for r in kept}),
            "earlier_runs": [] if previous is None else previous.get("earlier_runs", []) + [
                {k: previous.get(k) for k in ("command", "commit", "wall_s", "summary")}],
            "machine": machine_info(),
            "complete": done,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "how": ("existing: the targeted selection of tests that were in the suite before this check, run with -x; "
                    "new: this check's tests (tests/**/test_*_mutants.py), run only where the existing ones did not "
                    "kill; a kill counts only if the killing test passes on the unmutated copy"),
            "summary": summary,
            "clean_rerun": verification,
            "mutations": rows,
            "provenance": prov,
        }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(strict_jsonable(relative_paths(relative_paths(out), work)), indent=2, allow_nan=False)
        Path(args.out).write_text(text + "\n")  # after every mutation: a stopped run keeps its rows
        return summary

    def run_one(m: Mutation, deselect: list[str]) -> dict:
        path = work / m.path
        original = path.read_text()
        row = {"name": m.name, "area": m.area, "file": m.path, "what": m.why, "original": m.old, "replacement": m.new,
               "tests": list(m.tests), "new_tests": list(m.new_tests), "commit": commit, "status": "applied"}
        try:
            path.write_text(original.replace(m.old, m.new))
            for which, sel in (("existing", m.tests), ("new", m.new_tests)):
                if which == "new" and (not sel or row["existing"]["killed"]):
                    row[which] = {"killed": None, "not_run": "no tests of this check aim at it" if not sel
                                  else "the existing tests killed it"}
                    continue
                r = run_pytest(work, sel, deselect, args.timeout)
                row[which] = {"killed": killed_by(r), "rc": r["rc"], "first_failure": r["failed"][:1],
                              "tests_run": r["tests_run"], "seconds": r["seconds"]}
                if r["rc"] not in (0, 1):
                    row[which]["tail"] = r["tail"]
                if row[which]["killed"] is None:
                    print(f"  {m.name}: {which} selection ran no test (rc {r['rc']}): {r['tail'][-300:]}", flush=True)
        finally:
            path.write_text(original)  # a scratch copy, but restore anyway: the next mutation starts clean
        if not (row["existing"]["killed"] or row["new"]["killed"]):
            row["note"] = m.note or "SURVIVED: no note yet"
        elif m.note:
            row["note"] = m.note
        return row

    results: list[dict] = []
    for m in mutations:
        row = run_one(m, [])
        results.append(row)
        write(results, done=False)
        print(f"{m.name}: " + ", ".join(
            f"{w} {'-' if row[w]['killed'] is None else 'KILLED' if row[w]['killed'] else 'survived'}"
            f" ({row[w].get('seconds', 0)} s)" for w in ("existing", "new")), flush=True)

    # A kill counts only if the test that made it passes on the unmutated copy: run every killer once, clean.
    failing_clean: set[str] = set()
    for attempt in range(3):
        killers = sorted({r[w]["first_failure"][0] for r in results for w in ("existing", "new")
                          if r.get(w, {}).get("killed") and r[w].get("first_failure")})
        killers = [t for t in killers if (work / t.split("::", 1)[0]).is_file()]  # a collection error names a module
        if not killers:
            break
        clean = run_pytest(work, tuple(killers), [], 4 * args.timeout, stop_first=False)
        if clean["tests_run"] < len(killers):
            print(f"WARNING: the clean rerun ran {clean['tests_run']} of {len(killers)} killing tests (rc {clean['rc']}):"
                  f" {clean['tail'][-500:]}", flush=True)
        bad = set(clean["failed"]) & set(killers)
        verification["killing_tests_rerun_clean"] = len(killers)
        verification["seconds"] = round(verification.get("seconds", 0.0) + clean["seconds"], 1)
        verification["failing_on_clean_copy"] = sorted(failing_clean | bad)
        print(f"clean copy: {len(killers)} killing test(s) rerun, {len(bad)} fail there too"
              + (f": {sorted(bad)}" if bad else ""), flush=True)
        if not bad:
            break
        failing_clean |= bad
        for i, r in enumerate(results):
            if any((r.get(w, {}).get("first_failure") or [None])[0] in bad for w in ("existing", "new")
                   if r.get(w, {}).get("killed")):  # a kill by a timeout or a crash names no test
                results[i] = run_one(known[r["name"]], sorted(failing_clean))
                results[i]["deselected_failing_on_clean_copy"] = sorted(failing_clean)
                print(f"  {r['name']} again without them: existing {results[i]['existing']['killed']}, "
                      f"new {results[i]['new']['killed']}", flush=True)
    summary = write(results, done=True)
    print(json.dumps(summary), f"-> {args.out}")


if __name__ == "__main__":
    main()
