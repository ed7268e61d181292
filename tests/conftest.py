"""Fixtures shared by test packages."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a whole test module (``pytestmark = usefixtures(...)``): the
    networks of the model and layer tests are tiny, and on the shared 2-core machine two threads
    contend and slow them down many times (a process a test kills inherits the setting)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
