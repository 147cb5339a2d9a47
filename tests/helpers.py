"""Plain helpers the tests share (not fixtures): import them with ``from helpers import ...``.

``tests/`` is on the import path through ``pythonpath = ["tests"]`` in pyproject.toml's pytest
settings, so this works however pytest is started from the repository root.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def offset_pose(T: np.ndarray, offset: np.ndarray, R_err: np.ndarray | None = None) -> np.ndarray:
    """world_from_est: ``T`` (world_from_cam) with its centre moved by ``offset`` (world) and, if given, its
    rotation right-multiplied by ``R_err`` (an error in the camera frame)."""
    E = T.copy()
    E[:3, 3] = T[:3, 3] + offset
    if R_err is not None:
        E[:3, :3] = T[:3, :3] @ R_err
    return E


def random_unit(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the unit sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def shared_data_dir() -> Path | None:
    """The shared data folder (``$VERF_SHARED_DATA``, else ``../shared/data`` beside the repository), or None
    when it is not there: tests that need it skip."""
    env = os.environ.get("VERF_SHARED_DATA")
    p = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return p if p.is_dir() else None
