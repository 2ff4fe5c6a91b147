"""Shared test fixtures."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ibmvs import ops

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data`` beside the repository; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present (fresh clone)")
    return SHARED_DATA


@pytest.fixture(scope="module")
def one_cpu_thread():
    """One intra-op thread for a module: on the shared 2-core test machine, thread hand-offs on tiny
    tensors cost more than they save (restored afterwards)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def torch_ops(one_cpu_thread):
    """The pure-PyTorch ops (no extension build inside the module) on one thread (restored afterwards)."""
    previous = ops.get_backend()
    ops.set_backend("torch")
    yield
    ops.set_backend(previous)
