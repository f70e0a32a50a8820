"""Single-threaded BLAS for the dense/sparse linear algebra of the solvers.

On the shared 2-core machine OpenBLAS threads fight other processes; SLSQP's small dense
QP steps ran 5-10x slower multi-threaded. Results do not depend on the thread count.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - declared dependency; fall back to default threads
    threadpool_limits = None


def single_blas() -> AbstractContextManager:
    """Context manager limiting BLAS to one thread (no-op without threadpoolctl)."""
    if threadpool_limits is None:
        return nullcontext()
    return threadpool_limits(1, user_api="blas")
