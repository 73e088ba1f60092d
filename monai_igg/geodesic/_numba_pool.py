"""Launching the fused numba CPU kernels of the geodesic core (:mod:`._coadjoint_cpu`, :mod:`._sampling_cpu`).

One place decides, for every kernel family, whether a launch may use numba's thread pool: the pool belongs to the
process that started it, and GNU OpenMP's threading layer terminates a child forked after that (a ``DataLoader``
worker) as soon as the child launches a threaded kernel. Such a child gets the serial build of each kernel.
"""

from __future__ import annotations

import os
import threading

import torch

_POOL: dict = {"pid": None}
# numba's threading layers are not all safe for concurrent launches from two Python threads (e.g. a thread-based
# data loader shooting geodesics): one launch at a time.
_LOCK = threading.Lock()


def launch_threads() -> int:
    """The threads a launch uses: torch's (``torch.set_num_threads``), at most numba's ``NUMBA_NUM_THREADS``."""
    import numba

    return max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))


def launch(kernels: dict, key: tuple, *args) -> None:
    """Run ``kernels[(*key, threaded)]`` on ``args``, tensors (contiguous, CPU) passed as their numpy views."""
    import numba

    torch_threads = torch.get_num_threads()
    threads = launch_threads()
    # threaded (also for one thread: its loops were measured 2.5x faster than the serial build's on 64^3) only in
    # the process that started numba's pool
    threaded = _POOL["pid"] in (None, os.getpid())
    with _LOCK:
        if threaded:
            _POOL["pid"] = os.getpid()
            numba.set_num_threads(threads)  # the same parallelism as torch's own kernels (torch.set_num_threads)
        try:
            kernels[(*key, threaded)](*(a.detach().numpy() if isinstance(a, torch.Tensor) else a for a in args))
        finally:
            # numba's OpenMP layer starts its pool with NUMBA_NUM_THREADS threads and sets the OpenMP thread count,
            # which torch shares: torch.set_num_threads(1) silently became 2 (and results changed by rounding)
            if torch.get_num_threads() != torch_threads:
                torch.set_num_threads(torch_threads)
