"""Bit-identical numerics whatever the machine's thread count.

OpenBLAS splits a dot product, a matrix-vector product or a Cholesky update
over its threads and adds the partial sums in an order that depends on how
many there are.  The result differs in the last bits, and an eigensolve
amplifies that: the same cloud analysed by a worker with 1 BLAS thread and by
one with 2 gave eigenvectors that differed in their last bits (well-posed
clouds), and on an ill-posed reduced problem (a scan with islands of 6-9
points, before :mod:`hks.fragments`) eigenvalues that differed in the *first*
digit, so one run failed with "values contain NaN or Inf" and another with
"default times need at least two non-zero eigenvalues".  The worker's thread
count is ``cores // workers`` (``worker.main``), so the bits depended on the
deployment.

Everything the analysis computes therefore runs with one BLAS thread (measured
on a generated box of 5k and 12k points: the same time as with two, since the
heavy work - the sparse factorisation and the compiled loops - is not BLAS).
The compiled loops (numba ``prange``) write disjoint outputs per element and
need no pinning: their results were bit-identical with 1 and 2 threads.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import threadpool_limits

#: BLAS threads of every deterministic computation
BLAS_THREADS = 1


@contextmanager
def deterministic_blas() -> Iterator[None]:
    """Run the body with BLAS_THREADS BLAS threads (all BLAS libraries loaded)."""
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        yield
