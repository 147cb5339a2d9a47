"""Photo datasets as evaluation sources: the photos are the sensor images, a learned map the map."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from verf.datasets.base import PosedImages, resize_image
from verf.datasets.options import DatasetOptions, read_dataset
from verf.datasets.shared_frames import ArrayImages
from verf.errors import DatasetError, InvalidInputError


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file: a map's identity in results files."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shrink(ds: PosedImages, max_side: int | None) -> PosedImages:
    """``ds`` with images (and depths) shrunk so that their long side is at most ``max_side`` pixels, intrinsics
    scaled with them (``Intrinsics.scaled``); ``ds`` itself when they already fit or max_side is None."""
    if max_side is None:
        return ds
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 8:
        raise InvalidInputError(f"max_side must be a whole number of pixels >= 8, got {max_side!r}")
    h, w = ds.image_size
    s = max_side / max(h, w)
    if s >= 1.0:
        return ds
    nw, nh = max(8, round(w * s)), max(8, round(h * s))
    depths = None if ds.depths is None else [
        cv2.resize(d, (nw, nh), interpolation=cv2.INTER_NEAREST) for d in ds.depths]  # no mixing across edges
    return replace(ds, images=[resize_image(im, nw, nh) for im in ds.images],
                   intrinsics=[K.scaled(nw, nh) for K in ds.intrinsics], depths=depths)


def photo_source(dataset: str | Path, map_path: str | Path, sensor_views: Literal["train", "held-out"] = "held-out",
                 epsilon: float = 0.05, max_side: int | None = None, options: DatasetOptions = DatasetOptions()):
    """(PhotoSource, sensor view indices) for ``verf evaluate --dataset``.

    epsilon is in the dataset's units (LLFF: the NeRF normalisation, where 0.05 is the paper's 5 cm). max_side: the
    photos are shrunk so that their long side is at most this many pixels (None: as loaded). options: how the dataset
    is read (``--data.*``).
    """
    from verf.evaluation.sources import PhotoSource
    from verf.io import load_map

    ds = shrink(read_dataset(dataset, options), max_side)
    scene_map = load_map(str(map_path))
    views = ds.held_out_indices() if sensor_views == "held-out" else ds.train_indices()
    if len(views) == 0:
        raise DatasetError(f"{ds.name}: no {sensor_views} views to use as sensor images")
    if sensor_views == "held-out":
        seen = seen_in_fitting(ds, views, scene_map, map_path)
        if seen is None:
            print(f"verf: warning: map {map_path} does not record the views it was fitted on, so it cannot be checked "
                  "that the held-out views were kept out of fitting", file=sys.stderr)
        elif seen:
            shown = ", ".join(f"{i} ({ds.image_names[i]})" for i in seen[:6]) + (" ..." if len(seen) > 6 else "")
            raise DatasetError(f"map {map_path} was fitted on {len(seen)} of the held-out views ({shown}), "
                               "which --sensor-views held-out would use as sensor images; refit it with `verf map-fit` "
                               "(which holds out every 8th view) with the same --data options, or use "
                               "--sensor-views train")
    src = PhotoSource(
        name=ds.name, epsilon=float(epsilon), units=ds.units, views=np.asarray(ds.world_from_cam), map=scene_map,
        images=ArrayImages(ds.images), intrinsics=list(ds.intrinsics), sensor_indices=[int(i) for i in views],
        notes=f"{len(ds)} posed photos from {dataset}, map {map_path} (sha256 {file_sha256(map_path)[:16]}), "
              f"{sensor_views} sensor views" + ("" if max_side is None else f", long side at most {max_side} px")
              + ("" if options == DatasetOptions() else f", read with {options}"),
    )
    return src, [int(i) for i in views]


def fitted_views(scene_map, map_path: str | Path) -> tuple[list[int] | None, list[str] | None]:
    """(indices, names) of the views a map was fitted on, as ``verf map-fit`` records them (a .pt map's meta, or
    the ``MAP.fit.json`` beside a .ply); None for what the map does not record. Names identify the frames whatever
    ``--data.stride`` numbered them; indices only under the same reading."""
    meta = getattr(scene_map, "meta", None) or {}
    indices, names = meta.get("train_indices"), meta.get("train_names")
    if indices is None and names is None:
        from verf.maps.gaussian_fit import load_fit_info

        try:
            info = load_fit_info(map_path) or {}
        except (OSError, ValueError, AttributeError):
            info = {}
        indices, names = info.get("train_indices"), info.get("train_names")
    indices = [int(i) for i in indices] if isinstance(indices, list) else None
    names = [str(n) for n in names] if isinstance(names, list) else None
    return indices, names


def seen_in_fitting(ds: PosedImages, views, scene_map, map_path: str | Path) -> list[int] | None:
    """The indices among ``views`` of ``ds`` that the map was fitted on (matched by name where the map records
    names, else by index); None when the map records neither."""
    indices, names = fitted_views(scene_map, map_path)
    if names is not None:
        fitted = set(names)
        return [int(i) for i in views if ds.image_names[int(i)] in fitted]
    if indices is not None:
        return sorted(set(int(i) for i in views) & set(indices))
    return None


def record_fitted_names(map_path: str | Path, names: list[str]) -> None:
    """Add the names of the training views to the ``MAP.fit.json`` a .ply fit wrote (none written: nothing to do)."""
    import json

    from verf.maps.gaussian_fit import info_path

    f = info_path(Path(map_path))
    if f.is_file():
        info = json.loads(f.read_text())
        info["train_names"] = [str(n) for n in names]
        tmp = f.with_name(f.name + ".tmp")
        tmp.write_text(json.dumps(info, indent=1))
        tmp.replace(f)
