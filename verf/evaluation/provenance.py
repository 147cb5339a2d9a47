"""Which code a results file was measured on: the commit, and a hash of the sources the result depends on.

Every results JSON (``benchmarks/results/*.json``, a run folder's ``results.json``) carries a ``provenance``
record::

    {"commit": full sha or None, "commit_short": ..., "dirty": tracked files changed anywhere in the tree,
     "sources_dirty": the depended-on sources differ from the commit (changed or untracked),
     "depends_on": ["verf/monitors", ...], "source_sha256": sha256 over the files' contents,
     "files": {path: first 16 hex digits of the file's sha256}}

The hash is over the files' contents and repo-relative paths (never mtimes), so a clean clone of the same code
gives the same hash whatever the working tree was when the file was written; ``benchmarks/summarise.py --check``
recomputes it and names every results file whose sources have changed since (``check_results``).

A benchmark stamps and writes its file with one call::

    from verf.evaluation.provenance import EVALUATION, write_results
    write_results(out_path, results, EVALUATION, script=__file__)

``depends_on`` lists paths relative to the repository root: a file, a folder (every file under it, ``__pycache__``
and compiled files ignored) or a glob (``verf/maps/*.py``).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

REPO = Path(__file__).resolve().parents[2]
"""The repository root (the folder that holds ``verf/``)."""

# Dependency lists, repo-relative. Precise, not paranoid: what the measured code imports and runs.
CORE = ("verf/__init__.py", "verf/errors.py", "verf/camera.py", "verf/poses.py", "verf/io.py", "verf/config_checks.py")
FLOW = CORE + ("verf/flow",)
GEOMETRY = CORE + ("verf/geometry",)
MAPS = CORE + ("verf/maps",)
SCENES = MAPS + ("verf/scenes",)
MONITORS = CORE + ("verf/flow", "verf/geometry", "verf/maps", "verf/monitors")
EVALUATION = MONITORS + ("verf/scenes", "verf/datasets", "verf/evaluation")
"""What ``verf evaluate`` (and every benchmark that runs the protocol on scenes or photos) depends on."""
MONITORING = MONITORS + ("verf/scenes", "verf/datasets", "verf/monitoring")
"""What ``verf monitor`` and the drift runs depend on."""
ALL_CODE = ("verf",)
"""The whole package (fuzzing of the public boundary, CLI included)."""
TESTS = ("tests",)

_SKIP_DIRS = {"__pycache__", ".git", ".pytest_cache", ".hypothesis"}
_SKIP_SUFFIXES = (".pyc", ".pyo")


def _is_glob(pattern: str) -> bool:
    return any(c in pattern for c in "*?[")


def _skipped(rel: str) -> bool:
    parts = rel.split("/")
    return any(p in _SKIP_DIRS or p.endswith(".egg-info") for p in parts[:-1]) or rel.endswith(_SKIP_SUFFIXES) \
        or parts[-1] in _SKIP_DIRS


def _git(root: Path, *args: str) -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.decode("utf-8", "surrogateescape") if r.returncode == 0 else None


def _candidate_files(root: Path, depends_on: Sequence[str]) -> list[str]:
    """Repo-relative posix paths of the files that may match: in a git checkout, tracked and untracked files that git
    does not ignore (what a clean clone of a commit holds); elsewhere (an installed package), every file found."""
    tops = sorted({p.split("/")[0] if _is_glob(p) else p for p in depends_on})
    out = _git(root, "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--", *tops) \
        if (root / ".git").exists() else None
    if out is not None:
        files = [f for f in out.split("\0") if f and (root / f).is_file()]
    else:
        files = []
        for top in tops:
            p = root / top
            if p.is_file():
                files.append(top)
            elif p.is_dir():
                for dirpath, dirnames, filenames in os.walk(p):
                    dirnames[:] = [d for d in dirnames if d not in _SKIP_DIRS and not d.endswith(".egg-info")]
                    rel_dir = Path(dirpath).relative_to(root).as_posix()
                    files += [f"{rel_dir}/{f}" for f in filenames]
    return sorted({f for f in files if not _skipped(f)})


def source_files(depends_on: Sequence[str], root: Path = REPO) -> list[str]:
    """The files ``depends_on`` names, repo-relative, sorted."""
    candidates = _candidate_files(root, depends_on)
    chosen: set[str] = set()
    for pattern in depends_on:
        pattern = pattern.strip("/")
        if _is_glob(pattern):
            chosen.update(f for f in candidates if fnmatch.fnmatchcase(f, pattern))
        else:
            chosen.update(f for f in candidates if f == pattern or f.startswith(pattern + "/"))
    return sorted(chosen)


def file_sha256(path: Path, cache: dict[str, str] | None = None) -> str:
    """sha256 of a file's contents; ``cache`` (path -> hash) saves reading a file twice within one check (never
    across checks: a file rewritten within the clock's resolution keeps its mtime and size)."""
    key = str(path)
    if cache is not None and key in cache:
        return cache[key]
    h = hashlib.sha256(path.read_bytes()).hexdigest()
    if cache is not None:
        cache[key] = h
    return h


def source_digest(depends_on: Sequence[str], root: Path = REPO,
                  cache: dict[str, str] | None = None) -> tuple[str, dict[str, str]]:
    """sha256 over the depended-on files (their repo-relative paths and contents), and each file's own sha256."""
    files = {f: file_sha256(root / f, cache) for f in source_files(depends_on, root)}
    total = hashlib.sha256()
    for f, h in files.items():
        total.update(f"{f}\0{h}\n".encode())
    return total.hexdigest(), files


def source_hash(depends_on: Sequence[str], root: Path = REPO) -> str:
    return source_digest(depends_on, root)[0]


def git_state(root: Path = REPO, depends_on: Sequence[str] = ()) -> dict:
    """The commit checked out (None outside a git checkout), whether tracked files differ from it anywhere, and
    whether the depended-on sources differ from it (changed, or untracked files among them)."""
    if not (root / ".git").exists():
        return {"commit": None, "commit_short": None, "dirty": None, "sources_dirty": None}
    head = _git(root, "rev-parse", "HEAD")
    tracked = _git(root, "status", "--porcelain", "--untracked-files=no")
    tops = sorted({p.split("/")[0] if _is_glob(p) else p for p in depends_on})
    sources = _git(root, "status", "--porcelain", "--", *tops) if tops else ""
    commit = head.strip() if head else None
    return {"commit": commit, "commit_short": commit[:10] if commit else None,
            "dirty": None if tracked is None else bool(tracked.strip()),
            "sources_dirty": None if sources is None else bool(sources.strip())}


def _rel_script(script: str | os.PathLike | None, root: Path) -> list[str]:
    if script is None:
        return []
    p = Path(script).resolve()
    try:
        return [p.relative_to(root.resolve()).as_posix()]
    except ValueError:
        return []


def provenance(depends_on: Iterable[str], script: str | os.PathLike | None = None, root: Path = REPO) -> dict:
    """The provenance record of a result measured now on the code at ``root`` (see the module's docstring);
    ``script``, e.g. a benchmark's ``__file__``, is added to ``depends_on``."""
    deps = list(dict.fromkeys([*depends_on, *_rel_script(script, root)]))
    digest, files = source_digest(deps, root)
    return {**git_state(root, deps), "depends_on": deps, "source_sha256": digest,
            "files": {f: h[:16] for f, h in files.items()}}


def _roots(root: Path) -> list[str]:
    forms = {str(root), os.path.abspath(root), os.path.realpath(root)}
    return sorted((f.rstrip("/") for f in forms if f and f != "/"), key=len, reverse=True)


def relative_paths(obj, root: Path = REPO):
    """``obj`` with every path inside ``root`` written relative to it (in strings too: a command line), paths
    outside left as they are; ``Path`` objects become strings."""
    prefixes = _roots(root)

    def fix(s: str) -> str:
        for p in prefixes:
            s = s.replace(p + "/", "").replace(p + os.sep, "")
            if s == p:
                s = "."
        return s

    def walk(o):
        if isinstance(o, dict):
            return {(fix(k) if isinstance(k, str) else k): walk(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [walk(v) for v in o]
        if isinstance(o, os.PathLike):
            return fix(os.fspath(o))
        if isinstance(o, str):
            return fix(o)
        return o

    return walk(obj)


def loaded_sources(package: str = "verf", root: Path = REPO) -> list[str]:
    """Repo-relative files of every module of ``package`` imported in this process, and the data files beside them
    (the shipped fusion calibration): the code a run in this process could have run. More precise than a folder's
    glob for a result measured at the end of a run: a module added to the package later, and never imported by the
    run, does not make the result stale."""
    import sys

    root_r = root.resolve()
    out: set[str] = set()
    for name, mod in list(sys.modules.items()):
        if name != package and not name.startswith(package + "."):
            continue
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        try:
            path = Path(f).resolve()
            out.add(path.relative_to(root_r).as_posix())
            out.update(q.relative_to(root_r).as_posix() for q in path.parent.glob("*.json"))
        except ValueError:  # installed outside the repository: nothing of ours to hash
            continue
    return sorted(out)


def input_provenance(run_folder: str | os.PathLike) -> dict | None:
    """The provenance record of a run folder's ``results.json`` (``verf evaluate``), None if it has none."""
    p = Path(run_folder) / "results.json"
    try:
        prov = json.loads(p.read_text()).get("provenance")
    except (OSError, ValueError, AttributeError):
        return None
    return prov if isinstance(prov, dict) else None


def stamp(results: dict, depends_on: Iterable[str], script: str | os.PathLike | None = None,
          root: Path = REPO, inputs: Sequence[dict | None] | None = None) -> dict:
    """``results`` with repo-relative paths and a ``provenance`` record (a new dict; the input is not changed).
    ``inputs``: for a file collected from run folders measured earlier (``input_provenance`` of each), their records:
    the file is current only while they are too (``check_file``); an input without one makes it "no provenance"."""
    out = relative_paths(results, root)
    out["provenance"] = provenance(depends_on, script, root)
    if inputs is not None:
        out["provenance"]["inputs"] = [None if i is None else {k: v for k, v in i.items() if k != "inputs"}
                                       for i in inputs]
    return out


def write_results(path: str | os.PathLike, results: dict, depends_on: Iterable[str],
                  script: str | os.PathLike | None = None, root: Path = REPO, indent: int = 2,
                  inputs: Sequence[dict | None] | None = None) -> dict:
    """Stamp ``results`` (``stamp``) and write it to ``path`` as strict JSON (non-finite numbers as null, numpy
    values plain); returns what was written."""
    from verf.monitors.base import strict_jsonable

    out = stamp(results, depends_on, script, root, inputs)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(strict_jsonable(out), indent=indent, allow_nan=False, default=str) + "\n")
    return out


@dataclass(frozen=True)
class Problem:
    """A results file that is not current evidence: ``kind`` is "no provenance", "stale", "absolute path" or
    "unreadable"."""

    path: str
    kind: str
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.path}: {self.kind}" + (f" ({self.detail})" if self.detail else "")


def check_file(path: Path, root: Path = REPO, cache: dict[str, str] | None = None) -> list[Problem]:
    """What is wrong with one results file, against the sources at ``root`` now."""
    try:
        shown = path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        shown = str(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        return [Problem(shown, "unreadable", str(e)[:120])]
    prov = data.get("provenance") if isinstance(data, dict) else None
    if not isinstance(prov, dict) or "source_sha256" not in prov or "depends_on" not in prov:
        return [Problem(shown, "no provenance")]
    problems = []
    for i, record in enumerate([prov, *(prov.get("inputs") or [])]):
        which = "" if i == 0 else f"input {i} of {len(prov['inputs'])}: "
        if not isinstance(record, dict) or "source_sha256" not in record or "depends_on" not in record:
            problems.append(Problem(shown, "no provenance", f"{which}a run folder it was collected from has none"))
            continue
        digest, files = source_digest(record["depends_on"], root, cache)
        if digest != record["source_sha256"]:
            then = record.get("files") or {}
            changed = sorted(f for f in set(then) | set(files) if then.get(f) != files.get(f, "")[:16])
            what = (", ".join(changed[:8]) + (f" and {len(changed) - 8} more" if len(changed) > 8 else "")) if then else ""
            problems.append(Problem(shown, "stale", f"{which}sources changed since commit "
                                    f"{record.get('commit_short') or '?'}" + (f": {what}" if what else "")))
    text = path.read_text()
    for p in _roots(root):
        if p + "/" in text:
            problems.append(Problem(shown, "absolute path", f"holds {p}/...; write paths relative to the repository"))
            break
    return problems


def check_results(results_dir: str | os.PathLike, root: Path = REPO, skip: Sequence[str] = ("archive",)) -> list[Problem]:
    """Every problem of every ``*.json`` under ``results_dir`` (sub-folders included, those named in ``skip``
    not)."""
    results_dir = Path(results_dir)
    problems: list[Problem] = []
    cache: dict[str, str] = {}  # each source file read once for all the results files
    for path in sorted(results_dir.rglob("*.json")):
        rel = path.relative_to(results_dir).parts
        if any(part in skip for part in rel[:-1]):
            continue
        problems += check_file(path, root, cache)
    return problems


__all__ = ["REPO", "CORE", "FLOW", "GEOMETRY", "MAPS", "SCENES", "MONITORS", "EVALUATION", "MONITORING", "ALL_CODE",
           "TESTS", "loaded_sources", "source_files", "source_hash", "source_digest", "git_state", "provenance", "relative_paths", "stamp",
           "write_results", "input_provenance", "check_results", "check_file", "Problem"]
