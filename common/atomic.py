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
    return write_atomic(path, lambda f: torch.save(obj, f, **kwargs))


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda f: f.write(text.encode()))
