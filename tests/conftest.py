"""Shared test fixtures."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _restore_torch_state():
    """In-process runs call torch.set_num_threads and torch.manual_seed; undo both after each test."""
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    yield
    torch.set_num_threads(threads)
    torch.set_rng_state(rng)
