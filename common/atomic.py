"""The one atomic writer: a file is written beside its destination, then renamed
over it, so a kill never leaves half a checkpoint, weights file or results.json.
Imports torch only."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import torch


def write_atomic(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write`` on a temporary file beside ``path``, then rename it to
    ``path`` (parents made); on any error the temporary file is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_atomic(obj: object, path: str | os.PathLike, legacy: bool = False) -> Path:
    """``torch.save`` atomically; ``legacy`` writes torch's old non-zip pickle
    (the public NG-RANSAC ``.net`` format)."""
    kwargs = {"_use_new_zipfile_serialization": False} if legacy else {}

    def write(f: IO[bytes]) -> None:
        sink = _Sink(f)
        try:
            torch.save(obj, sink, **kwargs)
        except RuntimeError:
            # torch reports a failed write (a full disk) as "unexpected pos":
            # the OSError behind it says why.
            if sink.error is not None:
                raise sink.error from None
            raise

    return write_atomic(path, write)


class _Sink:
    """A file for ``torch.save`` that keeps the OSError of a failed write."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as e:
            self.error = e
            raise

    def flush(self) -> None:
        self.f.flush()


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda f: f.write(text.encode()))
