"""Where the work runs: the ``--device`` option of every command, and the host allocator setting
that CPU inference wants.

CPU inference allocates and frees activation buffers of tens to hundreds of MB for every layer.
glibc serves blocks that large with ``mmap`` and returns them with ``munmap`` on free, so every
layer of every iteration faults its buffers in again page by page: on the 2-core development
machine that was 49.5 of 132 CPU-seconds of a 640x480 view (benchmarks/README.md).
:func:`keep_freed_host_memory` makes glibc keep freed memory for reuse instead.
"""
from __future__ import annotations

import ctypes
import os
import sys

import torch

from ibmvs.errors import InputError

#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
#: Environment switch: ``IBMVS_MALLOC_TUNING=0`` leaves the allocator as it is.
MALLOC_TUNING_ENV = "IBMVS_MALLOC_TUNING"


def resolve_device(name: str) -> torch.device:
    """``auto`` / ``cpu`` / ``cuda`` / ``cuda:N`` -> a device that exists (:class:`InputError` otherwise).

    ``auto`` is the first GPU when there is one, else the CPU.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise InputError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    return dev


def keep_freed_host_memory() -> bool:
    """Serve large host allocations from the heap and never give freed heap memory back (glibc).

    Afterwards a freed activation buffer is reused by the next allocation without page faults;
    the price is that the process keeps its peak heap until it exits (peak resident memory 19 %
    higher at 640x480 on the CPU, measured). Process-wide and for the rest of the process; the
    ``ibmvs`` command calls it once at start. Returns whether it took effect: not on other C
    libraries (macOS, musl), nor with ``IBMVS_MALLOC_TUNING=0``.
    """
    if os.environ.get(MALLOC_TUNING_ENV, "1").strip() == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # no mmap for large blocks (they come from the heap), and no trimming of the heap's top
    return mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1


__all__ = ["MALLOC_TUNING_ENV", "keep_freed_host_memory", "resolve_device"]
