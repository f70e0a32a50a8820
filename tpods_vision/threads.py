"""One BLAS thread in every process that imports tpods_vision: the same bits whatever
the number of workers.

OpenBLAS 0.3.31 (NumPy 2.4's and SciPy's wheels) gives other last bits with two threads
than with one on this project's small products (a 0.4 s motion-capture run's position
RMSE 1.1883008940351787 mm with the default threads against 1.188300894035179 with
``OPENBLAS_NUM_THREADS=1``), so a campaign run in this process and the same run in a
single-threaded worker differed (tests/test_campaign.py). The matrices here are small
(states of 7-13, Van Loan blocks of 26), so one thread costs nothing; the trajectory
solvers ran 5-10x slower multi-threaded on the shared machine.

:func:`one_blas_thread` sets ``OPENBLAS_NUM_THREADS`` (for BLAS libraries loaded later;
a value the user set is kept) and limits the ones already loaded (threadpoolctl, only
when NumPy or SciPy is already imported).
``tpods_vision/__init__.py`` calls it on import.
"""

from __future__ import annotations

import os
import sys
from contextlib import AbstractContextManager, nullcontext


def one_blas_thread() -> None:
    """BLAS to one thread in this process: the environment for libraries loaded from
    now on, threadpoolctl for those loaded already (``OPENBLAS_NUM_THREADS`` set by the
    user is respected)."""
    want = os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if want != "1" or not any(m in sys.modules for m in ("numpy", "scipy")):
        return          # (nothing loaded yet: the environment is enough, no scan at import)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - declared dependency
        return
    threadpool_limits(1, user_api="blas")


def single_blas() -> AbstractContextManager:
    """Context manager limiting the loaded BLAS libraries to one thread (no-op without
    threadpoolctl); for code that must not depend on the process-wide setting."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - declared dependency
        return nullcontext()
    return threadpool_limits(1, user_api="blas")
