"""A service process's start-up settings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from services.process import init_process


def test_init_process_sets_torchs_thread_count_for_the_process():
    before = torch.get_num_threads()
    try:
        init_process(torch_threads=2)
        assert torch.get_num_threads() == 2
        init_process(torch_threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="torch_threads"):
        init_process(torch_threads=0)


ROOT = Path(__file__).resolve().parents[2]
STEP_FAULTS = """
import resource, torch

def step():  # a training step's pattern: tens of megabytes of tensors, then all of them freed
    blocks = [torch.empty(1 << 18).fill_(1.0) for _ in range(40)]  # 40 x 1 MiB, every page written
    del blocks

step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_init_process_keeps_freed_memory_so_a_repeated_step_does_not_fault_its_pages_in_again():
    """Ten repeats of a step that writes 40 MiB of fresh tensors: with glibc's defaults the heap is
    trimmed after each and its pages are faulted in again (about 20,000 faults here); after
    `init_process` they are reused (1,000-1,500 faults here)."""

    def faults(setup: str) -> int:
        out = subprocess.run([sys.executable, "-c", setup + STEP_FAULTS], capture_output=True, text=True, check=True,
                             cwd=ROOT)  # fmt: skip
        return int(out.stdout.strip().splitlines()[-1])

    default = faults("")
    kept = faults("from services.process import init_process\ninit_process(torch_threads=1)\n")
    assert kept * 4 < default, (kept, default)
