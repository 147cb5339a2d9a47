"""Built-in scenes with exact ground truth, made by the project itself (no download)."""

from __future__ import annotations

from verf.errors import InvalidInputError
from verf.scenes.base import Scene

SCENES = {
    "room": "8 x 7 m room around a cluttered table, epsilon 0.05 m (like the paper's A1 quadruped)",
    "room-far": "the room with all geometry 10x larger (everything 10x farther), epsilon still 0.05 m",
    "terrain": "50 x 50 km terrain seen from 0.2 to 8 km during an ascent, epsilon 40 m (like the rocket)",
    "tiny": "a small, low-resolution room for quick tests (126 x 94 pixels, 12 views)",
}


def build_scene(name: str, seed: int = 0) -> Scene:
    """A built-in scene by name (see SCENES)."""
    if name == "room":
        from verf.scenes.room import make_room

        return make_room(seed)
    if name == "room-far":
        from verf.scenes.room import make_room

        return make_room(seed, scale=10.0)
    if name == "terrain":
        from verf.scenes.terrain import make_terrain

        return make_terrain(seed)
    if name == "tiny":
        from verf.scenes.room import make_room

        s = make_room(seed, n_views=12, texture_size=256)
        s.intrinsics = s.intrinsics.scaled(252, 189)
        s.name = "tiny"
        return s
    raise InvalidInputError(f"unknown scene {name!r}; built-in scenes are: {', '.join(SCENES)}")


__all__ = ["Scene", "SCENES", "build_scene"]
