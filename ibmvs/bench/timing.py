"""Timing on the device (CUDA events or the host clock) and the device description."""
from __future__ import annotations

import gc
import time

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class ViewTimer:
    """Times one call: CUDA events on CUDA (``device_ms``), always the host wall time (``wall_ms``)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.device_ms: float | None = None
        self.wall_ms = 0.0

    def __enter__(self):
        sync(self.device)
        if self.device.type == "cuda":
            self._start = torch.cuda.Event(enable_timing=True)
            self._end = torch.cuda.Event(enable_timing=True)
            self._start.record()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            self._end.record()
            self._end.synchronize()
            self.device_ms = float(self._start.elapsed_time(self._end))
        self.wall_ms = (time.perf_counter() - self._t0) * 1e3
        return False

    @property
    def ms(self) -> float:
        return self.device_ms if self.device_ms is not None else self.wall_ms


def device_info(device: torch.device) -> dict:
    info = {"device": str(device), "torch": torch.__version__, "cuda": torch.version.cuda,
            "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
            "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(name=p.name, total_memory_bytes=int(p.total_memory), capability=f"{p.major}.{p.minor}")
    else:
        import platform

        info.update(name=platform.processor() or platform.machine(), threads=torch.get_num_threads())
    return info


def release_memory(device: torch.device) -> None:
    """Collect garbage and return cached blocks to the device (between benchmark configurations)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
