"""Photo datasets as evaluation sources: the photos are the sensor images, a learned map the map."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from verf.errors import DatasetError


def photo_source(dataset: str | Path, map_path: str | Path, sensor_views: Literal["train", "held-out"] = "held-out",
                 epsilon: float = 0.05):
    """(PhotoSource, sensor view indices) for ``verf evaluate --dataset``.

    epsilon is in the dataset's units (LLFF: the NeRF normalisation, where 0.05 is the paper's 5 cm).
    """
    from verf.datasets import load_dataset
    from verf.evaluation.sources import PhotoSource
    from verf.io import load_map

    ds = load_dataset(dataset)
    scene_map = load_map(str(map_path))
    views = ds.held_out_indices() if sensor_views == "held-out" else ds.train_indices()
    if len(views) == 0:
        raise DatasetError(f"{ds.name}: no {sensor_views} views to use as sensor images")
    src = PhotoSource(
        name=ds.name, epsilon=float(epsilon), units=ds.units, views=np.asarray(ds.world_from_cam), map=scene_map,
        images=list(ds.images), intrinsics=list(ds.intrinsics), sensor_indices=[int(i) for i in views],
        notes=f"{len(ds)} posed photos from {dataset}, map {map_path}, {sensor_views} sensor views",
    )
    return src, [int(i) for i in views]
