"""Torch helpers of the learner's process: the device and the CPU's float mode.
Imports torch only."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r} but CUDA is not available")
    return torch.device(name)


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush denormal floats to zero on the CPU while the block runs (off after).

    DISK's logits span hundreds of units, so its softmax gradients underflow into
    denormals, which CPUs process far slower: measured at 240x320, the backward
    pass took 3.8 s with them and 2.1 s flushed (SuperPoint: no change). Nothing
    the learner computes is that small on purpose.
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
