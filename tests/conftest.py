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


def _avd(model, store, rows) -> float:
    import numpy as np

    x = torch.as_tensor(np.asarray(store.vertices[rows]), dtype=torch.float32)
    with torch.no_grad():
        return float((model.decode(model.encode(x)).double() - x.double()).norm(dim=-1).mean())


@pytest.fixture
def avd_of():
    """``avd_of(model, store, rows)``: the mean vertex distance (mm, float64) of the model's
    reconstructions of the store's faces ``rows``."""
    return _avd


def _starts_as_linear(fresh, lin, store, parts, atol: float = 1e-4) -> None:
    import numpy as np

    for rows in parts:
        x = torch.as_tensor(np.asarray(store.vertices[rows]), dtype=torch.float32)
        with torch.no_grad():
            torch.testing.assert_close(fresh.decode(fresh.encode(x)), lin.decode(lin.encode(x)).float(),
                                       rtol=0, atol=atol)


@pytest.fixture
def assert_starts_as_linear():
    """``check(fresh, lin, store, parts, atol=1e-4)``: an untrained ``residual=linear`` model
    reconstructs the faces of every index array in ``parts`` as ``lin`` (facefactor's linear model
    on the same split) does, to ``atol`` mm."""
    return _starts_as_linear
