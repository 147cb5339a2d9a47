"""How a dataset is read, beyond its path: the ``--data.*`` options of ``verf map-fit``, ``evaluate``, ``map-check``
and ``monitor --dataset``, in one place, so that every command reads a folder the same way.

A map is fitted on the frames these options select, and evaluated on the frames they select then; the held-out rule
(index % 8 == 0) applies to the frames used. Because the same folder read with another ``--data.stride`` numbers its
frames differently, a map records the names of the frames it was fitted on, and the held-out check compares names
(:func:`verf.datasets.evaluation.fitted_views`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from verf.config_checks import check_types
from verf.datasets.base import PosedImages
from verf.errors import InvalidInputError


@dataclass(frozen=True)
class DatasetOptions:
    """How the dataset is read (every format unless a field says otherwise)."""

    stride: int = 1
    """Use every stride-th frame (1: all). Only those frames are read, so a long run need not fit in memory. The
    held-out rule (index % 8 == 0) applies to the frames used."""
    skip_unmatched: bool = True
    """TUM RGB-D: drop colour frames with no depth image or no ground-truth pose within --data.max-time-diff (a
    motion-capture gap, a tracker that started late), with one warning that counts them, as TUM's associate.py drops
    them; it is still refused when more than half the frames have none (the trajectory is then likely from another
    recording). --data.no-skip-unmatched refuses any such frame."""
    max_time_diff: float = 0.02
    """TUM RGB-D: how far (seconds) a depth image or ground-truth pose may be from its colour frame."""
    trajectory: Path | None = None
    """TUM RGB-D: a TUM trajectory file ('timestamp tx ty tz qx qy qz qw') to pose the frames with, instead of the
    folder's groundtruth.txt."""
    intrinsics: Path | None = None
    """TUM RGB-D: an intrinsics JSON (fx fy cx cy width height; optional k1 k2 p1 p2 k3 and depth_scale) instead of
    the folder's intrinsics.json."""
    depth_scale: float | None = None
    """TUM RGB-D: depth PNG values per metre (default: the intrinsics file's depth_scale, else 5000)."""
    images: Path | None = None
    """COLMAP model or INRIA cameras.json: the folder of the photos, instead of images/ beside the model."""

    def __post_init__(self) -> None:
        check_types(self)
        if isinstance(self.stride, bool) or not isinstance(self.stride, (int, np.integer)) or self.stride < 1:
            raise InvalidInputError(f"--data.stride must be a whole number >= 1, got {self.stride!r}")
        t = self.max_time_diff
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
            raise InvalidInputError(f"--data.max-time-diff must be a number of seconds >= 0, got {t!r}")


TUM_ONLY = ("trajectory", "intrinsics", "depth_scale")
"""The options only a TUM RGB-D folder takes (refused elsewhere rather than ignored)."""


def read_dataset(path: str | Path, options: DatasetOptions = DatasetOptions()) -> PosedImages:
    """Load any dataset verf reads (:func:`verf.datasets.load_dataset`), as ``options`` say."""
    from verf.datasets.detect import detect_format, load_dataset

    fmt = detect_format(path)
    if fmt == "tum_rgbd":
        if options.images is not None:
            raise InvalidInputError("--data.images is for a COLMAP model or an INRIA cameras.json; a TUM RGB-D folder "
                                    "lists its images in rgb.txt")
        from verf.datasets.tum_rgbd import load_tum_rgbd

        return load_tum_rgbd(path, trajectory=options.trajectory, intrinsics=options.intrinsics,
                             depth_scale=options.depth_scale, stride=int(options.stride),
                             max_time_diff=float(options.max_time_diff), skip_unmatched=options.skip_unmatched)
    given = [f"--data.{k.replace('_', '-')}" for k in TUM_ONLY if getattr(options, k) is not None]
    if given:
        raise InvalidInputError(f"{', '.join(given)} only apply to a TUM RGB-D folder; {path} is read as {fmt}")
    if options.images is not None and fmt not in ("colmap", "inria_cameras"):
        raise InvalidInputError(f"--data.images is for a COLMAP model or an INRIA cameras.json; {path} is read as {fmt}")
    return load_dataset(path, stride=int(options.stride),
                        **({} if options.images is None else {"images_dir": options.images}))


__all__ = ["DatasetOptions", "read_dataset"]
