"""ibmvs.device: the --device resolver and the host allocator setting (measured by page faults)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from ibmvs.device import MALLOC_TUNING_ENV, keep_freed_host_memory, resolve_device
from ibmvs.errors import InputError


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("tpu", "gpu0", "cuda:x"):
        with pytest.raises(InputError, match="expected auto, cpu, cuda or cuda:N"):
            resolve_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            resolve_device("cuda")


# A chain of layer-like steps, ``x = x * 1.5`` on 48 MiB (the output is allocated while the input is
# alive, then the input is freed), printing the minor page faults of steps 21-40: glibc mmaps blocks
# this large afresh every time unless freed heap memory is kept for reuse (then the heap grows
# for the first few steps, to about one more buffer, and stays).
_PROBE = r"""
import json, resource, torch
from ibmvs.device import keep_freed_host_memory
applied = keep_freed_host_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
x = torch.ones(12 << 20)
for _ in range(20):
    x = x * 1.5
f0 = faults()
for _ in range(20):
    x = x * 1.5
print(json.dumps({"applied": applied, "faults": faults() - f0}))
"""


def _probe(tuning: str) -> dict:
    env = dict(os.environ, **{MALLOC_TUNING_ENV: tuning}, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_freed_host_memory_avoids_page_faults_of_a_reallocated_buffer():
    base, tuned = _probe("0"), _probe("1")
    assert base["applied"] is False
    if not tuned["applied"]:
        pytest.skip("not glibc: mallopt is not available")
    pages = 20 * (48 << 20) // 4096  # of the twenty outputs
    assert base["faults"] > pages // 2  # mmap'd afresh: every page faulted in again
    assert tuned["faults"] < pages // 8  # freed heap blocks reused (measured: none faulted after ~13 steps)


def test_keep_freed_host_memory_switch(monkeypatch):
    monkeypatch.setenv(MALLOC_TUNING_ENV, "0")
    assert keep_freed_host_memory() is False
