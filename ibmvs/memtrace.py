"""Peak memory of the tensors a call allocates on the CPU, from the profiler's allocation records.

On CUDA ``torch.cuda.max_memory_allocated`` answers "how much memory did this need at most"; the
CPU has no such counter. :func:`trace_peak` runs the call under ``torch.profiler`` with
``profile_memory=True``, which records every allocation and free of the c10 CPU allocator (size
and time), and replays them in time order. The result counts tensor storage only (what
``max_memory_allocated`` counts on CUDA, without the caching allocator's rounding to blocks);
memory that a library takes from ``malloc`` directly (some oneDNN scratch buffers) is not in it.

It also names the innermost ``record_function`` range open at the peak (e.g. ``ibmvs.dnet2``),
which tells which part of a computation sets the peak.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch.profiler import ProfilerActivity, profile


@dataclass
class MemoryTrace:
    """What :func:`trace_peak` found (bytes of CPU tensor storage)."""

    peak_bytes: int
    """The most bytes allocated at any time during the call, above what was allocated when it began."""

    end_bytes: int
    """Bytes allocated during the call and still allocated at its end (net; negative when the
    call freed more than it allocated)."""

    peak_region: str
    """Innermost ``record_function`` range open at the peak ("" when none was open)."""


def trace_peak(fn: Callable[..., Any], *args, **kwargs) -> tuple[Any, MemoryTrace]:
    """``fn(*args, **kwargs)`` and the :class:`MemoryTrace` of its CPU tensor allocations.

    Slows the call down (every operator is recorded); meant for measurements, not production runs.
    """
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        result = fn(*args, **kwargs)
    memory, ranges = [], []
    for i, e in enumerate(prof.profiler.kineto_results.events()):
        if e.name() == "[memory]":
            if e.device_type().name == "CPU":
                memory.append((e.start_ns(), i, e.nbytes()))
        elif e.is_user_annotation():
            ranges.append((e.start_ns(), e.start_ns() + e.duration_ns(), e.name()))
    memory.sort()
    live = peak = 0
    peak_ns = None
    for t, _, nbytes in memory:
        live += nbytes
        if live > peak:
            peak, peak_ns = live, t
    region = ""
    if peak_ns is not None:
        open_at_peak = [r for r in ranges if r[0] <= peak_ns <= r[1]]
        if open_at_peak:
            region = max(open_at_peak)[2]  # the latest-starting open range is the innermost
    return result, MemoryTrace(int(peak), int(live), region)


__all__ = ["MemoryTrace", "trace_peak"]
