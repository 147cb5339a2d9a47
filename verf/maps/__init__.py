"""Maps: the interface (:mod:`verf.maps.base`) and the one registry of map file formats.

A file is matched to its loader by its content (magic bytes) and its suffix: content
wins when the two disagree, the suffix decides when a format has no magic (``.splat``).
Adding a map type is one new module with a loader and one :class:`MapFormat` line in
``MAP_FORMATS``.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from verf.errors import MapLoadError
from verf.maps.base import SceneMap


@dataclass(frozen=True)
class MapFormat:
    """One map file format."""

    name: str
    suffixes: tuple[str, ...]
    """Lower-case suffixes, with the dot."""
    sniff: Callable[[Path, bytes], bool] | None
    """True when the file's content (its path and first 64 bytes) is of this format; None: no magic."""
    load: Callable[[Path], SceneMap]


def _zip_members(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as z:
            return z.namelist()
    except (zipfile.BadZipFile, OSError):
        return []


def _is_npz_mesh(path: Path, head: bytes) -> bool:
    return head.startswith(b"PK") and "format.npy" in _zip_members(path)


def _is_torch_zip(path: Path, head: bytes) -> bool:
    return head.startswith(b"PK") and any(n.endswith("data.pkl") for n in _zip_members(path))


def _load_mesh(path: Path) -> SceneMap:
    from verf.maps.mesh import MeshMap, load_mesh

    return MeshMap(load_mesh(path))


def _load_mpi(path: Path) -> SceneMap:
    from verf.maps.mpi import load_mpi

    return load_mpi(path)


def _sniff_ply(path: Path, head: bytes) -> bool:
    from verf.maps.gaussians import is_ply

    return is_ply(path, head)


def _sniff_splat(path: Path, head: bytes) -> bool:
    from verf.maps.gaussians import looks_like_splat

    return looks_like_splat(path, head)


def _load_gaussians(path: Path) -> SceneMap:
    from verf.maps.gaussians import load_gaussian_map

    return load_gaussian_map(path)


MAP_FORMATS: list[MapFormat] = [
    MapFormat("mesh", (".npz",), _is_npz_mesh, _load_mesh),
    MapFormat("mpi", (".pt", ".pth"), _is_torch_zip, _load_mpi),
    MapFormat("gaussians-ply", (".ply",), _sniff_ply, _load_gaussians),
    MapFormat("gaussians-splat", (".splat",), None, _load_gaussians),
]
"""Every map file format verf reads, in the order they are tried."""


def detect_map_format(path: str | os.PathLike) -> MapFormat:
    """The format of a map file, by magic bytes and suffix; MapLoadError when none fits."""
    p = Path(path)
    if not p.is_file():
        raise MapLoadError(f"map file not found: {p} (formats: {_formats_text()})")
    with open(p, "rb") as f:
        head = f.read(64)
    suffix = p.suffix.lower()
    by_content = [f for f in MAP_FORMATS if f.sniff is not None and f.sniff(p, head)]
    for f in by_content:
        if suffix in f.suffixes:
            return f
    if by_content:
        return by_content[0]
    for f in MAP_FORMATS:
        if suffix in f.suffixes:
            if f.name == "gaussians-splat" and not _sniff_splat(p, head):
                raise MapLoadError(f"{p} is not a .splat file: it must be a whole number of 32-byte records "
                                   f"(finite position, positive scale)")
            return f  # its loader says what is wrong with the content
    raise MapLoadError(f"unknown map format of {p} (suffix {suffix!r}); verf reads {_formats_text()}")


def load_map_file(path: str | os.PathLike) -> SceneMap:
    """Load any registered map file (mesh .npz, MPI .pt, Gaussian .ply / .splat)."""
    p = Path(path)
    return detect_map_format(p).load(p)


def _formats_text() -> str:
    return ", ".join(f"{'/'.join(f.suffixes)} ({f.name})" for f in MAP_FORMATS)


__all__ = ["SceneMap", "MapFormat", "MAP_FORMATS", "detect_map_format", "load_map_file"]
