"""The process's machine settings: device names, the denormal flush, thread limits
(in a child process, so this one keeps its own) and peak memory against the
kernel's own account."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.system import flush_denormals, peak_rss_mb, resolve_device

ROOT = Path(__file__).resolve().parents[2]


def test_resolve_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    cuda = torch.cuda.is_available()
    assert resolve_device("auto").type == ("cuda" if cuda else "cpu")
    if cuda:
        assert resolve_device("cuda:0") == torch.device("cuda:0")
    else:
        with pytest.raises(ValueError, match="'cuda:1' but CUDA is not available"):
            resolve_device("cuda:1")


def test_flush_denormals_only_inside_the_block():
    tiny = torch.tensor([1e-40], dtype=torch.float32)  # a float32 denormal
    assert (tiny * 1.0).item() != 0.0
    with flush_denormals():
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0


def test_flush_denormals_nests_and_stays_on_until_the_outermost_block_ends():
    tiny = torch.tensor([1e-40], dtype=torch.float32)
    with flush_denormals():
        with flush_denormals():  # e.g. the in-process black box inside the learner
            assert (tiny * 1.0).item() == 0.0
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0


def _vm_hwm_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1024.0
    raise AssertionError("no VmHWM in /proc/self/status")


def test_peak_rss_is_the_kernels_high_water_mark_and_grows():
    before = peak_rss_mb()
    assert before == pytest.approx(_vm_hwm_mb(), abs=2.0)
    block = np.ones(200 * 2**20 // 8)  # 200 MiB touched
    after = peak_rss_mb()
    assert after == pytest.approx(_vm_hwm_mb(), abs=2.0)
    assert after >= before
    assert after >= block.nbytes / 2**20  # at least the block itself is resident
    del block


def test_limit_to_one_thread_in_a_fresh_process():
    code = (
        "import cv2, torch\n"
        "from common.system import limit_to_one_thread\n"
        "torch.set_num_threads(2); cv2.setNumThreads(2)\n"
        "keep = limit_to_one_thread()\n"
        "print(cv2.getNumThreads(), torch.get_num_threads())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "1"]
