"""ibmvs.memtrace: the peak of live tensor bytes, against allocations whose sizes are known."""
from __future__ import annotations

import torch
from torch.profiler import record_function

from ibmvs.memtrace import trace_peak

MB = 1 << 20


def test_peak_of_a_known_allocation_sequence():
    """a (4 MiB), b = a * 2 (4 MiB), free a, c = b + 1 (4 MiB) inside a range, free b: at most two
    4 MiB tensors were alive at once, and c (returned) is what remains."""

    def work():
        a = torch.empty(MB, dtype=torch.float32)
        b = a.fill_(1.0) * 2
        del a
        with record_function("inner"):
            c = b + 1
        del b
        return c

    c, trace = trace_peak(work)
    assert torch.equal(c, torch.full((MB,), 3.0))
    small = 4096  # scalar wrappers of the arithmetic
    assert 8 * MB <= trace.peak_bytes <= 8 * MB + small
    assert 4 * MB <= trace.end_bytes <= 4 * MB + small
    assert trace.peak_region in ("", "inner")  # the peak is reached when b and a (or b and c) are alive


def test_peak_region_names_the_innermost_open_range():
    def work():
        keep = torch.zeros(MB // 4)  # 1 MiB, before the ranges
        with record_function("outer"):
            with record_function("big"):
                x = torch.zeros(4 * MB)  # 16 MiB: the peak is inside "big"
                del x
            y = torch.zeros(MB)
        return keep, y

    _, trace = trace_peak(work)
    assert trace.peak_region == "big"
    assert 17 * MB <= trace.peak_bytes <= 17 * MB + 4096
    assert 5 * MB <= trace.end_bytes <= 5 * MB + 4096


def test_memory_allocated_before_the_call_is_not_counted():
    before = torch.zeros(8 * MB)

    def work():
        before.add_(1.0)  # in place: no allocation
        return torch.zeros(MB)

    _, trace = trace_peak(work)
    assert 4 * MB <= trace.peak_bytes <= 4 * MB + 4096
    assert before[0] == 1.0


def test_tensor_peak_script_reports_each_configuration(tmp_path, one_cpu_thread):
    """benchmarks/tensor_peak.py on a tiny view: one row per configuration, chunks as asked, and
    the peak at least the FPN features of the five images (which outlive the encoding)."""
    import json

    from tests.benchmark_script import load_benchmark

    module = load_benchmark("tensor_peak")
    out = tmp_path / "peak.json"
    assert module.main(["--resolution", "64x48", "--configs", "0,2", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [(r["source_chunk"], r["image_chunk"]) for r in rows] == [(0, 0), (4, 5)]  # 64x48: auto = all
    features = 5 * 64 * 48 * 4 * (8 + 16 / 4 + 32 / 16)
    assert all(r["peak_bytes"] >= features and r["peak_region"].startswith("ibmvs.") for r in rows)
    assert result["input_bytes"] == 5 * 3 * 64 * 48 * 4
