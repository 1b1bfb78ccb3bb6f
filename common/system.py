"""The process's machine settings: the torch device, the CPU's float mode, thread
limits and peak memory. Imports torch (and cv2 where threads are limited) only."""

from __future__ import annotations

import contextlib
import resource
import threading
from collections.abc import Iterator
from typing import Any

import torch

#: Environment for every actor process: one thread for OpenCV's, torch's and the
#: BLAS pools, so N actors on N cores do not oversubscribe them.
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENCV_FOR_THREADS_NUM": "1",
}


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when present), ``cpu`` or ``cuda[:N]``; CUDA asked for on a
    machine without it is an error here, not at the first tensor moved."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r} but CUDA is not available")
    return torch.device(name)


#: Per thread (the CPU's float mode is a per-thread register): how deep in
#: :func:`flush_denormals` blocks this thread is.
_flush = threading.local()


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush denormal floats to zero on the CPU while the block runs (off after the
    outermost block: blocks nest, so the black box run inside the learner's block
    leaves it on).

    DISK's logits span hundreds of units, so its softmax gradients underflow into
    denormals, which CPUs process far slower: measured at 240x320, the backward
    pass took 3.8 s with them and 2.1 s flushed (SuperPoint: no change). OpenCV's
    RANSAC meets them too: on real training matches a run took 194 ms without and
    134 ms with (results identical on all 54 runs checked, issue 18). Nothing the
    learner or the black box computes is that small on purpose.
    """
    depth = getattr(_flush, "depth", 0)
    if depth == 0:
        torch.set_flush_denormal(True)
    _flush.depth = depth + 1
    try:
        yield
    finally:
        _flush.depth = depth
        if depth == 0:
            torch.set_flush_denormal(False)


def limit_to_one_thread() -> Any:
    """One thread for OpenCV, torch and BLAS: an actor owns exactly one CPU.

    Returns the threadpoolctl limiter (keep it alive) or None when threadpoolctl
    is not installed.
    """
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1)


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
