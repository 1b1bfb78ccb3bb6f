"""Strict reading and atomic writing of backbone weight files. Imports torch only."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch


class WeightsError(ValueError):
    """A weights file cannot be used; the message names the file and the key."""


def read_checkpoint(path: str | os.PathLike) -> object:
    """``torch.load`` a file on the CPU with tensors only (``weights_only``).

    Raises:
        FileNotFoundError: the file does not exist.
        WeightsError: the file is not a readable torch checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types on bad files
        raise WeightsError(f"{path}: not a readable torch checkpoint ({exc})") from exc


def check_state_dict(
    state: object, expected: Mapping[str, torch.Tensor], path: str | os.PathLike
) -> dict[str, torch.Tensor]:
    """Check ``state`` has exactly the keys and shapes of ``expected``.

    Returns the state as a plain dict; raises :class:`WeightsError` naming the file
    and the first offending key (missing, unexpected, not a tensor, wrong shape).
    """
    if not isinstance(state, Mapping):
        raise WeightsError(
            f"{path}: expected a state dict (a mapping of names to tensors), got "
            f"{type(state).__name__}"
        )
    missing = [k for k in expected if k not in state]
    if missing:
        raise WeightsError(
            f"{path}: missing key {missing[0]!r}"
            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        raise WeightsError(
            f"{path}: unexpected key {unexpected[0]!r}"
            + (f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else "")
        )
    for key, ref in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor):
            raise WeightsError(
                f"{path}: key {key!r} is a {type(value).__name__}, not a tensor"
            )
        if value.shape != ref.shape:
            raise WeightsError(
                f"{path}: key {key!r} has shape {tuple(value.shape)}, "
                f"expected {tuple(ref.shape)}"
            )
    return dict(state)
