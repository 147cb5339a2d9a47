"""The colour-camera calibrations the TUM RGB-D benchmark publishes for its three Kinect setups.

A sequence downloaded from the benchmark (``rgbd_dataset_freiburg1_desk/``) holds its images, depth, lists and
ground truth, but not its camera: the benchmark gives the calibration on its web page, per setup (Freiburg 1, 2
and 3), in OpenCV's model (fx fy cx cy, then k1 k2 p1 p2 k3). Freiburg 3's images were undistorted before they
were published, so its coefficients are 0. The depth images are registered to the colour camera, 5000 per metre.

verf does not guess a camera: a TUM RGB-D folder needs an ``intrinsics.json`` (or ``--data.intrinsics``). These
values are what a user of a benchmark sequence would write there, and ``verf`` says so, with the file's text, when
a sequence named after its setup has none (:func:`published_intrinsics`).
"""

from __future__ import annotations

import re
from pathlib import Path

TUM_RGBD_INTRINSICS = {
    "freiburg1": {"fx": 517.306408, "fy": 516.469215, "cx": 318.643040, "cy": 255.313989, "width": 640,
                  "height": 480, "k1": 0.262383, "k2": -0.953104, "p1": -0.005358, "p2": 0.002628, "k3": 1.163314},
    "freiburg2": {"fx": 520.908620, "fy": 521.007327, "cx": 325.141442, "cy": 249.701764, "width": 640,
                  "height": 480, "k1": 0.231222, "k2": -0.784899, "p1": -0.003257, "p2": -0.000105, "k3": 0.917205},
    "freiburg3": {"fx": 535.4, "fy": 539.2, "cx": 320.1, "cy": 247.6, "width": 640, "height": 480,
                  "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0},
}
"""Per Kinect setup of the TUM RGB-D benchmark: verf's intrinsics fields, 640x480, OpenCV distortion."""


def benchmark_setup(folder: str | Path) -> str | None:
    """'freiburg1', 'freiburg2' or 'freiburg3' when the folder is named after a benchmark sequence
    (``rgbd_dataset_freiburg2_pioneer_slam``, ``fr3_office``), else None."""
    m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", Path(folder).resolve().name.lower())
    return f"freiburg{m.group(1)}" if m else None


def published_intrinsics(folder: str | Path) -> dict | None:
    """The benchmark's calibration for the setup a folder's name gives (see :func:`benchmark_setup`), or None."""
    setup = benchmark_setup(folder)
    return dict(TUM_RGBD_INTRINSICS[setup]) if setup else None
