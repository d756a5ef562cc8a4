"""BLAS on one thread around the matrix products whose last bits would depend on its threads.

numpy hands a large matrix product to BLAS, which splits it over its threads (OpenBLAS:
one per core), and the split decides which of its kernels computes an entry, so the last
bits of a product over all frames depend on the number of BLAS threads: the single joint's
activations moved by up to 4.4e-16 between one and two threads, its forces by 5.7e-14 N.
The results would then differ between machines with other numbers of cores, between a
Python session and a LocalCluster worker (whose nanny sets one thread) and with the
environment. Products that are all of a frame batch (the muscle geometry) therefore run
in :func:`one_blas_thread`; one thread costs them about 0.05 ms per 1001 frames.

``threadpoolctl`` (the library scikit-learn uses for this) sets and restores BLAS's
threads; entering the context takes about 10 µs. OpenBLAS takes the setting only from the
main thread (from another one it keeps its own, which threadpoolctl cannot change): a Dask
worker's task threads run with the one thread the worker's nanny sets.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["one_blas_thread"]


@functools.cache
def _controller():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS on one thread inside, its setting before restored on leaving (contexts nest)."""
    with _controller().limit(limits=1, user_api="blas"):
        yield
