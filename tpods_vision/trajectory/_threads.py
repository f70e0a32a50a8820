"""Single-threaded BLAS for the dense/sparse linear algebra of the solvers
(:func:`tpods_vision.threads.single_blas`): on the shared 2-core machine OpenBLAS threads
fight other processes; SLSQP's small dense QP steps ran 5-10x slower multi-threaded."""

from tpods_vision.threads import single_blas

__all__ = ["single_blas"]
