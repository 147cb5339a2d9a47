#!/usr/bin/env bash
# Create .venv and install verf with its test dependencies and Ray (CPU torch pinned to 2.13.0).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
# torch==2.13.0 is the CPU build; an unpinned torch would pull a multi-GB CUDA build.
# ray: `verf evaluate --executor ray` and its test (adds about 16 s to a fresh setup, measured).
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[dev,ray]" 2>&1 | grep -v "is ignored: it is neither" || true
.venv/bin/python -c "import verf, cv2, poselib, embreex, torch" || { echo "setup failed: see pip output above" >&2; exit 1; }
