"""One thread policy for numba kernels and BLAS (ground floor).

Every parallel numba kernel of voxlung runs on its full thread team only when the work is
large enough to pay for waking it: below :data:`PARALLEL_MIN_DOFS` values a kernel runs on
one thread (on shared cores, waking a thread team costs far more than the microseconds of
work of a small product).

- :func:`serial_below` — the "one thread when small" rule, as a context manager;
- :func:`run_kernel` — call one kernel under that rule;
- :func:`numba_threads` — run a block with a given numba thread count;
- :func:`level_threads` — run one level of a multilevel method (a multigrid level) on a
  given thread count, or on one thread when the level is small;
- :func:`blas_threads` — run a block with a given OpenBLAS thread count in every OpenBLAS the
  process has loaded (numpy's and scipy's own copies).

All of them restore the previous counts on exit, also on an exception.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba

__all__ = ["PARALLEL_MIN_DOFS", "serial_below", "run_kernel", "numba_threads", "level_threads",
           "blas_threads"]

#: below this many values (DOFs, voxels) a parallel kernel runs on one numba thread
PARALLEL_MIN_DOFS = 1 << 16

_BLAS_SYMBOLS = (("openblas_get_num_threads", "openblas_set_num_threads"),
                 ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                 ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                 ("openblas_get_num_threads64_", "openblas_set_num_threads64_"))


@contextlib.contextmanager
def serial_below(size: int, threshold: int = PARALLEL_MIN_DOFS) -> Iterator[None]:
    """Run the block on one numba thread when ``size < threshold``; else change nothing."""
    threads = numba.get_num_threads()
    if int(size) < threshold and threads > 1:
        numba.set_num_threads(1)
        try:
            yield
        finally:
            numba.set_num_threads(threads)
    else:
        yield


def run_kernel(fn, size: int, *args, threshold: int = PARALLEL_MIN_DOFS):
    """``fn(*args)`` under :func:`serial_below` ``(size, threshold)``; returns its result."""
    with serial_below(size, threshold):
        return fn(*args)


@contextlib.contextmanager
def numba_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` numba threads (restored after); ``None`` changes nothing."""
    if n is None:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(old)


def level_threads(size: int, threads: int) -> contextlib.AbstractContextManager:
    """Run one level of a multilevel method (``size`` values) on ``threads`` numba threads,
    or on one below :data:`PARALLEL_MIN_DOFS` (read at the call); the previous count is
    restored on exit. Nested levels each set their own count, so a coarse level's single
    thread ends with it and its finer level goes on with ``threads``."""
    return numba_threads(threads if int(size) >= PARALLEL_MIN_DOFS else 1)


@contextlib.contextmanager
def blas_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` OpenBLAS threads in every OpenBLAS the process has loaded,
    restoring the old counts after; ``None`` changes nothing.

    Why: CG on small systems (10³–10⁵ DOFs) makes thousands of small dot products and
    axpys; when the cores are shared, each threaded BLAS call waits for a descheduled
    helper thread (the inverse's recovery case is the one that shows it most).
    """
    if n is None:
        yield
        return
    import ctypes

    restore = []
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = {ln.split()[-1] for ln in f
                     if "openblas" in ln.lower() and ln.split()[-1].startswith("/")}
    except OSError:  # not Linux: leave the threads alone
        paths = set()
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, set_ in _BLAS_SYMBOLS:
            g, s = getattr(lib, get, None), getattr(lib, set_, None)
            if g is not None and s is not None:
                old = int(g())
                s(int(n))
                restore.append((s, old))
                break
    try:
        yield
    finally:
        for s, old in restore:
            s(old)
