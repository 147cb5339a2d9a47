"""Run folders the command line may create or replace, checked before any work is done.

``--overwrite`` (and ``verf demo``, which always replaces its folder) deletes the folder it is given. It must never
delete anything but an earlier verf run: not the working folder or one of its parents, not a folder of the user's own
files. A verf run folder holds ``report.md`` beside ``results.json`` (``verf evaluate``, ``verf demo``) or
``summary.json`` (``verf monitor``), a JSON object with the run's command and provenance.
"""

from __future__ import annotations

import os
from pathlib import Path

from verf.errors import InvalidInputError

RUN_RESULTS = ("results.json", "summary.json")
"""Beside report.md, one of these marks a folder verf wrote."""
RUN_FILES = ("report.md", "results.json", "summary.json", "results.csv", "results_translation.csv",
             "results_rotation.csv", "altitude.png", "frames.jsonl", "frames.csv", "timeline.png")
"""Every file a verf run writes at its folder's top (``verf evaluate``, ``demo``, ``altitude``, ``monitor``)."""
RUN_FIGURES = ("confidence_*.png", "precision_coverage_*.png", "pnp_correction_*.png")
"""What ``verf evaluate`` writes into the run's figures/ folder. Replacing a run deletes only these, the files above
and the recording the command itself writes there, so a folder holding anything else is refused."""
RECORDING_MAGIC = b"RRF"
"""The first bytes of a Rerun recording (.rrd)."""


def _foreign(folder: Path, own: tuple = ()) -> list[str]:
    """The paths (relative to ``folder``) that no verf run writes, nor the command itself (``own``)."""
    own_paths = {Path(p).resolve() for p in own if p is not None}
    out = []
    for p in folder.iterdir():
        if p.resolve() in own_paths or (p.is_file() and p.name in RUN_FILES):
            continue
        if p.name == "figures" and p.is_dir():
            out += [f"figures/{q.name}" for q in p.iterdir()
                    if not (q.is_file() and any(q.match(pattern) for pattern in RUN_FIGURES))]
            continue
        out.append(p.name)
    return sorted(out)


RUN_RESULTS_KEYS = ("command", "provenance")
"""What every verf run's results.json or summary.json holds: a user's file that only shares the name does not."""


def _written_by_verf(results: Path) -> bool:
    import json

    try:
        data = json.loads(results.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(data, dict) and all(k in data for k in RUN_RESULTS_KEYS)


def is_verf_run(folder: Path) -> bool:
    """A folder that a verf run wrote: report.md beside a results.json or summary.json that verf wrote (a JSON object
    with the command and the code it ran, not just a file of that name)."""
    return (folder / "report.md").is_file() and any(
        (folder / name).is_file() and _written_by_verf(folder / name) for name in RUN_RESULTS)


def _file_above(path: Path) -> Path | None:
    """The nearest existing parent of ``path`` when it is a file (so nothing can be made under it), else None."""
    existing = next((p for p in path.parents if p.exists()), None)
    return existing if existing is not None and not existing.is_dir() else None


def check_can_be_made(path: Path, what: str) -> None:
    """InvalidInputError when nothing can be made at ``path`` (``what`` names it): it lies under a file, or the folder
    it would be made in refuses new files (read-only, another user's, /proc). That is tried for real, with a temporary
    folder removed at once, so that a long command fails here and not when it writes its result."""
    import tempfile

    path = Path(path)
    above = _file_above(path)
    if above is not None:
        raise InvalidInputError(f"{what} lies under {above}, which is a file: give a path in a folder")
    existing = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    # where the command will create files: in the folder itself when it exists (a report, a replaced run), and beside
    # the path (a temporary file or folder moved into place), or in the nearest folder above that exists
    places = [existing] if existing != path else ([path] if path.is_dir() else []) + [path.parent]
    for place in places:
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".verf-probe-", dir=place))
        except OSError as e:
            raise InvalidInputError(f"{what} cannot be made: {place} refuses new files ({e.strerror}); give a path "
                                    "in a folder you can write") from None


def check_folder_path(folder: str | os.PathLike, what: str, hint: str) -> Path:
    """``folder`` as a folder to write into: InvalidInputError (``what`` names it, ``hint`` says what to do) when it
    is a file or lies under one."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InvalidInputError(f"{what} is a file: {hint}")
    check_can_be_made(folder, what)
    return folder


def check_output_file(out: str | os.PathLike) -> Path:
    """``out`` as a file to write (a map): InvalidInputError when it is a folder or lies under a file."""
    out = Path(out)
    if out.is_dir():
        raise InvalidInputError(f"{out} is a folder: give the file to write, e.g. {out / 'map.pt'} (an MPI) or "
                                f"{out / 'map.ply'} (Gaussians)")
    check_can_be_made(out, str(out))
    return out


def check_recording_path(path: str | os.PathLike, inputs: tuple = ()) -> Path:
    """``--rerun PATH``: a Rerun recording to write. It must end in .rrd and be a file path; an existing file there is
    replaced only when it is a Rerun recording itself, never through a link, and never when it is one of the
    command's ``inputs``."""
    path = Path(path)
    if path.is_symlink():
        raise InvalidInputError(f"--rerun {path} is a link: give the recording's own path")
    for p in (Path(x) for x in inputs if x is not None):
        if p.exists() and path.exists() and p.resolve() == path.resolve():
            raise InvalidInputError(f"--rerun {path} is an input of this command: give another path")
    if path.is_file():
        with open(path, "rb") as f:
            if f.read(len(RECORDING_MAGIC)) != RECORDING_MAGIC:
                raise InvalidInputError(f"--rerun {path} exists and is not a Rerun recording: move it, or give "
                                        "another path")
    if path.is_dir():
        raise InvalidInputError(f"--rerun {path} is a folder: give the recording's file, e.g. {path / 'run.rrd'}")
    if path.suffix.lower() != ".rrd":
        raise InvalidInputError(f"--rerun {path}: a Rerun recording ends in .rrd (an existing .rrd is replaced; "
                                f"nothing else is), e.g. {path.with_suffix('.rrd').name}")
    check_can_be_made(path, f"--rerun {path}")
    return path


def check_run_folder(out: str | os.PathLike, replace: bool, inputs: tuple = (), own: tuple = ()) -> Path:
    """``out`` as a run folder to create (``replace``: or to replace); InvalidInputError that says what to do when it
    is a file, lies under a file, or is a folder whose replacement would lose something other than an earlier run:
    files that no run writes (``own``: paths this command writes there itself, e.g. its recording), or one of the
    command's ``inputs`` (paths; None entries are skipped)."""
    out = Path(out)
    for path in (Path(p) for p in inputs if p is not None):
        if out.resolve() == path.resolve() or out.resolve() in path.resolve().parents:
            raise InvalidInputError(f"{path} is an input of this run and lies in its run folder {out}, which the run "
                                    "writes as a whole: move the input out, or give another run folder")
    check_folder_path(out, f"run folder {out}", "give a folder path, e.g. runs/NAME")
    here = Path.cwd().resolve()
    if out.is_dir() and (out.resolve() == here or out.resolve() in here.parents):
        raise InvalidInputError(f"run folder {out} is the working folder or one of its parents; a run replaces its "
                                "folder as a whole, which would delete everything in it: give a new folder, e.g. "
                                "runs/NAME")
    if not out.is_dir() or not any(out.iterdir()):
        return out
    if not replace:
        raise InvalidInputError(f"run folder {out} exists and is not empty: give another folder, or pass --overwrite "
                                "(which replaces only an earlier verf run)")
    if not is_verf_run(out):
        named = (out / "report.md").is_file() and any((out / name).is_file() for name in RUN_RESULTS)
        why = (f"its {' or '.join(n for n in RUN_RESULTS if (out / n).is_file())} holds no {' and '.join(RUN_RESULTS_KEYS)}"
               ", so verf did not write it" if named else f"no report.md with {' or '.join(RUN_RESULTS)}")
        raise InvalidInputError(f"run folder {out} holds files that are not a verf run ({why}), and replacing it would "
                                "delete them: give a new folder, or empty this one yourself")
    foreign = _foreign(out, own)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise InvalidInputError(f"run folder {out} is an earlier verf run but also holds {shown}, which no run "
                                "writes; replacing it would delete them: move them out, or give a new folder")
    return out


__all__ = ["check_folder_path", "check_can_be_made", "check_output_file", "check_recording_path", "check_run_folder", "is_verf_run", "RUN_FILES", "RUN_RESULTS"]
