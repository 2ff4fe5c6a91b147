"""Replaying a view's depth inference from a CUDA graph (``IBMVS.cuda_graphs``).

A view's ``T`` iterations launch thousands of small kernels whose shapes depend only on the image
size, ``S``, ``T`` and the settings, so after one eager run the whole inference can be recorded
once (``torch.cuda.CUDAGraph``) and replayed for every later view of that size: the CPU no longer
launches kernel by kernel, and the GPU runs them back to back.

Policy (:class:`InferGraphs`): a call *signature* (the inputs' shapes, strides, dtypes and device,
plus the settings that change which kernels run) seen for the first time runs eagerly; seen a
second time it is captured and from then on replayed. Only the latest captured signature of each
*slot* is kept, because a graph keeps its memory pool (about one eager view's peak) reserved while
it lives; :meth:`IBMVS.infer` uses the span of iterations as the slot, so a view that runs in
several passes (the coarse start) keeps one graph per pass. A capture that fails (an op that
synchronises with the host, say) is reported once and that signature runs eagerly from then on.
"""
from __future__ import annotations

import warnings
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Sequence

import torch


def signature(tensors: Sequence[torch.Tensor], extra: tuple = ()) -> tuple:
    """What a captured graph depends on: per input ``(shape, stride, dtype, device)``, the autocast
    and inference-mode state, and ``extra`` (settings chosen by the caller)."""
    dev = tensors[0].device.type
    amp = (torch.is_autocast_enabled(dev), torch.get_autocast_dtype(dev)) if dev == "cuda" else None
    layout = tuple((tuple(x.shape), x.stride(), x.dtype, str(x.device)) for x in tensors)
    return layout, amp, torch.is_inference_mode_enabled(), torch.is_grad_enabled(), extra


@dataclass
class _Graph:
    key: tuple
    graph: torch.cuda.CUDAGraph
    inputs: list[torch.Tensor]  # static inputs: each call copies its tensors into these
    outputs: tuple[torch.Tensor, ...]  # static outputs: each replay overwrites them


class InferGraphs:
    """Capture-on-second-sight cache of the latest CUDA graph per slot (see the module docstring).

    ``run(fn, inputs, extra, slot)`` returns ``fn(*inputs)`` (a tuple of tensors): eagerly, or by
    replaying the graph of ``fn`` captured for the signature of ``inputs`` and ``extra``. ``fn``
    must depend on nothing but ``inputs`` and what ``extra`` names, and must not synchronise
    with the host. The returned tensors are fresh copies (later replays do not overwrite them).
    """

    def __init__(self):
        self.seen: Counter = Counter()
        self.failed: set = set()
        self.graphs: dict = {}  # slot -> its latest captured graph
        self.captures = 0  # graphs captured so far (for tests and reports)
        self.replays = 0

    def clear(self, counts: bool = False) -> None:
        """Drop the captured graphs (and their memory pools) and forget the signatures seen; ``counts``:
        also zero :attr:`captures` and :attr:`replays`."""
        self.graphs.clear()
        self.seen.clear()
        self.failed.clear()
        if counts:
            self.captures = self.replays = 0

    def run(self, fn: Callable[..., tuple], inputs: Sequence[torch.Tensor], extra: tuple = (),
            slot=None) -> tuple:
        key = signature(inputs, extra)
        entry = self.graphs.get(slot)
        if entry is not None and entry.key == key:
            return self._replay(entry, inputs)
        self.seen[key] += 1
        if self.seen[key] < 2 or key in self.failed:
            return fn(*inputs)
        self.graphs.pop(slot, None)  # release the slot's previous graph and its pool before capturing a new one
        try:
            self.graphs[slot] = self._capture(key, fn, inputs)
        except RuntimeError as err:  # e.g. "operation not permitted when stream is capturing"
            self.failed.add(key)
            warnings.warn(f"CUDA graph capture failed, this view size runs eagerly: {str(err).splitlines()[0]}")
            if inputs[0].is_cuda:
                torch.cuda.synchronize(inputs[0].device)
            return fn(*inputs)
        return self._replay(self.graphs[slot], inputs)

    def _capture(self, key: tuple, fn: Callable[..., tuple], inputs: Sequence[torch.Tensor]) -> _Graph:
        static = [x.clone() for x in inputs]
        dev = static[0].device
        torch.cuda.synchronize(dev)
        graph = torch.cuda.CUDAGraph()
        # autocast's cache of cast weights would hand the graph tensors that live outside its
        # pool (and are freed when the caller's autocast region ends): cast inside the graph instead
        amp = torch.autocast("cuda", dtype=torch.get_autocast_dtype("cuda"), enabled=torch.is_autocast_enabled("cuda"),
                             cache_enabled=False)
        with amp, torch.cuda.graph(graph):
            outputs = tuple(fn(*static))
        self.captures += 1
        return _Graph(key, graph, static, outputs)

    def _replay(self, entry: _Graph, inputs: Sequence[torch.Tensor]) -> tuple:
        for dst, src in zip(entry.inputs, inputs):
            if dst.data_ptr() != src.data_ptr():
                dst.copy_(src)
        entry.graph.replay()
        self.replays += 1
        return tuple(x.clone() for x in entry.outputs)


def graphs_supported(x: torch.Tensor) -> bool:
    """Whether a computation on ``x``'s device can be captured (CUDA, and not already capturing)."""
    return x.is_cuda and not torch.cuda.is_current_stream_capturing()


__all__ = ["InferGraphs", "graphs_supported", "signature"]
