"""Property-based fuzzing of verf's public boundary (issue 7): strategies, and the oracle that judges one outcome.

Used by the small CI suite (``tests/fuzz/test_fuzz_*.py``) and by ``benchmarks/fuzz.py`` (10^4 examples).
Every generated input is passed to the real code (the three monitors, Intrinsics, the file readers, the map
loaders, ``verf check`` in-process and as a process). The oracle's bar:

- an exception is either a ``verf.errors.VerfError`` (typed, with a message) or a bug ("untyped");
- a verdict holds no NaN or infinity anywhere, its ``to_dict()`` is strict JSON, its confidence lies in [0, 1],
  it accepts only what it verified, and it never accepts a constant (dead-camera) frame;
- the CLI never prints a Python traceback, and exits 0, 1 or 2.

Inputs are drawn as (kind, seed) pairs and built with numpy from the seed: hypothesis explores the kinds and
shrinks to the simplest failing kind, and building arrays from a seed is much faster than drawing every pixel.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
import traceback
from dataclasses import dataclass, field
from decimal import Decimal
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from verf.camera import Intrinsics
from verf.errors import VerfError
from verf.poses import axis_angle, make_pose

# --------------------------------------------------------------------------- the scene and the monitors


@lru_cache(maxsize=1)
def tiny():
    """The built-in tiny scene (252x189, 12 views), built once per process."""
    from verf.scenes import build_scene

    return build_scene("tiny")


@lru_cache(maxsize=1)
def monitors():
    from verf import DisparityCheck, VerfLight, VerfPnP

    return (VerfLight(), VerfPnP(), DisparityCheck())


@lru_cache(maxsize=1)
def tiny_mpi():
    """A small learned-map stand-in: an MPI whose reference camera is view 0 of tiny, random smooth textures."""
    import torch

    from verf.maps.mpi import MPIGeometry, MPIMap, disparity_depths

    sc = tiny()
    ref = sc.intrinsics.scaled(65, 49)
    g = torch.Generator().manual_seed(0)
    alpha = torch.randn(4, 1, 49, 65, generator=g) * 2.0
    color = torch.randn(2, 3, 49, 65, generator=g) * 1.5
    geometry = MPIGeometry(sc.views[0], ref, disparity_depths(0.5, 8.0, 4))
    return MPIMap(geometry, alpha, color, device="cpu")


# --------------------------------------------------------------------------- the oracle

OUTCOMES: collections.Counter = collections.Counter()
"""What the calls came to, for the benchmark: verdicts (verified / cannot verify / accepted), typed errors by class,
untyped exceptions, CLI exit codes."""


@dataclass
class Tally:
    """Counts over many examples (benchmarks/fuzz.py); ``problems`` keeps the first few of each kind verbatim."""

    examples: int = 0
    untyped_exceptions: int = 0
    non_finite_verdicts: int = 0
    invariant_violations: int = 0
    constant_frame_accepts: int = 0
    cli_tracebacks: int = 0
    cli_bad_exit: int = 0
    by_target: dict = field(default_factory=dict)
    problems: dict = field(default_factory=dict)

    def add(self, target: str, outcome: "Outcome") -> None:
        self.examples += 1
        t = self.by_target.setdefault(target, {"examples": 0, "problems": 0})
        t["examples"] += 1
        for p in outcome.problems:
            kind = p.split(":", 1)[0]
            attr = {
                "untyped exception": "untyped_exceptions", "non-finite": "non_finite_verdicts",
                "constant frame accepted": "constant_frame_accepts", "cli traceback": "cli_tracebacks",
                "cli exit": "cli_bad_exit",
            }.get(kind, "invariant_violations")
            setattr(self, attr, getattr(self, attr) + 1)
            t["problems"] += 1
            kept = self.problems.setdefault(kind, [])
            if len(kept) < 5:
                kept.append(f"[{target}] {p}"[:3000])


@dataclass
class Outcome:
    verdict: bool = False
    typed_error: bool = False
    problems: list[str] = field(default_factory=list)


def _non_finite_paths(obj, path="verdict") -> list[str]:
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _non_finite_paths(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out += _non_finite_paths(v, f"{path}[{i}]")
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.all(np.isfinite(obj)):
            out.append(path)
    elif isinstance(obj, (float, np.floating)) and not math.isfinite(float(obj)):
        out.append(f"{path}={obj}")
    return out


def judge_verdict(v, constant_frame: bool = False) -> list[str]:
    """Everything wrong with one verdict (empty when it is sound)."""
    problems = []
    bad = _non_finite_paths(dataclasses.asdict(v))
    if bad:
        problems.append(f"non-finite: {v.method} verdict holds {', '.join(bad[:5])} (reason {v.reason!r})")
    try:
        json.dumps(v.to_dict(), allow_nan=False)
    except (ValueError, TypeError) as e:
        problems.append(f"non-finite: {v.method} to_dict() is not strict JSON ({e})")
    if not (isinstance(v.confidence, float) and 0.0 <= v.confidence <= 1.0):
        problems.append(f"invariant: {v.method} confidence {v.confidence!r} outside [0, 1]")
    if v.accepted and not v.verified:
        problems.append(f"invariant: {v.method} accepted what it could not verify ({v.reason!r})")
    if not v.verified and not (isinstance(v.reason, str) and v.reason):
        problems.append(f"invariant: {v.method} cannot verify without a reason")
    if constant_frame and v.accepted:
        problems.append(f"constant frame accepted: {v.method} confidence {v.confidence:.3f} on a constant image")
    return problems


def attempt(fn, *args, constant_frame: bool = False, **kw) -> Outcome:
    """Call fn; classify a returned Verdict, a VerfError, or anything else (an untyped exception)."""
    from verf.monitors.base import Verdict

    out = Outcome()
    try:
        result = fn(*args, **kw)
    except VerfError as e:
        out.typed_error = True
        OUTCOMES[f"typed {type(e).__name__}"] += 1
        if not str(e).strip():
            out.problems.append(f"invariant: {type(e).__name__} with an empty message")
        return out
    except Exception as e:  # noqa: BLE001 - this is what the fuzzer hunts
        tb = traceback.format_exc(limit=-6)
        OUTCOMES[f"untyped {type(e).__name__}"] += 1
        out.problems.append(f"untyped exception: {type(e).__name__}: {str(e)[:300]}\n{tb}")
        return out
    if isinstance(result, Verdict):
        out.verdict = True
        OUTCOMES["verdict " + ("accepted" if result.accepted else "rejected" if result.verified else "cannot verify")] += 1
        out.problems += judge_verdict(result, constant_frame)
    return out


# --------------------------------------------------------------------------- images, poses, intrinsics, epsilon

GOOD_IMAGE_KINDS = ["sensor", "sensor", "sensor", "render", "noise", "black", "white", "grey", "gradient",
                    "uint8", "float64", "float16", "slightly_over"]
BAD_IMAGE_KINDS = ["nan", "inf", "range", "negative", "int32", "bool", "complex", "object", "str", "wrong_shape",
                   "gray2d", "rgba", "small", "empty", "list", "none", "transposed"]
CONSTANT_KINDS = {"black", "white", "grey"}


def make_image(kind: str, seed: int, K: Intrinsics, T_true: np.ndarray) -> object:
    rng = np.random.default_rng(seed)
    h, w = (K.height, K.width) if isinstance(K, Intrinsics) else (48, 64)
    sc = tiny()
    if kind in ("sensor", "render", "uint8", "float64", "float16", "slightly_over", "transposed"):
        K_ok = K if isinstance(K, Intrinsics) else sc.intrinsics.scaled(w, h)
        if kind == "sensor":
            img = sc.sensor_model.apply(sc.world.render(K_ok, T_true), rng)
        else:
            img = sc.map.render(K_ok, T_true)
        return {
            "uint8": lambda: (img * 255).astype(np.uint8),
            "float64": lambda: img.astype(np.float64),
            "float16": lambda: img.astype(np.float16),
            "slightly_over": lambda: (img * 1.0009).astype(np.float32),
            "transposed": lambda: np.ascontiguousarray(img.transpose(1, 0, 2)),
        }.get(kind, lambda: img)()
    base = rng.random((h, w, 3)).astype(np.float32)
    table = {
        "noise": lambda: base,
        "black": lambda: np.zeros((h, w, 3), np.float32),
        "white": lambda: np.ones((h, w, 3), np.float32),
        "grey": lambda: np.full((h, w, 3), rng.uniform(0.05, 0.95), np.float32),
        "gradient": lambda: np.broadcast_to(np.linspace(0, 1, w, dtype=np.float32)[None, :, None], (h, w, 3)).copy(),
        "nan": lambda: np.where(base > 0.99, np.nan, base).astype(np.float32),
        "inf": lambda: np.where(base > 0.99, np.inf, base).astype(np.float32),
        "range": lambda: base * 255.0,
        "negative": lambda: base - 0.5,
        "int32": lambda: (base * 255).astype(np.int32),
        "bool": lambda: base > 0.5,
        "complex": lambda: base.astype(np.complex64),
        "object": lambda: base.astype(object),
        "str": lambda: base.astype(str),
        "wrong_shape": lambda: base[: max(1, h // 2)],
        "gray2d": lambda: base[..., 0],
        "rgba": lambda: np.concatenate([base, base[..., :1]], axis=2),
        "small": lambda: base[:4, :4],
        "empty": lambda: np.zeros((0, 0, 3), np.float32),
        "list": lambda: base[:2, :2].tolist(),
        "none": lambda: None,
    }
    return table[kind]()


GOOD_POSE_KINDS = ["near", "near", "near", "near_rot", "random", "far", "int_identity", "almost_rotation"]
BAD_POSE_KINDS = ["huge", "nan", "inf", "scaled", "reflection", "shape3", "shape16", "bottom_row", "str", "list_bad",
                  "none", "complex", "bool", "object", "ragged"]


def make_pose_estimate(kind: str, seed: int, T_true: np.ndarray, eps: float) -> object:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    if kind in ("near", "near_rot"):
        T = T_true.copy()
        T[:3, 3] += rng.uniform(0, 4) * eps * d
        if kind == "near_rot":
            T[:3, :3] = T[:3, :3] @ axis_angle(rng.normal(size=3), np.radians(rng.uniform(0, 3)))
        return T
    R = axis_angle(rng.normal(size=3), rng.uniform(-np.pi, np.pi))
    table = {
        "random": lambda: make_pose(R, rng.uniform(-3.5, 3.5, 3)),
        "far": lambda: make_pose(R, d * 10.0 ** rng.uniform(2, 14)),
        "int_identity": lambda: np.eye(4, dtype=np.int64),
        "almost_rotation": lambda: make_pose(R + rng.normal(scale=1e-6, size=(3, 3)), T_true[:3, 3]),
        "huge": lambda: make_pose(R, d * 10.0 ** rng.uniform(16, 308)),
        "nan": lambda: np.where(np.eye(4) > 0, np.nan, 0.0),
        "inf": lambda: make_pose(R, [np.inf, 0, 0]),
        "scaled": lambda: make_pose(2 * R, T_true[:3, 3]),
        "reflection": lambda: make_pose(R @ np.diag([1.0, 1.0, -1.0]), T_true[:3, 3]),
        "shape3": lambda: R,
        "shape16": lambda: T_true.ravel(),
        "bottom_row": lambda: T_true + np.array([[0, 0, 0, 0]] * 3 + [[1.0, 0, 0, 0]]),
        "str": lambda: "eye(4)",
        "list_bad": lambda: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, "1"]],
        "none": lambda: None,
        "complex": lambda: T_true.astype(complex) + 1e-3j,
        "bool": lambda: np.eye(4, dtype=bool),
        "object": lambda: T_true.astype(object),
        "ragged": lambda: [[1, 0, 0], [0, 1, 0, 0]],
    }
    return table[kind]()


INTRINSICS_KINDS = ["tiny", "tiny", "half", "half", "offcentre", "long_focal", "short_focal", "mismatch",
                    "matrix", "dict", "none"]


def make_intrinsics(kind: str, seed: int) -> object:
    rng = np.random.default_rng(seed)
    K = tiny().intrinsics
    table = {
        "tiny": lambda: K,
        "half": lambda: K.scaled(126, 94),
        "offcentre": lambda: Intrinsics(K.fx, K.fy, rng.uniform(-200, 400), rng.uniform(-200, 400), 126, 94),
        "long_focal": lambda: Intrinsics(10.0 ** rng.uniform(3, 9), 10.0 ** rng.uniform(3, 9), 62.5, 46.5, 126, 94),
        "short_focal": lambda: Intrinsics(10.0 ** rng.uniform(-3, 1), 10.0 ** rng.uniform(-3, 1), 62.5, 46.5, 126, 94),
        "mismatch": lambda: K.scaled(100, 80),
        "matrix": lambda: K.K,
        "dict": lambda: K.to_dict(),
        "none": lambda: None,
    }
    return table[kind]()


def epsilons() -> st.SearchStrategy:
    """Everything a caller might pass as epsilon: sane and absurd numbers, and things that are not numbers."""
    return st.one_of(
        st.floats(1e-3, 1.0),
        st.floats(1e-3, 1.0),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-3, 10**400),
        st.sampled_from([
            0.05, 1e308, 1e12, 1e13, 1e-300, 5e-324, -0.05, 0.0, -0.0, float("nan"), float("inf"), True, False,
            "0.05", b"0.05", None, 0.05 + 0j, [0.05], np.float32(0.05), np.float64(0.05), np.int64(1),
            np.array(0.05), np.array([0.05]), np.bool_(True), Fraction(1, 20), Decimal("0.05"), object(),
        ]),
    )


def intrinsics_fields() -> st.SearchStrategy:
    """A value for one Intrinsics field: real numbers of every kind, and what is not one."""
    return st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(8, 2000),
        st.integers(-10, 10**20),
        st.integers(8, 600),
        st.sampled_from([None, True, False, "100", b"100", 100 + 0j, [100], (100,), {}, np.float64(252.7),
                         np.float32(100.0), np.int32(100), np.uint8(200), np.array(100), np.array([100]),
                         np.nan, 252.7, 10**400, Decimal("100"), Fraction(201, 2), Fraction(200, 2)]),
    )


# --------------------------------------------------------------------------- maps

MAP_KINDS = ["mesh", "mesh", "mesh", "mpi", "class", "no_render", "render_not_callable", "wrong_signature",
             "kwonly_signature", "returns_object", "returns_str", "returns_list", "returns_none", "wrong_shape",
             "nan", "uint8", "scale_255", "raises", "raises_verf", "bool_array", "complex", "slightly_over",
             "float64", "float16", "property_raises"]


def make_map(kind: str):
    sc = tiny()

    def array_map(fn):
        class ArrayMap:
            def render(self, intrinsics, world_from_cam):
                return fn(sc.map.render(intrinsics, world_from_cam))

        return ArrayMap()

    class WrongSignature:
        def render(self, intrinsics):
            return None

    class KwOnly:
        def render(self, intrinsics, world_from_cam, *, quality):
            return None

    class Raises:
        def render(self, intrinsics, world_from_cam):
            raise ValueError("the renderer fell over")

    class RaisesVerf:
        def render(self, intrinsics, world_from_cam):
            from verf.errors import MapLoadError

            raise MapLoadError("lazy map file went missing")

    class PropertyRaises:
        @property
        def render(self):
            raise RuntimeError("no renderer today")

    class NotCallable:
        render = 3

    table = {
        "mesh": lambda: sc.map,
        "mpi": tiny_mpi,
        "class": lambda: type(sc.map),
        "no_render": lambda: object(),
        "render_not_callable": NotCallable,
        "wrong_signature": WrongSignature,
        "kwonly_signature": KwOnly,
        "returns_object": lambda: array_map(lambda im: im.astype(object)),
        "returns_str": lambda: array_map(lambda im: im.astype(str)),
        "returns_list": lambda: array_map(lambda im: im.tolist()),
        "returns_none": lambda: array_map(lambda im: None),
        "wrong_shape": lambda: array_map(lambda im: im[:, :-1]),
        "nan": lambda: array_map(lambda im: np.where(im > 0.6, np.nan, im)),
        "uint8": lambda: array_map(lambda im: (im * 255).astype(np.uint8)),
        "scale_255": lambda: array_map(lambda im: im * 255.0),
        "raises": Raises,
        "raises_verf": RaisesVerf,
        "bool_array": lambda: array_map(lambda im: im > 0.5),
        "complex": lambda: array_map(lambda im: im.astype(np.complex64)),
        "slightly_over": lambda: array_map(lambda im: im * 1.01),
        "float64": lambda: array_map(lambda im: im.astype(np.float64)),
        "float16": lambda: array_map(lambda im: im.astype(np.float16)),
        "property_raises": PropertyRaises,
    }
    return table[kind]()


@st.composite
def monitor_cases(draw, image_kinds=None, pose_kinds=None, intrinsics_kinds=None, map_kinds=None):
    """One monitor input: (image, pose, intrinsics, epsilon, map, is_constant_frame, description)."""
    seed = draw(st.integers(0, 2**32 - 1))
    ik = draw(st.sampled_from(image_kinds or GOOD_IMAGE_KINDS * 3 + BAD_IMAGE_KINDS))
    pk = draw(st.sampled_from(pose_kinds or GOOD_POSE_KINDS * 3 + BAD_POSE_KINDS))
    kk = draw(st.sampled_from(intrinsics_kinds or INTRINSICS_KINDS))
    mk = draw(st.sampled_from(map_kinds or MAP_KINDS))
    eps = draw(epsilons())
    sc = tiny()
    T_true = sc.views[seed % len(sc.views)]
    K = make_intrinsics(kk, seed)
    try:
        eps_f = float(eps) if isinstance(eps, float) and 1e-6 < eps < 10 else 0.05
    except (TypeError, ValueError):
        eps_f = 0.05
    image = make_image(ik, seed, K, T_true)
    pose = make_pose_estimate(pk, seed, T_true, eps_f)
    scene_map = make_map(mk)
    desc = f"image={ik} pose={pk} intrinsics={kk} map={mk} epsilon={eps!r:.40} seed={seed}"
    return image, pose, K, eps, scene_map, ik in CONSTANT_KINDS, desc


def examine_monitors(case) -> list[str]:
    """Run all three monitors on one case; the problems found (empty when all is well)."""
    image, pose, K, eps, scene_map, constant, desc = case
    problems = []
    for m in monitors():
        out = attempt(m.check, image, pose, K, eps, scene_map, constant_frame=constant)
        problems += [f"{p}\n  input: {desc}" for p in out.problems]
    return problems


def examine_intrinsics(values) -> list[str]:
    """Intrinsics(*values): a typed error, or an object whose fields are finite and whose size is integral."""
    from verf.errors import InvalidInputError

    try:
        K = Intrinsics(*values)
    except InvalidInputError:
        return []
    except Exception as e:  # noqa: BLE001
        return [f"untyped exception: Intrinsics{tuple(values)!r:.200}: {type(e).__name__}: {e}"]
    problems = []
    if not all(type(getattr(K, f)) is float and math.isfinite(getattr(K, f)) for f in ("fx", "fy", "cx", "cy")):
        problems.append(f"invariant: Intrinsics{values!r:.200} kept a non-float or non-finite field: {K}")
    if not (type(K.width) is int and type(K.height) is int and K.fx > 0 and K.fy > 0):
        problems.append(f"invariant: Intrinsics{values!r:.200} kept a bad size or focal length: {K}")
    for given, kept in ((values[4], K.width), (values[5], K.height)):
        if float(given) != kept:
            problems.append(f"invariant: Intrinsics{values!r:.200} changed the size {given!r} to {kept}")
    for extra in (lambda: Intrinsics.from_dict(K.to_dict()), lambda: Intrinsics.from_K(K.K, K.width, K.height),
                  lambda: K.scaled(max(8, K.width // 2), max(8, K.height // 2))):
        try:
            extra()
        except InvalidInputError:
            pass
        except Exception as e:  # noqa: BLE001
            problems.append(f"untyped exception: derived from {K}: {type(e).__name__}: {e}")
    return problems


# --------------------------------------------------------------------------- files

IMAGE_FILE_KINDS = ["png", "png", "jpg", "png16", "gray", "rgba", "float_tiff", "float64_tiff", "int32_tiff",
                    "int16_tiff", "hdr_tiff", "nan_tiff", "garbage", "empty", "truncated", "missing", "directory",
                    "wrong_size", "tiny_image"]
POSE_FILE_KINDS = ["json", "json", "txt", "json_3x4", "non_utf8", "nested", "json_bool", "json_str", "json_null",
                   "json_nan", "json_inf_literal", "json_list_of_dict", "garbage", "empty", "missing", "huge_number",
                   "far", "bad_rotation", "latin1_txt", "bom"]
INTRINSICS_SPEC_KINDS = ["file", "file", "inline", "inline_float_size", "inline_fraction_size", "inline_inf",
                         "inline_1e400", "inline_nan", "inline_5", "inline_text", "file_list", "file_null",
                         "file_str", "file_infinity", "file_non_utf8", "file_nested", "missing_file", "long", "empty"]
EPSILON_ARGS = ["0.05", "0.05", "0.02", "1e-5", "1e308", "1e400", "nan", "inf", "-0.05", "0", "True", "abc", "",
                "0x10", "1_000", "5e-324", "--help"]
MAP_FILE_KINDS = ["mesh", "mesh", "mesh", "mpi", "builtin_bad", "missing", "garbage", "truncated_mesh",
                  "mutated_mesh", "mutated_mpi", "unknown_suffix", "foreign_npz", "empty"]


def write_image_file(kind: str, folder: Path, seed: int) -> str:
    import cv2

    sc = tiny()
    rng = np.random.default_rng(seed)
    img = sc.sensor_model.apply(sc.world.render(sc.intrinsics, sc.views[seed % 12]), rng)
    bgr = np.ascontiguousarray(img[:, :, ::-1])
    p = folder / f"img_{kind}"
    writers = {
        "png": lambda: cv2.imwrite(str(p.with_suffix(".png")), (bgr * 255).astype(np.uint8)) and ".png",
        "jpg": lambda: cv2.imwrite(str(p.with_suffix(".jpg")), (bgr * 255).astype(np.uint8)) and ".jpg",
        "png16": lambda: cv2.imwrite(str(p.with_suffix(".png")), (bgr * 65535).astype(np.uint16)) and ".png",
        "gray": lambda: cv2.imwrite(str(p.with_suffix(".png")), (bgr[..., 0] * 255).astype(np.uint8)) and ".png",
        "rgba": lambda: cv2.imwrite(str(p.with_suffix(".png")), np.dstack([(bgr * 255).astype(np.uint8),
                                    rng.integers(0, 256, bgr.shape[:2], dtype=np.uint8)])) and ".png",
        "float_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), bgr.astype(np.float32)) and ".tiff",
        "float64_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), bgr.astype(np.float64)) and ".tiff",
        "int32_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), (bgr * 255).astype(np.int32)) and ".tiff",
        "int16_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), (bgr * 255).astype(np.int16)) and ".tiff",
        "hdr_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), bgr.astype(np.float32) * 40) and ".tiff",
        "nan_tiff": lambda: cv2.imwrite(str(p.with_suffix(".tiff")), np.where(bgr > 0.9, np.nan, bgr).astype(np.float32))
        and ".tiff",
        "wrong_size": lambda: cv2.imwrite(str(p.with_suffix(".png")), (bgr[:100] * 255).astype(np.uint8)) and ".png",
        "tiny_image": lambda: cv2.imwrite(str(p.with_suffix(".png")), (bgr[:3, :3] * 255).astype(np.uint8)) and ".png",
    }
    if kind in writers:
        return str(p.with_suffix(writers[kind]()))
    if kind == "garbage":
        p.with_suffix(".png").write_bytes(rng.bytes(int(rng.integers(1, 4000))))
    elif kind == "empty":
        p.with_suffix(".png").write_bytes(b"")
    elif kind == "truncated":
        ok, buf = cv2.imencode(".png", (bgr * 255).astype(np.uint8))
        p.with_suffix(".png").write_bytes(buf.tobytes()[: int(rng.integers(8, len(buf) // 2))])
    elif kind == "directory":
        p.mkdir(exist_ok=True)
        return str(p)
    return str(p.with_suffix(".png"))  # "missing" (and the written ones above)


def write_pose_file(kind: str, folder: Path, seed: int) -> str:
    rng = np.random.default_rng(seed)
    sc = tiny()
    T = sc.views[seed % 12].copy()
    T[:3, 3] += rng.normal(scale=0.05, size=3)
    p = folder / f"pose_{kind}.json"
    body = {
        "json": lambda: json.dumps({"world_from_cam": T.tolist()}),
        "json_3x4": lambda: json.dumps(T[:3].tolist()),
        "nested": lambda: "[" * int(rng.integers(500, 200000)) + "]" * 3,
        "json_bool": lambda: json.dumps({"world_from_cam": np.eye(4, dtype=bool).tolist()}),
        "json_str": lambda: json.dumps({"world_from_cam": [[str(x) for x in r] for r in T.tolist()]}),
        "json_null": lambda: json.dumps({"world_from_cam": None}),
        "json_nan": lambda: json.dumps({"world_from_cam": np.where(np.eye(4) > 0, np.nan, 0).tolist()}),
        "json_inf_literal": lambda: '{"world_from_cam": [[Infinity, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
        "json_list_of_dict": lambda: json.dumps([{"a": 1}] * 4),
        "garbage": lambda: rng.bytes(int(rng.integers(1, 500))),
        "empty": lambda: "",
        "huge_number": lambda: json.dumps(T.tolist()).replace("1.0", "1" + "0" * 400, 1),
        "far": lambda: json.dumps((T + np.pad(np.full((3, 1), 1e20), ((0, 1), (3, 0)))).tolist()),
        "bad_rotation": lambda: json.dumps((T * 2).tolist()),
        "non_utf8": lambda: b"\xff\xfe\xfa" + json.dumps(T.tolist()).encode("utf-16"),
        "bom": lambda: "\ufeff" + json.dumps(T.tolist()),
    }
    if kind in ("txt", "latin1_txt"):
        p = p.with_suffix(".txt")
        text = " ".join(f"{x:.17g}" for x in T.ravel())
        p.write_bytes(text.encode() if kind == "txt" else (text + " \xe9").encode("latin-1"))
        return str(p)
    if kind == "missing":
        return str(p)
    data = body[kind]()
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return str(p)


def write_intrinsics_spec(kind: str, folder: Path, seed: int) -> str:
    rng = np.random.default_rng(seed)
    K = tiny().intrinsics
    d = K.to_dict()
    inline = ",".join(str(d[k]) for k in ("fx", "fy", "cx", "cy", "width", "height"))
    p = folder / f"intr_{kind}.json"
    inline_kinds = {
        "inline": inline,
        "inline_float_size": inline.replace(",252,", ",252.0,"),
        "inline_fraction_size": inline.replace(",252,", ",252.7,"),
        "inline_inf": inline.replace(str(d["fx"]), "inf", 1),
        "inline_1e400": inline.replace(",189", ",1e400"),
        "inline_nan": inline.replace(str(d["cx"]), "nan", 1),
        "inline_5": ",".join(inline.split(",")[:5]),
        "inline_text": "fx,fy,cx,cy,w,h",
        "long": "1," * int(rng.integers(10, 5000)),
        "empty": "",
        "missing_file": str(folder / "nope" / "intrinsics.json"),
    }
    if kind in inline_kinds:
        return inline_kinds[kind]
    files = {
        "file": json.dumps(d),
        "file_list": json.dumps(list(d.values())),
        "file_null": json.dumps(d | {"width": None}),
        "file_str": json.dumps(d | {"fx": "abc"}),
        "file_infinity": json.dumps(d).replace(str(d["fx"]), "Infinity", 1),
        "file_non_utf8": b"\xff\xfe" + json.dumps(d).encode("utf-16-le"),
        "file_nested": '{"fx": ' + "[" * int(rng.integers(500, 100000)),
    }
    data = files[kind]
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return str(p)


@lru_cache(maxsize=4)
def good_map_files(folder: str) -> tuple[str, str]:
    """A mesh map (.npz) of tiny and a small MPI (.pt), written once into folder."""
    from verf.maps.mesh import save_mesh

    f = Path(folder)
    f.mkdir(parents=True, exist_ok=True)
    save_mesh(tiny().map.mesh, f / "map.npz")
    tiny_mpi().save(f / "map.pt")
    return str(f / "map.npz"), str(f / "map.pt")


WEIRD_ARRAYS = [
    lambda rng: np.zeros(0), lambda rng: np.zeros((2, 2)), lambda rng: np.full((3, 3), np.nan),
    lambda rng: np.array("text"), lambda rng: np.array(0.0), lambda rng: np.array(-1.0),
    lambda rng: np.array([1e300, 1e300, 1e300]), lambda rng: np.ones((4, 4, 4)), lambda rng: np.array([True, False]),
    lambda rng: np.array([1 + 1j, 2, 3]), lambda rng: rng.normal(size=(int(rng.integers(1, 6)), int(rng.integers(1, 6)))),
    lambda rng: np.zeros((8, 8, 4), np.float16), lambda rng: np.array([[0.0, 1.0, 0.0, 0.0, 0.0]]),
    lambda rng: np.array([0.5, 0.5]), lambda rng: np.array(7),
]


def write_map_file(kind: str, folder: Path, seed: int) -> str:
    rng = np.random.default_rng(seed)
    mesh_path, mpi_path = good_map_files(str(folder.parent / "maps"))
    p = folder / f"map_{kind}"
    if kind == "mesh":
        return mesh_path
    if kind == "mpi":
        return mpi_path
    if kind == "builtin_bad":
        return "builtin:" + ["nope", "", "tiny/../room", "ROOM"][seed % 4]
    if kind == "missing":
        return str(p.with_suffix(".npz"))
    if kind == "garbage":
        p = p.with_suffix([".npz", ".pt"][seed % 2])
        p.write_bytes(rng.bytes(int(rng.integers(0, 3000))))
        return str(p)
    if kind == "empty":
        p = p.with_suffix(".pt")
        p.write_bytes(b"")
        return str(p)
    if kind == "truncated_mesh":
        data = Path(mesh_path).read_bytes()
        p = p.with_suffix(".npz")
        p.write_bytes(data[: int(rng.integers(1, len(data)))])
        return str(p)
    if kind == "unknown_suffix":
        p = p.with_suffix(".obj")
        p.write_text("v 0 0 0\n")
        return str(p)
    if kind == "foreign_npz":
        p = p.with_suffix(".npz")
        np.savez(p, a=np.zeros(3))
        return str(p)
    if kind == "mutated_mesh":
        with np.load(mesh_path) as z:
            arrays = {k: z[k] for k in z.files}
        for key in rng.choice(sorted(arrays), size=int(rng.integers(1, 3)), replace=False):
            arrays[key] = WEIRD_ARRAYS[int(rng.integers(len(WEIRD_ARRAYS)))](rng)
        p = p.with_suffix(".npz")
        np.savez(p, **arrays)
        return str(p)
    if kind == "mutated_mpi":
        import torch

        payload = tiny_mpi().to_payload()
        meta = json.loads(payload["meta"])
        choice = seed % 8
        if choice == 0:
            payload["tensors"]["alpha"] = torch.empty(4, 1, 49, 65, device="meta")
        elif choice == 1:
            payload["tensors"]["color"] = payload["tensors"]["color"].to(torch.complex64)
        elif choice == 2:
            payload["tensors"]["alpha"] = torch.full((4, 1, 49, 65), float("nan"))
        elif choice == 3:
            meta["depths"] = [float(x) for x in rng.normal(size=4)]
        elif choice == 4:
            meta["ref_intrinsics"] = meta["ref_intrinsics"] | {"width": float(rng.uniform(8, 100))}
        elif choice == 5:
            payload["tensors"]["color"] = torch.zeros(3, 3, 49, 65)
        elif choice == 6:
            payload["meta"] = "[" * 50000
        else:
            payload["version"] = [True, 99, "1", None][seed % 4]
        if choice not in (6,):
            payload["meta"] = json.dumps(meta)
        p = p.with_suffix(".pt")
        torch.save(payload, p)
        return str(p)
    raise ValueError(kind)


@st.composite
def cli_argvs(draw, folder: Path):
    """argv for `verf check`: files of every kind, an epsilon string, a method, sometimes --json."""
    seed = draw(st.integers(0, 2**32 - 1))
    sub = folder / f"case_{seed}"
    sub.mkdir(parents=True, exist_ok=True)
    ik = draw(st.sampled_from(IMAGE_FILE_KINDS))
    pk = draw(st.sampled_from(POSE_FILE_KINDS))
    kk = draw(st.sampled_from(INTRINSICS_SPEC_KINDS))
    mk = draw(st.sampled_from(MAP_FILE_KINDS))
    eps = draw(st.sampled_from(EPSILON_ARGS))
    method = draw(st.sampled_from(["all", "verf-light", "verf-pnp", "disparity"]))
    argv = ["check", write_image_file(ik, sub, seed), write_pose_file(pk, sub, seed),
            write_intrinsics_spec(kk, sub, seed), eps, write_map_file(mk, sub, seed), "--method", method]
    if draw(st.booleans()):
        argv.append("--json")
    return argv


def examine_cli(argv: list[str]) -> list[str]:
    """verf.cli.main(argv) in-process: no exception escapes, no traceback printed, exit code 0, 1 or 2."""
    from verf.cli import main

    out, err = io.StringIO(), io.StringIO()
    problems = []
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    except SystemExit as e:  # tyro's usage errors
        rc = e.code if isinstance(e.code, int) else 2
    except Exception as e:  # noqa: BLE001
        return [f"cli traceback: main({argv!r:.400}) raised {type(e).__name__}: {e}\n{traceback.format_exc(limit=-6)}"]
    OUTCOMES[f"cli exit {rc}"] += 1
    if "Traceback (most recent call last)" in err.getvalue() + out.getvalue():
        problems.append(f"cli traceback: printed by main({argv!r:.400}):\n{err.getvalue()[-2000:]}")
    if rc not in (0, 1, 2, 3):
        problems.append(f"cli exit: main({argv!r:.400}) returned {rc!r}")
    if rc in (0, 2) and "--json" in argv and "--help" not in argv and out.getvalue().strip().startswith("["):
        try:
            json.loads(out.getvalue(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        except ValueError as e:
            problems.append(f"non-finite: `verf check --json` printed non-strict JSON ({e}) for {argv!r:.400}")
    return problems


def examine_cli_process(argv: list[str], timeout: float = 120.0) -> list[str]:
    """`python -m verf.cli ...` as a real process: no traceback on stderr, exit code 0, 1 or 2."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    try:
        r = subprocess.run([sys.executable, "-m", "verf.cli", *argv], capture_output=True, text=True, timeout=timeout,
                           env=env, errors="replace")
    except subprocess.TimeoutExpired:
        return [f"cli exit: `verf {' '.join(argv)[:300]}` did not finish in {timeout:.0f} s"]
    problems = []
    OUTCOMES[f"process exit {r.returncode}"] += 1
    if "Traceback (most recent call last)" in r.stderr + r.stdout:
        problems.append(f"cli traceback: `verf {' '.join(argv)[:300]}` printed:\n{r.stderr[-2000:]}")
    if r.returncode not in (0, 1, 2):
        problems.append(f"cli exit: `verf {' '.join(argv)[:300]}` exited {r.returncode}:\n{r.stderr[-1000:]}")
    return problems


@st.composite
def map_file_cases(draw, folder: Path):
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["mutated_mesh", "mutated_mesh", "mutated_mpi", "garbage", "truncated_mesh",
                                 "foreign_npz", "empty", "mesh", "mpi"]))
    sub = folder / f"mapcase_{seed}"
    sub.mkdir(parents=True, exist_ok=True)
    return write_map_file(kind, sub, seed), seed


def examine_map_file(path: str, seed: int) -> list[str]:
    """Load a map file (mesh or MPI) and render it once: typed errors only, and a finite render in [0, 1]."""
    from verf.maps.mesh import MeshMap, load_mesh
    from verf.maps.mpi import load_mpi

    def load_and_render():
        m = MeshMap(load_mesh(path)) if path.endswith(".npz") else load_mpi(path, device="cpu")
        sc = tiny()
        K = sc.intrinsics.scaled(64, 48)
        img = m.render(K, sc.views[seed % 12])
        if not (isinstance(img, np.ndarray) and img.shape == (48, 64, 3) and np.all(np.isfinite(img))
                and img.min() >= 0 and img.max() <= 1):
            raise AssertionError(f"render of a loaded map broke the contract: {getattr(img, 'shape', img)}")

    return [f"{p} (file {path})" for p in attempt(load_and_render).problems]
