"""The one atomic writer: the destination holds the old file or the new one,
never a part, and no temporary file is left either way."""

from __future__ import annotations

import zipfile

import pytest
import torch

from common.atomic import save_atomic, write_atomic, write_text_atomic


def test_replaces_and_leaves_only_the_finished_file(tmp_path):
    path = tmp_path / "checkpoints" / "last.pt"
    save_atomic({"w": torch.arange(3)}, path)
    save_atomic({"w": torch.arange(4)}, path)
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]
    assert torch.equal(torch.load(path)["w"], torch.arange(4))
    assert zipfile.is_zipfile(path)
    legacy = save_atomic({"w": torch.arange(2)}, tmp_path / "n.net", legacy=True)
    assert not zipfile.is_zipfile(legacy)  # the public .net format
    assert torch.equal(torch.load(legacy)["w"], torch.arange(2))


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = write_text_atomic(tmp_path / "results.json", '{"a": 1}')

    def half(f):
        f.write(b'{"a": ')
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        write_atomic(path, half)
    assert path.read_text() == '{"a": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]
