"""Shared fixtures: paths to ../shared/data (optional) and a cached small phantom."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.geometry.transforms import perturb_about
from core.io.tra import read_tra, write_tra
from core.io.trial import load_trial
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


def write_offset_init(ph: Path, init_dir: Path, *, seed: int, offset_mm: float, offset_deg: float,
                      bones=("femur", "tibia")) -> dict:
    """Every instant a keyframe: phantom ``ph``'s truth moved by exactly ``offset_mm`` and turned by
    exactly ``offset_deg`` about the bone's mesh centre (seeded random directions per instant and bone).

    Returns bone -> (N, 4, 4) the initial guesses written to ``init_dir/<bone>.tra``.
    """
    trial = load_trial(ph / "trial")
    rng = np.random.default_rng(seed)
    out = {}
    for b in bones:
        truth = read_tra(ph / "truth" / f"{b}.tra")
        c_model = np.asarray(trial.load_mesh(b).vertices, float).mean(axis=0)
        P = np.empty_like(truth)
        for i, T in enumerate(truth):
            u, w = rng.normal(size=3), rng.normal(size=3)
            delta = np.concatenate([offset_mm * u / np.linalg.norm(u), offset_deg * w / np.linalg.norm(w)])
            P[i] = perturb_about(T, delta, T[:3, :3] @ c_model + T[:3, 3])
        write_tra(init_dir / f"{b}.tra", P)
        out[b] = P
    return out
