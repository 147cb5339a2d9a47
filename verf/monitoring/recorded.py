"""A recorded run, whatever it came from: frames in time order, each with an image, the estimate
(or the reason there is none) and optionally the truth; plus the camera, the map and epsilon.

Images are loaded lazily, by index, through an image source that worker processes receive once.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.datasets.options import DatasetOptions
from verf.datasets.shared_frames import ArrayImages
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
    reader still loads the whole dataset; ``options.stride`` reads only every stride-th frame, in every format).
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
