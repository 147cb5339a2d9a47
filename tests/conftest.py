"""Shared fixtures: an exact textured scene rendered by verf's mesh ray caster."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

cv2.setNumThreads(1)


@pytest.fixture(scope="session")
def room():
    """The built-in room (504x378), built once: map, world, views."""
    from verf.scenes.room import make_room

    return make_room(seed=0, n_views=12, texture_size=512)


@pytest.fixture(scope="session")
def tiny_scene():
    """The built-in ``tiny`` scene (252x189, 12 views), built once per test session."""
    from verf.scenes import build_scene

    return build_scene("tiny")


@pytest.fixture(scope="session")
def room_far():
    """The same room with every distance 10x larger; epsilon stays 0.05 m."""
    from verf.scenes.room import make_room

    return make_room(seed=0, n_views=12, texture_size=512, scale=10.0)


def offset_pose(T: np.ndarray, offset: np.ndarray, R_err: np.ndarray | None = None) -> np.ndarray:
    E = T.copy()
    E[:3, 3] = T[:3, 3] + offset
    if R_err is not None:
        E[:3, :3] = T[:3, :3] @ R_err
    return E


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def shared_data_dir():
    from pathlib import Path

    env = os.environ.get("VERF_SHARED_DATA")
    p = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return p if p.is_dir() else None
