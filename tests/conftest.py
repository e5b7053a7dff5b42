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


def _memoise_phantom_geometry() -> None:
    """Reuse the procedural phantom's seed-independent geometry within one test process.

    ``core.phantom.shapes.make_knee`` spends most of its time on the bones' signed-distance grids
    (``_grid``), the ligament attachments' Newton projections (``project_to_surface``) and marching
    cubes (``_mesh_from_sdf``); these are pure functions of the shape, side and voxel size (the
    seed only changes the cancellous texture, which is still drawn afresh each call). Most test
    modules write phantoms of the default shape, so the session computes each once. Every hit
    returns fresh copies, so a test that modifies what it got cannot affect another.
    """
    import hashlib
    from collections import OrderedDict

    import core.phantom.shapes as shapes

    if getattr(shapes._grid, "_kneetrack_test_memo", False):   # conftest imported a second time
        return

    def lru(fn, key_of, copy_out, maxsize=24):
        cache: OrderedDict = OrderedDict()

        def wrapper(*args, **kw):
            key = key_of(*args, **kw)
            if key is None:                              # unhashable input: compute
                return fn(*args, **kw)
            if key in cache:
                cache.move_to_end(key)
            else:
                cache[key] = fn(*args, **kw)
                if len(cache) > maxsize:
                    cache.popitem(last=False)
            return copy_out(cache[key])

        wrapper.__wrapped__ = fn
        wrapper._kneetrack_test_memo = True
        return wrapper

    def grid_key(bone, shape, side, voxel_size_mm, margin_vox=3):
        try:
            hash(shape)
        except TypeError:
            return None
        return (bone, shape, side, float(voxel_size_mm), int(margin_vox))

    def proj_key(bone, pts_mm, shape, side="right", n_iter=30):
        try:
            hash(shape)
        except TypeError:
            return None
        p = np.ascontiguousarray(np.asarray(pts_mm, float))
        return (bone, p.shape, p.tobytes(), shape, side, int(n_iter))

    def mesh_key(f, origin, voxel_size_mm):
        f = np.ascontiguousarray(f)
        h = hashlib.blake2b(f.view(np.uint8).reshape(-1), digest_size=16).hexdigest()
        return (f.shape, str(f.dtype), h, np.asarray(origin, float).tobytes(), float(voxel_size_mm))

    shapes._grid = lru(shapes._grid, grid_key, lambda r: tuple(np.array(x, copy=True) for x in r), maxsize=12)
    shapes.project_to_surface = lru(shapes.project_to_surface, proj_key, lambda r: np.array(r, copy=True),
                                    maxsize=256)
    shapes._mesh_from_sdf = lru(shapes._mesh_from_sdf, mesh_key, lambda m: m.copy(), maxsize=12)


_memoise_phantom_geometry()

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
