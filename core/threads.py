"""Thread limits for BLAS, set once by each entry point (CLI, GUI, helper process, benchmarks, tests).

The numba kernels (DRRs) own the cores; OpenBLAS workers spinning after the
optimisers' small BLAS calls slowed every DRR that followed by up to 4x on the
2-core reference machine. Importing :mod:`core` changes nothing: a program
calls :func:`limit_blas_threads` itself.
"""
from __future__ import annotations

import os

__all__ = ["limit_blas_threads"]

_limiter = None


def limit_blas_threads(n: int = 1) -> None:
    """Limit BLAS libraries (loaded now or later) to ``n`` threads for the rest of the process."""
    global _limiter
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(n))   # for BLAS libraries loaded later
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS so that the limit below reaches it)
    from threadpoolctl import threadpool_limits
    _limiter = threadpool_limits(limits=n, user_api="blas")
