"""Run folders the command line may create or replace, checked before any work is done.

``--overwrite`` (and ``verf demo``, which always replaces its folder) deletes the folder it is given. It must never
delete anything but an earlier verf run: not the working folder or one of its parents, not a folder of the user's own
files. A verf run folder holds ``report.md`` beside ``results.json`` (``verf evaluate``, ``verf demo``) or
``summary.json`` (``verf monitor``).
"""

from __future__ import annotations

import os
from pathlib import Path

from verf.errors import InvalidInputError

RUN_RESULTS = ("results.json", "summary.json")
"""Beside report.md, one of these marks a folder verf wrote."""


def is_verf_run(folder: Path) -> bool:
    """A folder that a verf run wrote (report.md and results.json or summary.json at its top)."""
    return (folder / "report.md").is_file() and any((folder / name).is_file() for name in RUN_RESULTS)


def check_run_folder(out: str | os.PathLike, replace: bool) -> Path:
    """``out`` as a run folder to create (``replace``: or to replace); InvalidInputError that says what to do when it
    is a file, lies under a file, or is a folder whose replacement would lose something other than an earlier run."""
    out = Path(out)
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        where = "is a file" if existing == out else f"lies under {existing}, which is a file"
        raise InvalidInputError(f"run folder {out} {where}: give a folder path, e.g. runs/NAME")
    here = Path.cwd().resolve()
    if out.is_dir() and (out.resolve() == here or out.resolve() in here.parents):
        raise InvalidInputError(f"run folder {out} is the working folder or one of its parents; a run replaces its "
                                "folder as a whole, which would delete everything in it: give a new folder, e.g. "
                                "runs/NAME")
    if not replace or not out.is_dir() or not any(out.iterdir()):
        return out
    if not is_verf_run(out):
        raise InvalidInputError(f"run folder {out} holds files that are not a verf run (no report.md with "
                                f"{' or '.join(RUN_RESULTS)}), and replacing it would delete them: give a new folder, "
                                "or empty this one yourself")
    return out


__all__ = ["check_run_folder", "is_verf_run", "RUN_RESULTS"]
