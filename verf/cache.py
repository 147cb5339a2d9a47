"""Where verf keeps what it makes once and reuses: the built-in scenes' Gaussian conversions and bad maps."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$VERF_CACHE_DIR``, else ``~/.cache/verf`` (not created here)."""
    return Path(os.environ.get("VERF_CACHE_DIR") or Path.home() / ".cache" / "verf")
