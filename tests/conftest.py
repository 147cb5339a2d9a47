"""Shared fixtures: an exact textured scene rendered by verf's mesh ray caster."""

from __future__ import annotations

import cv2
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
