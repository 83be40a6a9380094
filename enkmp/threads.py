"""One thread count for every library in a run: BLAS (numpy's OpenBLAS, scipy's), OpenMP and torch.

Every entry point (`enkmp run`, `compare`, `sweep` and its local or Dask workers, `tune`,
asv) calls `pin` before it plans, so that no planner gets more cores than another: NumPy
planners would otherwise use OpenBLAS's pool and torch planners torch's, each sized to the
machine. The default is 1 thread per run (`DEFAULT_THREADS`).
"""
from __future__ import annotations

import os

DEFAULT_THREADS = 1
_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_limits = []  # threadpoolctl limiters kept alive for the life of the process
_requested = [DEFAULT_THREADS]


def requested() -> int:
    """The thread count this process was last pinned to (`DEFAULT_THREADS` before any
    `pin`): what a `enkmp.sweep.RunSpec` made here runs with unless it says otherwise."""
    return _requested[-1]


def pin(threads: int = DEFAULT_THREADS) -> int:
    """Limit this process (and the processes it starts) to `threads` threads; returns it.

    Sets the environment variables that libraries read when they start (for child
    processes, and for libraries not loaded yet), limits the pools already loaded through
    threadpoolctl, and sets torch's intra- and inter-op thread counts when torch is
    importable (it is imported here, so its pool is sized before any planner runs).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    _requested.append(threads)
    for name in _ENV:
        os.environ[name] = str(threads)
    from threadpoolctl import threadpool_limits

    _limits.append(threadpool_limits(limits=threads))
    try:
        import torch
    except ImportError:  # torch-free installs still pin BLAS
        return threads
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:  # only settable before torch's first parallel work; the intra-op count is what matters
        pass
    return threads


def current() -> dict:
    """The thread counts in force now, per library (for the record of a timing)."""
    from threadpoolctl import threadpool_info

    info = {f"{p['internal_api']}:{os.path.basename(p['filepath'])}": p["num_threads"] for p in threadpool_info()}
    try:
        import torch

        info["torch"] = torch.get_num_threads()
    except ImportError:
        pass
    return info
