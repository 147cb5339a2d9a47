"""A recorded run, whatever it came from: frames in time order, each with an image, the estimate
(or the reason there is none) and optionally the truth; plus the camera, the map and epsilon.

Images are loaded lazily, by index, through an image source that worker processes receive once.
"""

from __future__ import annotations

import math
import mmap
import os
import re
import threading
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.datasets.options import DatasetOptions
from verf.errors import DatasetError, InvalidImageError, InvalidInputError
from verf.monitoring.association import associate
from verf.monitoring.tum import Trajectory, read_tum
from verf.poses import camera_centre, check_pose, invert, rotation_angle_deg

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class PathImages:
    """Images from files."""

    def __init__(self, paths):
        self.paths = [str(p) for p in paths]

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, i: int) -> np.ndarray:
        from verf.io import read_image

        return read_image(self.paths[i])

    def name(self, i: int) -> str:
        return self.paths[i]


class ArrayImages:
    """Images held in memory: uint8 RGB (decoded bag messages), or float32 RGB in [0, 1] (a dataset reader's
    undistorted images), returned as float32 RGB.

    Sent to worker processes, the frames are not copied into each: the first pickling writes them once to a
    temporary file (removed when this object goes, or by the next run after a crash), and every worker maps that file
    read-only, so the pool shares one copy through the page cache. The file is in the temporary folder (``TMPDIR``);
    where that is a tmpfs, the file is one more copy in memory. Where it cannot be written (too little free space),
    each worker gets its own copy, as said once on stderr."""

    def __init__(self, images):
        self.images = list(images)
        self._shared: tuple[str, list] | None = None  # (file, [(offset, shape, dtype), ...]) once written
        self._mapped = False  # a worker's: the images are views of the shared file
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> np.ndarray:
        im = self.images[i]
        if im.dtype == np.float32:
            return np.array(im) if self._mapped else im  # a copy of a mapped frame: it is the caller's to change
        return im.astype(np.float32) / 255.0

    def __getstate__(self):
        with self._lock:
            if self._shared is None and not self._mapped:
                self._shared = _write_frames(self.images)
                if self._shared is not None:
                    weakref.finalize(self, _remove, self._shared[0])  # also at exit
        if self._shared is None:
            return {"images": self.images}
        return {"file": self._shared[0], "layout": self._shared[1]}

    def __setstate__(self, state):
        self._lock = threading.Lock()
        if "images" in state:
            self.images, self._shared, self._mapped = state["images"], None, False
            return
        self._shared, self._mapped = (state["file"], state["layout"]), True
        self.images = []
        if not state["layout"]:
            return
        size = max(off + int(np.prod(shape)) * np.dtype(dtype).itemsize for off, shape, dtype in state["layout"])
        with open(state["file"], "rb") as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
        self.images = [np.ndarray(shape, np.dtype(dtype), buffer=mm, offset=off) if mm is not None
                       else np.zeros(shape, np.dtype(dtype)) for off, shape, dtype in state["layout"]]


FRAMES_FILE_PREFIX = "verf-frames-"
"""Shared frames files are named ``verf-frames-HOST-PID-XXXX.bin`` in the temporary folder, PID the process on HOST
that wrote them: a file whose process is gone (killed before it could remove it) is removed by the next run on that
host that writes one. (Containers that share a temporary folder have their own host names.)"""
FRAMES_ALIGN = 64
"""Each frame starts at a multiple of this many bytes of the file (aligned float32 views, whatever came before)."""


def _write_frames(images) -> tuple[str, list] | None:
    """Write the frames one after another to a temporary file; -> (its path, their layout); None (copies instead)
    when it cannot be written."""
    import shutil
    import sys
    import tempfile

    _remove_orphans(Path(tempfile.gettempdir()))
    arrays = [np.ascontiguousarray(im) for im in images]
    layout, offset = [], 0
    for a in arrays:
        layout.append((offset, a.shape, a.dtype.str))
        offset += -(-a.nbytes // FRAMES_ALIGN) * FRAMES_ALIGN
    path = None
    try:
        free = shutil.disk_usage(tempfile.gettempdir()).free
        if offset > 0.9 * free:
            raise OSError(f"{offset / 1e9:.2f} GB needed, {free / 1e9:.2f} GB free in {tempfile.gettempdir()}")
        fd, path = tempfile.mkstemp(prefix=f"{FRAMES_FILE_PREFIX}{_host()}-{os.getpid()}-", suffix=".bin")
        with os.fdopen(fd, "wb") as f:
            for (off, _, _), a in zip(layout, arrays):
                f.seek(off)
                f.write(a.reshape(-1).view(np.uint8).data)
            f.truncate(offset)
    except OSError as e:
        print(f"warning: the frames could not be written for the worker processes to share ({e}); each worker "
              "gets its own copy", file=sys.stderr)
        if path is not None:
            _remove(path)
        return None
    return path, layout


def _host() -> str:
    import socket

    return re.sub(r"[^A-Za-z0-9]+", "_", socket.gethostname())[:40] or "host"


def _remove_orphans(folder: Path) -> None:
    """Remove shared frames files of this host whose writing process no longer runs (on Linux and macOS: testing a
    process with signal 0 is not possible on Windows)."""
    if os.name != "posix":
        return
    prefix = f"{FRAMES_FILE_PREFIX}{_host()}-"
    for f in folder.glob(f"{prefix}*-*.bin"):
        try:
            pid = int(f.name[len(prefix):].split("-", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _alive(pid):
            _remove(str(f))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


class UndistortedImages:
    """Another source's frames resampled onto the pinhole camera with the same K (OpenCV distortion k1 k2 p1 p2 k3,
    as ``verf.datasets.transforms_json.undistort`` does for the dataset readers), one frame at a time."""

    def __init__(self, images, intrinsics: Intrinsics, distortion: np.ndarray):
        self.images, self.intrinsics, self.distortion = images, intrinsics, np.asarray(distortion, np.float64)

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> np.ndarray:
        from verf.datasets.transforms_json import undistort

        image = self.images.load(i)
        if image.shape[:2] != self.intrinsics.shape:  # remap would silently crop or pad it to the camera's size
            raise InvalidImageError(f"it is {image.shape[1]}x{image.shape[0]}, the camera "
                                    f"{self.intrinsics.width}x{self.intrinsics.height}")
        return undistort(image, self.intrinsics, self.distortion)

    def name(self, i: int) -> str:
        inner = getattr(self.images, "name", None)
        return inner(i) if callable(inner) else f"frame {i}"


def _undistorted(images, intrinsics: Intrinsics, distortion: np.ndarray | None):
    return UndistortedImages(images, intrinsics, distortion) if distortion is not None and np.any(distortion) else images


@dataclass
class RecordedRun:
    """Everything `verf monitor` needs, in verf's conventions (world_from_cam, OpenCV camera frame)."""

    name: str
    timestamps: np.ndarray  # (N,) seconds, the images' times, sorted
    images: object  # an image source: load(i) -> float32 RGB (H, W, 3)
    world_from_est: list  # N entries: (4, 4) world_from_cam estimate, or None (no estimate within tolerance)
    intrinsics: Intrinsics
    epsilon: float
    map_spec: object
    """A map object, or a spec for verf.io.load_map (a file path or builtin:NAME): what workers render."""
    world_from_gt: list | None = None
    """N entries: the true world_from_cam, or None where no truth was associated. None: no ground truth."""
    units: str = ""
    source: str = ""
    """Where it came from, for the report."""
    notes: list[str] = field(default_factory=list)
    events: dict = field(default_factory=dict)
    """Known events of a built-in run (drift start, relocalisations, jump, dropout), frame indices."""
    missing_reason: list = field(default_factory=list)
    """Per frame: why there is no estimate (when world_from_est[i] is None)."""

    def __len__(self) -> int:
        return len(self.timestamps)

    def true_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """(position error, rotation error in degrees) per frame; NaN where the estimate or the truth is missing."""
        n = len(self)
        pos, rot = np.full(n, np.nan), np.full(n, np.nan)
        if self.world_from_gt is None:
            return pos, rot
        for i, (Te, Tg) in enumerate(zip(self.world_from_est, self.world_from_gt)):
            if Te is None or Tg is None:
                continue
            pos[i] = float(np.linalg.norm(camera_centre(Te) - camera_centre(Tg)))
            rot[i] = rotation_angle_deg((invert(Tg) @ Te)[:3, :3])
        return pos, rot


def apply_cam_from_body(poses, cam_from_body: np.ndarray | None):
    """world_from_body -> world_from_cam = world_from_body @ inv(cam_from_body); None entries stay None."""
    if cam_from_body is None:
        return list(poses)
    body_from_cam = invert(check_pose(cam_from_body, "cam_from_body"))
    return [None if T is None else T @ body_from_cam for T in poses]


def associate_run(image_times, traj: Trajectory, tolerance: float, what: str = "estimate"):
    """Poses for each image time (None where none is within tolerance) and the reasons."""
    idx = associate(image_times, traj.timestamps, tolerance)
    poses, reasons = [], []
    for t, j in zip(image_times, idx):
        if j < 0:
            k = int(np.argmin(np.abs(traj.timestamps - t)))
            dt = abs(traj.timestamps[k] - t)
            poses.append(None)
            reasons.append(f"no {what} within {tolerance:g} s of the image (nearest {dt:.3f} s away)")
        else:
            poses.append(traj.world_from_cam[j])
            reasons.append(None)
    return poses, reasons, idx


_NUM = re.compile(r"[-+]?\d+(?:\.\d+)?")


def image_folder_times(folder: Path) -> tuple[np.ndarray, list[Path]]:
    """Image time stamps and paths: from a TUM-style list (rgb.txt / images.txt: 'timestamp filename')
    when the folder has one, else from each file name (e.g. 1305031102.175304.png)."""
    if not folder.is_dir():
        raise DatasetError(f"image folder not found: {folder}")
    for listname in ("rgb.txt", "images.txt", "times.txt"):
        lst = folder / listname
        if lst.is_file():
            times, paths = [], []
            for lineno, line in enumerate(lst.read_text().splitlines(), 1):
                line = line.split("#", 1)[0].strip()
                if not line:
                    continue
                parts = line.split()
                if len(parts) < 2:
                    raise DatasetError(f"{lst}:{lineno}: expected 'timestamp filename'")
                try:
                    times.append(float(parts[0]))
                except ValueError:
                    raise DatasetError(f"{lst}:{lineno}: {parts[0]!r} is not a time stamp") from None
                if not math.isfinite(times[-1]):
                    raise DatasetError(f"{lst}:{lineno}: the time stamp {parts[0]!r} is not a finite number of seconds")
                p = folder / parts[1]
                if not p.is_file():
                    raise DatasetError(f"{lst}:{lineno}: image {p} not found")
                paths.append(p)
            break
    else:
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DatasetError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        times, paths = [], []
        for p in files:
            m = _NUM.fullmatch(p.stem)
            if m is None:
                raise DatasetError(
                    f"cannot read a time stamp from the file name {p.name!r}: name images by their time in seconds "
                    f"(1305031102.175304.png) or add rgb.txt with 'timestamp filename' lines")
            times.append(float(p.stem))
            paths.append(p)
    if not times:
        raise DatasetError(f"{folder}: the image list is empty")
    order = np.argsort(times, kind="stable")
    ts = np.asarray(times)[order]
    same = np.nonzero(np.diff(ts) == 0)[0]
    if len(same):  # which photo is the frame at that time? Not guessed (a trajectory's duplicate stamps are refused too)
        a, b = paths[order[same[0]]].name, paths[order[same[0] + 1]].name
        raise DatasetError(f"{folder}: the images {a} and {b} share the time stamp {float(ts[same[0]])!r}; each frame "
                           "needs its own")
    return ts, [paths[i] for i in order]


def folder_run(images: Path, trajectory: Path, intrinsics: Intrinsics, epsilon: float, map_spec: str,
               tolerance: float, ground_truth: Path | None = None, cam_from_body: np.ndarray | None = None,
               distortion: np.ndarray | None = None) -> RecordedRun:
    """An image folder + a TUM trajectory (+ optional TUM ground truth); ``distortion`` (OpenCV k1 k2 p1 p2 k3 of
    ``intrinsics``): each frame is undistorted onto the pinhole camera with the same K."""
    times, paths = image_folder_times(Path(images))
    frames = _undistorted(PathImages(paths), intrinsics, distortion)
    run = _assemble(f"{Path(images).name}", times, frames, read_tum(trajectory), intrinsics, epsilon, map_spec,
                    tolerance, ground_truth, cam_from_body, f"images {images}, trajectory {trajectory}")
    run.notes.extend(_distortion_note(frames))
    return run


def _distortion_note(frames) -> list[str]:
    if not isinstance(frames, UndistortedImages):
        return []
    k = ", ".join(f"{n} {v:.6g}" for n, v in zip(("k1", "k2", "p1", "p2", "k3"), frames.distortion))
    return [f"each frame was undistorted onto the pinhole camera (OpenCV distortion {k})"]


def bag_run(bag: Path, intrinsics: Intrinsics | None, epsilon: float, map_spec: str, tolerance: float,
            ground_truth: Path | None = None, cam_from_body: np.ndarray | None = None, image_topic: str | None = None,
            pose_topic: str | None = None, camera_info_topic: str | None = None,
            distortion: np.ndarray | None = None) -> RecordedRun:
    """A ROS 1 / ROS 2 bag or an MCAP file (+ optional TUM ground truth); ``distortion`` (OpenCV k1 k2 p1 p2 k3 of
    ``intrinsics``, given in place of the bag's CameraInfo): each frame is undistorted onto its pinhole camera."""
    from verf.monitoring.rosbag import read_bag

    b = read_bag(bag, image_topic, pose_topic, camera_info_topic)
    intr = intrinsics or b.intrinsics
    if intr is None:
        raise InvalidInputError(f"bag {bag} has no CameraInfo topic: give --intrinsics")
    h, w = b.images[0].shape[:2]
    if (h, w) != intr.shape:
        raise InvalidInputError(f"the bag's images are {w}x{h} but the intrinsics are for {intr.width}x{intr.height}")
    frames = _undistorted(ArrayImages(b.images), intr, distortion if intrinsics is not None else None)
    run = _assemble(Path(bag).name, b.image_times, frames, Trajectory(b.pose_times, b.world_from_cam),
                    intr, epsilon, map_spec, tolerance, ground_truth, cam_from_body,
                    f"bag {bag} (image {b.topics['image']}, pose {b.topics['pose']}, camera info {b.topics['camera_info']})")
    run.notes.extend(b.notes + _distortion_note(frames))
    return run


def dataset_run(dataset: Path, trajectory: Path, epsilon: float, map_spec: str, tolerance: float,
                ground_truth: Path | None = None, cam_from_body: np.ndarray | None = None,
                frames: int | None = None, options: DatasetOptions = DatasetOptions()) -> RecordedRun:
    """A posed image dataset (a TUM RGB-D folder, a COLMAP model, a transforms.json or an LLFF scene, read by
    :func:`verf.datasets.options.read_dataset` as `verf evaluate --dataset` reads it) + a TUM estimate trajectory.

    The images are the reader's (undistorted onto its pinhole camera), the camera is the dataset's, and the
    truth is the dataset's own poses (world_from_cam), unless ``ground_truth`` (a TUM file, associated by time and
    put through ``cam_from_body`` like the estimate) is given. Frame times: a TUM RGB-D folder's rgb.txt time
    stamps; a dataset without time stamps times frame i at i (seconds), in the reader's image order, so the
    trajectory's first column is then the frame index. ``frames``: monitor only the first ``frames`` frames (the
    reader still loads the whole dataset; ``options.stride`` reads only every stride-th frame of a TUM folder).
    """
    from verf.datasets import detect_format
    from verf.datasets.options import read_dataset

    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1):
        raise InvalidInputError(f"--frames must be a whole number >= 1, got {frames!r}")
    dataset = Path(dataset)
    fmt = detect_format(dataset)
    ds = read_dataset(dataset, options)
    n = len(ds) if frames is None else min(len(ds), int(frames))
    cams = set(ds.intrinsics[:n])
    if len(cams) != 1:
        raise DatasetError(f"the dataset {dataset} has {len(cams)} different cameras among its first {n} images; "
                           "verf monitor checks a run of one camera: give a dataset with one camera (intrinsics)")
    intr = ds.intrinsics[0]
    notes = [f"{n} frames of the {fmt} dataset {dataset} ({len(ds)} in all): the reader's images (undistorted where "
             f"the dataset states a lens distortion) on its pinhole camera {intr.width}x{intr.height}"]
    if ds.timestamps is not None:
        times = np.asarray(ds.timestamps[:n], float)
    else:
        times = np.arange(n, dtype=float)
        notes.append(f"the {fmt} dataset has no time stamps: frame i is timed i s (the dataset's image order, "
                     f"{ds.image_names[0]} first), so the trajectory's first column is the frame index")
    run = _assemble(ds.name, times, ArrayImages(ds.images[:n]), read_tum(trajectory), intr, epsilon, map_spec,
                    tolerance, ground_truth, cam_from_body, f"dataset {dataset} ({fmt}), trajectory {trajectory}")
    if ground_truth is None:
        run.world_from_gt = [np.array(T) for T in ds.world_from_cam[:n]]
        notes.append("truth: the dataset's own poses")
    run.units = ds.units
    run.notes[:0] = notes
    return run


def _refuse_unmatched(times, traj: Trajectory, idx: np.ndarray, tolerance: float, what: str, option: str) -> None:
    """No image paired with any pose of a trajectory: its time stamps are not the images' (another clock, another
    unit, another run). A run in which nothing can be checked must not look like a clean one."""
    if len(times) == 0 or np.any(idx >= 0):
        return
    t, s = np.asarray(times, float), traj.timestamps
    raise InvalidInputError(
        f"{option}: no image has {what} within --tolerance {tolerance:g} s: the images span {t.min():.6f}-"
        f"{t.max():.6f} s and the trajectory {s.min():.6f}-{s.max():.6f} s. Its time stamps must be the images' "
        "(seconds, the same clock; for a dataset without time stamps, the frame index)")


def _assemble(name, times, images, est: Trajectory, intrinsics, epsilon, map_spec, tolerance, ground_truth,
              cam_from_body, source) -> RecordedRun:
    poses, reasons, idx = associate_run(times, est, tolerance)
    _refuse_unmatched(times, est, idx, tolerance, "an estimate", "--trajectory")
    notes = []
    used = idx[idx >= 0]
    if len(used) != len(np.unique(used)):
        notes.append(f"{len(used) - len(np.unique(used))} estimates were paired with more than one image")
    gt = None
    if ground_truth is not None:
        truth = read_tum(ground_truth)
        gt, _, gt_idx = associate_run(times, truth, tolerance, "ground truth")
        _refuse_unmatched(times, truth, gt_idx, tolerance, "a ground-truth pose", "--ground-truth")
        gt = apply_cam_from_body(gt, cam_from_body)
    return RecordedRun(name=name, timestamps=np.asarray(times, float), images=images,
                       world_from_est=apply_cam_from_body(poses, cam_from_body), intrinsics=intrinsics, epsilon=epsilon,
                       map_spec=map_spec, world_from_gt=gt, source=source, notes=notes, missing_reason=reasons)


__all__ = ["RecordedRun", "PathImages", "ArrayImages", "folder_run", "bag_run", "dataset_run", "apply_cam_from_body",
           "image_folder_times", "associate_run"]
