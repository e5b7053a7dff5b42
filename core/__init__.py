"""kneetrack core: pure computation and file formats (no Qt, no VTK).

BLAS is limited to one thread on import: the numba kernels (DRRs) own the
cores, and OpenBLAS workers spinning after the optimisers' small BLAS calls
slowed every DRR that followed by up to 4x on the 2-core reference machine.
"""
import os as _os

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # for BLAS libraries loaded later

import numpy as _np  # noqa: E402,F401
import scipy.linalg as _sl  # noqa: E402,F401  (loads scipy's BLAS so that the limit below reaches it)
from threadpoolctl import threadpool_limits as _threadpool_limits  # noqa: E402

_threadpool_limits(limits=1, user_api="blas")
