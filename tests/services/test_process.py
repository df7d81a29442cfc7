"""A service process's start-up settings."""

from __future__ import annotations

import resource
import sys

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


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_init_process_keeps_freed_memory_so_a_repeated_step_does_not_fault_its_pages_in_again():
    init_process(torch_threads=torch.get_num_threads())

    def step() -> None:  # a training step's pattern: tens of megabytes of tensors, then all freed
        blocks = [torch.empty(1 << 18).fill_(1.0) for _ in range(40)]  # 40 x 1 MiB, every page written
        del blocks

    step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        step()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 1000, faults  # the pages of one step alone are 10,240; ten steps fault none of them again
