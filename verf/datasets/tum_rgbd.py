"""TUM RGB-D folders: colour and depth images listed by time stamp, with a TUM ground-truth trajectory.

A folder holds (the TUM RGB-D benchmark's layout):

- ``rgb.txt`` and ``depth.txt``: ``timestamp filename`` lines (``#`` comments), file names relative
  to the folder (``rgb/1305031102.175304.png``);
- ``groundtruth.txt`` (or any TUM trajectory file given as ``trajectory``): ``timestamp tx ty tz qx
  qy qz qw``, world_from_cam of the colour camera's optical frame, read with
  :func:`verf.monitoring.tum.read_tum`;
- ``intrinsics.json`` (or a file given as ``intrinsics``): verf's fields ``fx fy cx cy width
  height`` (OpenCV pixel centres), optionally OpenCV distortion ``k1 k2 p1 p2 k3`` and
  ``depth_scale``.

Depth images are 16-bit single-channel PNGs registered to the colour camera, holding
``depth_scale`` (default 5000) per metre along the optical axis, 0 where the sensor has no depth.

Pairing. Each colour frame (after ``stride``) takes the nearest depth image and the nearest
ground-truth pose in time, each within ``max_time_diff`` seconds (default 0.02 s, the TUM tools'
default), with :func:`verf.monitoring.association.associate` (no interpolation, as everywhere in
verf). A frame with no depth or no pose within the tolerance is dropped, with one warning that
counts them, as TUM's associate.py drops them (motion capture loses the markers, a tracker starts
late); more than half the frames unmatched is a DatasetError that says how many, and so is any with
``skip_unmatched=False``. The held-out rule (index % 8 == 0) applies to the frames used, after the
stride and the drops.

Distortion is removed from colour (bilinear) and depth (nearest neighbour, so that no depth is
invented at object edges; samples from outside the image are missing, 0) with the same map onto the
pinhole camera with the same K. ``near_far`` per frame are the 0.1 and 99.9 percentiles of its
valid depth. Units are metres.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import cv2
import numpy as np

from verf.camera import Intrinsics
from verf.datasets.base import PosedImages, read_image, require_file
from verf.errors import DatasetError, InvalidInputError

DEPTH_SCALE = 5000.0
"""TUM RGB-D's depth PNG scale: value 5000 is one metre."""
MAX_TIME_DIFF = 0.02
"""Default pairing tolerance, seconds (the TUM tools' associate.py default)."""
MAX_UNMATCHED = 0.5
"""Frames with no depth or pose are dropped (a motion-capture gap, a tracker that started late) while at most this
fraction of the frames has none; more is refused, as a trajectory or depth list from another recording."""
DIST_KEYS = ("k1", "k2", "p1", "p2", "k3")
"""OpenCV radial-tangential distortion, in OpenCV's order."""


def is_tum_rgbd_dir(path: str | Path) -> bool:
    """True if ``path`` is a folder with ``rgb.txt`` and ``depth.txt``."""
    p = Path(path)
    return p.is_dir() and (p / "rgb.txt").is_file() and (p / "depth.txt").is_file()


def read_list(path: Path, what: str) -> tuple[np.ndarray, list[str]]:
    """A TUM ``timestamp filename`` list (rgb.txt, depth.txt), sorted by time.

    Written here: the format is two columns of text that no library owns (TUM's tools parse it by hand too).
    """
    require_file(path, f"{what} list ('timestamp filename' lines)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read {path} as text ('timestamp filename' lines): {e}") from None
    times, names = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {line!r}")
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: {parts[0]!r} is not a time stamp in seconds") from None
        if not math.isfinite(t):
            raise DatasetError(f"{path}:{lineno}: non-finite time stamp")
        times.append(t)
        names.append(parts[1])
    if not times:
        raise DatasetError(f"{path} lists no {what} ('timestamp filename' lines)")
    order = np.argsort(times, kind="stable")
    ts = np.asarray(times)[order]
    if len(ts) > 1 and np.any(np.diff(ts) == 0):
        dup = ts[np.nonzero(np.diff(ts) == 0)[0][0]]
        raise DatasetError(f"{path}: two {what} share the time stamp {dup!r}")
    return ts, [names[i] for i in order]


OTHER_DISTORTION_KEYS = ("k4", "k5", "k6", "s1", "s2", "s3", "s4", "tauX", "tauY", "d", "D", "dist", "distortion",
                         "distortion_coefficients", "dist_coeffs", "distortion_coeffs", "K1", "K2", "K3", "P1", "P2")
"""Keys of other camera files (OpenCV's 8- and 12-coefficient and fisheye models, ROS CameraInfo's D) that verf does
not read: a file with any of them is refused rather than read as an undistorted pinhole."""
PINHOLE_MODELS = ("pinhole", "opencv", "plumb_bob", "radtan", "radial-tangential", "brown")
"""Camera or distortion model names that mean verf's pinhole with OpenCV k1 k2 p1 p2 k3; a file naming another model
(fisheye, equidistant, ...) is refused."""


def _refuse_other_lens(path: Path, data) -> None:
    """A camera file with skew or another lens model is refused, never read as verf's pinhole."""
    other = [k for k in OTHER_DISTORTION_KEYS if isinstance(data, dict) and k in data]
    if isinstance(data, dict):
        other += [f"{k}: {data[k]!r}" for k in ("camera_model", "distortion_model", "model")
                  if k in data and str(data[k]).lower() not in PINHOLE_MODELS]
        skew = next((k for k in ("skew", "s") if data.get(k) not in (None, 0, 0.0)), None)
        if skew is not None:
            raise DatasetError(f"{path}: {skew} {data[skew]!r}: verf's pinhole has no skew (its pixels' axes are "
                               "perpendicular); resample the images onto a camera without skew first")
    if other:
        raise DatasetError(f"{path}: {', '.join(other)} not read; verf takes a pinhole (fx fy cx cy width height) "
                           "with OpenCV's k1 k2 p1 p2 k3 (0 where absent): undistort the images with the other "
                           "model first, or give its first five coefficients as k1 k2 p1 p2 k3")


def read_intrinsics(path: Path) -> tuple[Intrinsics, np.ndarray, float | None]:
    """(pinhole intrinsics, OpenCV distortion (k1, k2, p1, p2, k3), depth scale or None) from a JSON file."""
    require_file(path, "intrinsics (JSON with fx, fy, cx, cy, width, height, optionally k1 k2 p1 p2 k3, depth_scale)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot parse {path} as JSON: {e}") from None
    _refuse_other_lens(path, data)
    try:
        K = Intrinsics.from_dict(data)
    except InvalidInputError as e:
        raise DatasetError(f"{path}: {e}") from None
    dist = np.zeros(5)
    for i, key in enumerate(DIST_KEYS):
        v = data.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DatasetError(f"{path}: distortion {key} must be a finite number, got {v!r}")
        dist[i] = float(v)
    scale = data.get("depth_scale")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))
                              or not math.isfinite(scale) or scale <= 0):
        raise DatasetError(f"{path}: depth_scale must be a positive number (units per metre), got {scale!r}")
    return K, dist, None if scale is None else float(scale)


DATASET_MEMORY_SHARE = 0.8
"""A TUM RGB-D run whose frames, as verf holds them (float32 colour and depth), would fill more than this share of
the memory free now is refused before it loads, with the --data.stride that fits: otherwise the system kills the
command for memory part way through, with no message (a 3,000-frame Kinect run is about 15 GB)."""
SUGGESTED_MEMORY_SHARE = 0.4
"""The share of free memory the suggested --data.stride leaves the frames: the fit or the checks need the rest."""


def free_memory_bytes() -> int | None:
    """Memory the system can give this process now (Linux: MemAvailable; elsewhere the free pages; None: unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _check_memory(path: Path, camera: Intrinsics, stride: int) -> None:
    """Refuse a TUM RGB-D run too long to hold in this machine's memory, naming the --data.stride that fits: verf holds
    every frame as float32 colour and depth."""
    free = free_memory_bytes()
    if free is None:
        return
    total = len(read_list(path / "rgb.txt", "colour images")[0])
    pixels = int(camera.width) * int(camera.height)
    per_frame = pixels * 16  # float32 RGB and depth

    def size(n_bytes: float) -> str:
        return f"{n_bytes / 1e9:.1f} GB" if n_bytes >= 1e8 else f"{n_bytes / 1e6:.0f} MB"

    def frames(stride: int) -> int:
        return -(-total // stride)

    if frames(stride) * per_frame <= DATASET_MEMORY_SHARE * free:
        return
    held = "as verf holds them (float32 colour and depth)"
    used = "" if stride == 1 else f" ({frames(stride)} read with --data.stride {stride})"
    said = f"{path} holds {total} frames{used}, about {size(frames(stride) * per_frame)} {held}, and this " \
           f"machine has {size(free)} free"
    if per_frame > SUGGESTED_MEMORY_SHARE * free:
        raise DatasetError(f"{said}: not even one frame fits; free memory")
    stride = next(s for s in range(stride, total + 1) if frames(s) * per_frame <= SUGGESTED_MEMORY_SHARE * free)
    raise DatasetError(
        f"{said}: give --data.stride {stride} ({frames(stride)} frames, {size(frames(stride) * per_frame)}), the same "
        "to every command that reads this folder (its held-out frames are then the same)")


def check_folder(folder: str | Path, intrinsics: str | Path | None = None, stride: int = 1) -> None:
    """What can be refused before a TUM RGB-D folder's frames load, with what to do: a folder without its camera (a
    sequence as the benchmark publishes it: the message gives the published calibration where the folder's name
    says its Kinect), a camera file with skew or another lens model, and a run too long for the free memory.
    :func:`load_tum_rgbd` runs it first; the commands run it before anything else."""
    root = Path(folder)
    if intrinsics is None and not (root / "intrinsics.json").exists():
        from verf.datasets.tum_calibration import benchmark_setup, published_intrinsics

        published = published_intrinsics(root)
        hint = (f"; the TUM RGB-D benchmark publishes {benchmark_setup(root)}'s colour camera as "
                f"{json.dumps(published)}, which is that file's text" if published else
                "; a benchmark sequence's camera is on the benchmark's page, per Kinect setup (Freiburg 1, 2, 3)")
        raise DatasetError(f"{root} is a TUM RGB-D folder without its camera: write {root / 'intrinsics.json'} "
                           "(fx fy cx cy width height, and OpenCV's k1 k2 p1 p2 k3 for a lens with distortion) "
                           f"or give --data.intrinsics FILE{hint}")
    camera, _, _ = read_intrinsics(Path(intrinsics) if intrinsics is not None else root / "intrinsics.json")
    _check_memory(root, camera, stride)


def read_depth(path: Path, scale: float) -> np.ndarray:
    """A 16-bit depth PNG -> float32 metres (0 = missing); DatasetError for a missing or non-16-bit file."""
    require_file(path, f"depth image (16-bit PNG, {scale:g} per metre)")
    try:
        data = np.frombuffer(path.read_bytes(), np.uint8)
    except OSError as e:
        raise DatasetError(f"cannot read depth image {path}: {e.strerror or e}") from None
    raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if raw is None:
        raise DatasetError(f"cannot decode depth image {path}: it must be a 16-bit single-channel PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        kind = f"{raw.dtype} with {1 if raw.ndim == 2 else raw.shape[2]} channel(s)"
        raise DatasetError(
            f"depth image {path} is {kind}; it must be a 16-bit single-channel PNG holding depth x {scale:g} "
            "(an 8-bit image cannot hold depth: is it a colour image or a visualisation?)"
        )
    return raw.astype(np.float32) / np.float32(scale)


def _pair(times: np.ndarray, other: np.ndarray, tol: float, what: str, source: Path, skip: bool) -> np.ndarray:
    """Index into ``other`` of the nearest time within tol per colour frame, -1 where none is; DatasetError when
    any is missing and ``skip`` is False, or when more than half are missing (a trajectory or depth list that is
    not from this recording, or time stamps in other units)."""
    from verf.monitoring.association import associate

    idx = associate(times, other, tol)
    bad = np.nonzero(idx < 0)[0]
    if len(bad) and (not skip or len(bad) > MAX_UNMATCHED * len(times)):
        k = int(bad[0])
        gap = float(np.min(np.abs(other - times[k])))
        need = (f"{source.name} must hold a {what} within the tolerance of every frame used: raise the tolerance "
                "(--data.max-time-diff, max_time_diff=), trim rgb.txt, or let verf drop such frames (the default; "
                "skip_unmatched=True)") if not skip else \
            (f"{source.name} must hold a {what} within the tolerance of at least {1 - MAX_UNMATCHED:.0%} of the "
             f"frames (fewer is not a gap in the recording): is it from the same recording, with time stamps in "
             "seconds?")
        raise DatasetError(
            f"{len(bad)} of {len(times)} colour frames have no {what} in {source} within {tol:g} s "
            f"(first: time stamp {times[k]:.6f}, nearest {what} {gap:.3f} s away); {need}"
        )
    return idx


def _undistort_depth(depth: np.ndarray, maps) -> np.ndarray:
    if maps is None:
        return depth
    return cv2.remap(depth, maps[0], maps[1], interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0.0)


def load_tum_rgbd(
    folder: str | Path,
    trajectory: str | Path | None = None,
    intrinsics: str | Path | None = None,
    depth_scale: float | None = None,
    stride: int = 1,
    max_time_diff: float = MAX_TIME_DIFF,
    skip_unmatched: bool = True,
) -> PosedImages:
    """Load a TUM RGB-D folder (see the module docstring) as PosedImages with ``depths`` and ``timestamps``.

    Args:
        folder: The folder with rgb.txt, depth.txt and (by default) groundtruth.txt and intrinsics.json.
        trajectory: A TUM trajectory file to pose the frames with instead of ``folder/groundtruth.txt``.
        intrinsics: A JSON file (fx, fy, cx, cy, width, height; k1 k2 p1 p2 k3; depth_scale) instead of
            ``folder/intrinsics.json``.
        depth_scale: Depth PNG values per metre; default the intrinsics file's ``depth_scale``, else 5000.
        stride: Use every stride-th colour frame (1: all).
        max_time_diff: Pairing tolerance in seconds for depth and ground truth.
        skip_unmatched: Drop colour frames with no depth or no pose within the tolerance, with a warning that counts
            them, while at most half the frames have none (False: refuse any).
    """
    from verf.datasets.transforms_json import undistort
    from verf.monitoring.tum import read_tum

    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"TUM RGB-D folder {root} does not exist")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise DatasetError(f"stride must be a whole number >= 1, got {stride!r}")
    if isinstance(max_time_diff, bool) or not isinstance(max_time_diff, (int, float)) \
            or not math.isfinite(max_time_diff) or max_time_diff < 0:
        raise DatasetError(f"max_time_diff must be a number of seconds >= 0, got {max_time_diff!r}")
    check_folder(root, intrinsics, stride)
    K, dist, file_scale = read_intrinsics(Path(intrinsics) if intrinsics is not None else root / "intrinsics.json")
    scale = float(depth_scale if depth_scale is not None else file_scale if file_scale is not None else DEPTH_SCALE)
    if not math.isfinite(scale) or scale <= 0:
        raise DatasetError(f"depth_scale must be a positive number (depth PNG values per metre), got {depth_scale!r}")
    rgb_t, rgb_names = read_list(root / "rgb.txt", "colour images")
    depth_t, depth_names = read_list(root / "depth.txt", "depth images")
    traj_path = Path(trajectory) if trajectory is not None else root / "groundtruth.txt"
    require_file(traj_path, "ground truth trajectory ('timestamp tx ty tz qx qy qz qw' lines; or pass trajectory=)")
    traj = read_tum(traj_path)
    rgb_t, rgb_names = rgb_t[::stride], rgb_names[::stride]
    d_idx = _pair(rgb_t, depth_t, max_time_diff, "depth image", root / "depth.txt", skip_unmatched)
    p_idx = _pair(rgb_t, traj.timestamps, max_time_diff, "ground-truth pose", traj_path, skip_unmatched)
    keep = np.nonzero((d_idx >= 0) & (p_idx >= 0))[0]
    if len(keep) == 0:
        raise DatasetError(
            f"no colour frame of {root / 'rgb.txt'} has both a depth image and a ground-truth pose within "
            f"{max_time_diff:g} s; are the time stamps of {traj_path.name} from the same recording?"
        )
    if len(keep) < len(rgb_t):
        warnings.warn(f"{root}: dropped {len(rgb_t) - len(keep)} of {len(rgb_t)} colour frames with no depth or "
                      f"pose within {max_time_diff:g} s", stacklevel=2)
    maps = None
    if np.any(dist):
        maps = cv2.initUndistortRectifyMap(K.K, dist, None, K.K, (K.width, K.height), cv2.CV_32FC1)
    images, depths, names = [], [], []
    for i in keep:
        f = root / rgb_names[i]
        img = read_image(f)
        if img.shape[:2] != K.shape:
            raise DatasetError(f"{f} is {img.shape[1]}x{img.shape[0]} but the intrinsics are for {K.width}x{K.height}")
        dpath = root / depth_names[d_idx[i]]
        d = read_depth(dpath, scale)
        if d.shape != K.shape:
            raise DatasetError(
                f"depth image {dpath} is {d.shape[1]}x{d.shape[0]} but the colour images are {K.width}x{K.height}; "
                "depth must be registered to the colour camera (same size)"
            )
        images.append(undistort(img, K, dist))
        depths.append(_undistort_depth(d, maps))
        names.append(Path(rgb_names[i]).name)
    near_far = []
    for d in depths:
        z = d[d > 0]
        near_far.append(np.percentile(z, [0.1, 99.9]) if z.size else (np.nan, np.nan))
    near_far = np.array(near_far)
    if np.isnan(near_far).any():
        ok = ~np.isnan(near_far[:, 0])
        near_far = np.where(np.isnan(near_far), [near_far[ok, 0].min(), near_far[ok, 1].max()], near_far) \
            if ok.any() else None
    return PosedImages(
        name=root.resolve().name,
        images=images,
        intrinsics=[K] * len(images),
        world_from_cam=traj.world_from_cam[p_idx[keep]],
        units="metres (TUM RGB-D ground truth)",
        near_far=near_far,
        image_names=names,
        depths=depths,
        timestamps=rgb_t[keep],
    )
