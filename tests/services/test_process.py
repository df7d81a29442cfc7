"""A service process's start-up settings."""

from __future__ import annotations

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
