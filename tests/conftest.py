"""Shared fixtures: paths to ../shared/data (optional) and a cached small phantom."""
from __future__ import annotations

from pathlib import Path

import pytest

from core.threads import limit_blas_threads

limit_blas_threads()   # as every entry point does (core.threads)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()


def shared_data_dir(sub: str) -> Path:
    """Folder under ../shared/data, or skip the test with a reason."""
    d = SHARED_DATA / sub
    if not d.is_dir():
        pytest.skip(f"shared data folder {d} is absent")
    return d
