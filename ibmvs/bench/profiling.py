"""Per-stage and per-kernel breakdowns of a view from :mod:`torch.profiler` events.

The model marks its stages with ``record_function("ibmvs.<stage>")``; the benchmark marks the
whole view with :data:`VIEW_RANGE`.
"""
from __future__ import annotations

#: ``record_function`` ranges of the model, in the order they are reported.
STAGES = ("fpn", "dnet0", "dnet1", "dnet2", "wnet0", "wnet1", "wnet2", "sampling", "update")
RANGE_PREFIX = "ibmvs."
VIEW_RANGE = "ibmvs.bench.view"


def stage_breakdown(events) -> dict:
    """Per model range: ``{calls, cpu_ms, device_ms}`` from a profiler's ``events()``.

    ``cpu_ms`` is the inclusive CPU time of the range; ``device_ms`` the summed duration of the
    kernels launched inside it (None without CUDA). The key ``view`` holds the whole profiled view.
    """
    from torch.autograd import DeviceType

    names = {RANGE_PREFIX + s: s for s in STAGES}
    names[VIEW_RANGE] = "view"
    out = {s: {"calls": 0, "cpu_ms": 0.0, "device_ms": 0.0} for s in (*STAGES, "view")}
    has_device = False
    for e in events:
        key = names.get(e.name)
        if key is None or e.device_type != DeviceType.CPU:
            continue  # skip the GPU-side copies of user annotations
        out[key]["calls"] += 1
        out[key]["cpu_ms"] += e.cpu_time_total / 1e3
        dev = e.device_time_total / 1e3
        out[key]["device_ms"] += dev
        has_device = has_device or dev > 0
    if not has_device:
        for v in out.values():
            v["device_ms"] = None
    return out


def top_operators(prof, n: int, device: bool) -> list[dict]:
    """The ``n`` costliest entries of a profile: ``{name, calls, ms, share}`` (``share`` of the total).

    ``device=True``: the device's own entries (kernels, copies) by their time; the CPU-side
    operators that launched them are left out, or every kernel would count twice.
    ``device=False``: the CPU operators by their self time.
    """
    from torch.autograd import DeviceType

    rows = []
    for e in prof.key_averages():
        if device and e.device_type == DeviceType.CPU:
            continue
        ms = (e.self_device_time_total if device else e.self_cpu_time_total) / 1e3
        if ms > 0:
            rows.append({"name": e.key[:160], "calls": int(e.count), "ms": ms})
    total = sum(r["ms"] for r in rows) or 1.0
    rows.sort(key=lambda r: -r["ms"])
    return [{**r, "share": r["ms"] / total} for r in rows[:n]]

