"""What the harness evaluates on: sensor views with exact poses, a map, an epsilon.

Built-in scenes and photo datasets with learned maps plug in through ``EvalSource``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from verf.camera import Intrinsics
from verf.maps.base import SceneMap
from verf.scenes.base import Scene


class EvalSource(Protocol):
    name: str
    epsilon: float
    units: str
    views: np.ndarray  # (N, 4, 4) world_from_cam of the sensor images
    map: SceneMap

    def intrinsics_of(self, view: int) -> Intrinsics: ...

    def sensor_image(self, view: int, rng: np.random.Generator) -> np.ndarray: ...

    def altitude_of(self, view: int) -> float | None: ...

    def describe(self) -> dict: ...


@dataclass
class SceneSource:
    """A built-in scene: sensor images are photos of its world taken by its sensor model."""

    scene: Scene
    scene_map: SceneMap | None = None
    """The map the monitors check against, instead of the scene's own mesh map (e.g. its Gaussian-splat map)."""

    @property
    def name(self) -> str:
        return self.scene.name

    @property
    def epsilon(self) -> float:
        return self.scene.epsilon

    @property
    def units(self) -> str:
        return self.scene.units

    @property
    def views(self) -> np.ndarray:
        return self.scene.views

    @property
    def map(self) -> SceneMap:
        return self.scene.map if self.scene_map is None else self.scene_map

    def intrinsics_of(self, view: int) -> Intrinsics:
        return self.scene.intrinsics

    def sensor_image(self, view: int, rng: np.random.Generator) -> np.ndarray:
        return self.scene.sensor_image(self.scene.views[view], rng)

    def altitude_of(self, view: int) -> float | None:
        alts = self.scene.view_altitudes
        return None if alts is None else float(alts[view])

    def describe(self) -> dict:
        s = self.scene
        return {"kind": "built-in scene", "name": s.name, "description": s.description, "views": int(len(s.views)),
                "epsilon": s.epsilon, "units": s.units, "intrinsics": s.intrinsics.to_dict(),
                "map": type(self.map).__name__ + (f" ({len(self.map)} Gaussians)" if hasattr(self.map, "splats") else "")}


@dataclass
class PhotoSource:
    """Posed photos (a dataset loader's output) checked against a learned map."""

    name: str
    epsilon: float
    units: str
    views: np.ndarray
    map: SceneMap
    images: Sequence[np.ndarray]
    """float32 (H, W, 3) per view: a list, or verf.datasets.shared_frames.ArrayImages, which a process pool's workers
    share instead of each receiving a copy."""
    intrinsics: list[Intrinsics]
    sensor_indices: list[int] = field(default_factory=list)
    notes: str = ""

    def intrinsics_of(self, view: int) -> Intrinsics:
        return self.intrinsics[view]

    def sensor_image(self, view: int, rng: np.random.Generator) -> np.ndarray:
        return self.images[view]

    def altitude_of(self, view: int) -> float | None:
        return None

    def describe(self) -> dict:
        return {"kind": "photos", "name": self.name, "views": int(len(self.views)), "epsilon": self.epsilon,
                "units": self.units, "notes": self.notes}
