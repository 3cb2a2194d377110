"""Shared fixtures for the Depth-UP tests."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def single_torch_thread():
    """Run each test on one intra-op thread, then restore the previous setting.

    The small convolutions here are dominated by thread start-up and, on a busy shared
    machine, by waiting for cores; one thread is both faster and steadier.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
