"""Per-view IB-MVS depth estimation with a cache of image features."""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from ibmvs.geometry import relative_pose
from ibmvs.model import IBMVS, Features, ViewCameras, auto_source_chunk, autocast, pad_to_multiple, use_channels_last
from ibmvs.model.coarse_start import (CoarseStart, FineEnd, FineEndSpec, Schedule, check_coarse_start,
                                      coarse_start_passes, pass_scales, resize_images, resolve_coarse_start,
                                      resolve_fine_end, schedule_multiple)
from ibmvs.reconstruct.views import WorkView

#: Peak bytes per (padded) pixel and source view of one view's inference (for the sources that
#: run at once), and per pixel for the reference-only part, besides the cached FPN features (56 B
#: per pixel and image in float32). Measured with :func:`ibmvs.memtrace.trace_peak` on
#: :meth:`DepthEstimator.estimate` (CPU, float32, 2026-12-18; the same per pixel from 160x128 to
#: 640x480): 656 B per source, 382 for the reference; times 1.13, the ratio of the H200's
#: ``max_memory_allocated`` to the tracer's figure for the same code (13.72 vs 12.16 GB at
#: 1984x1312, 2026-12-17). bfloat16 is float32 times 0.51, the H200's ratio (7.02 / 13.72 GB).
BYTES_PER_PIXEL_SOURCE = {"float32": 740, "bfloat16": 380}
BYTES_PER_PIXEL_REF = {"float32": 430, "bfloat16": 220}


def estimate_view_bytes(width: int, height: int, num_src: int, dtype: str, cached_images: int,
                        coarse_start: Schedule = (), fine_end: FineEnd = ()) -> int:
    """Rough peak memory of one view's depth estimation at ``width x height`` (padded).

    The activations scale with the sources that run at once (:func:`auto_source_chunk`, as
    :meth:`DepthEstimator.estimate` sets it, for every pass), the cached features with the images;
    with a coarse start (a resolved schedule) each image also keeps the features of its downscaled
    copies, ``1 / factor^2`` of the full ones each, and with a fine end those of its magnified copy,
    ``factor^2`` of them. The largest pass's activations count: the full-size one, or a fine end's.
    """
    px = width * height
    scales = [*(1 / factor for factor, _ in coarse_start), 1, *fine_end[:1]]
    feature_bytes = px * (8 + 16 / 4 + 32 / 16) * (4 if dtype == "float32" else 2) * sum(x * x for x in scales)
    big = max(scales)
    h, w = round(height * big), round(width * big)
    at_once = auto_source_chunk(h, w, num_src)
    return int(w * h * (at_once * BYTES_PER_PIXEL_SOURCE[dtype] + BYTES_PER_PIXEL_REF[dtype]) + cached_images * feature_bytes)


def view_grid(sizes: list[tuple[int, int]], coarse_start: CoarseStart, fine_end: FineEndSpec, iterations: int,
              stride: int) -> tuple[tuple[tuple[int, int], ...], FineEnd, tuple[int, int]]:
    """The coarse start, the fine end and the common padded grid of views of ``sizes`` ``(W, H)``:
    ``"auto"`` resolved by the largest side of all views (:func:`resolve_coarse_start`,
    :func:`resolve_fine_end`; the two checked together), and ``(Hp, Wp)``, the largest height and
    width rounded up to ``stride`` times the schedule's largest factor. Used by
    :class:`DepthEstimator` and, before any view exists, by reconstruct's memory check."""
    W, H = max(w for w, _ in sizes), max(h for _, h in sizes)
    schedule = resolve_coarse_start(coarse_start, W, H, iterations)
    fine_end = resolve_fine_end(fine_end, W, H, iterations)
    check_coarse_start(schedule, iterations, fine_end)
    step = stride * schedule_multiple(schedule)
    return schedule, fine_end, (max(-(-h // step) * step for _, h in sizes), max(-(-w // step) * step for w, _ in sizes))


def available_bytes(device: torch.device) -> int:
    """Free memory of the device (CUDA: free device memory; CPU: MemAvailable)."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 1 << 62  # unknown: do not limit


class DepthEstimator:
    """Runs IB-MVS per reference view; each image's FPN features are computed once (LRU cache), with a
    coarse start also those of its downscaled copies and with a fine end those of its magnified copy,
    from the same copy of the image on the device."""

    def __init__(self, model: IBMVS, views: list[WorkView], device: torch.device, dtype: str, cache_size: int,
                 coarse_start: CoarseStart = (), iters: int | None = None, fine_end: FineEndSpec = ()):
        self.model, self.views, self.device = model, views, device
        T = iters or model.cfg.iterations
        # the first iterations on downscaled images, the last on magnified ones; "auto": by the largest view and T
        self.coarse_start, self.fine_end, self.padded = view_grid([v.size for v in views], coarse_start, fine_end, T,
                                                                  model.cfg.stride)
        self.scales = tuple(scale for scale, _ in pass_scales(self.coarse_start, self.fine_end, T))  # encoded at
        self.dtype = dtype
        self.memory_format = torch.channels_last if use_channels_last(device) else torch.contiguous_format
        model.to(memory_format=self.memory_format)
        self.cache: OrderedDict[int, dict[float, Features]] = OrderedDict()  # image -> {scale: features}
        self.cache_size = max(cache_size, 1)
        self.images: dict[int, torch.Tensor] = {}

    def image(self, i: int) -> torch.Tensor:
        """``[3, H, W]`` image of view ``i`` at depth-map resolution (CPU, cached)."""
        if i not in self.images:
            self.images[i] = self.views[i].load()
        return self.images[i]

    def padded_image(self, i: int) -> torch.Tensor:
        """``[1, 3, Hp, Wp]`` image of view ``i``, zero-padded to the common grid, on the device."""
        img = pad_to_multiple(self.image(i)[None], self.model.cfg.stride, self.padded).to(self.device)
        return img.contiguous(memory_format=self.memory_format)

    def features(self, i: int) -> dict[float, Features]:
        """FPN features of view ``i``'s padded image at each of :attr:`scales` (1: full size, else
        :func:`ibmvs.model.coarse_start.resize_images`), cached."""
        if i in self.cache:
            self.cache.move_to_end(i)
            return self.cache[i]
        image = self.padded_image(i)
        with torch.inference_mode(), autocast(self.device, self.dtype):
            feats = {scale: self.model.encode(resize_images(image, scale)) for scale in self.scales}
        self.cache[i] = feats
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return feats

    @torch.inference_mode()
    def estimate(self, ref: int, sources: list[int], depth_range: tuple[float, float], iters: int):
        """Depth and confidence of view ``ref``: two ``[H, W]`` float32 numpy arrays."""
        v = self.views[ref]
        dev = self.device
        K_ref = torch.tensor(v.K, dtype=torch.float64)
        Rr, tr = torch.tensor(v.R), torch.tensor(v.t)
        Rs = torch.stack([torch.tensor(self.views[s].R) for s in sources])
        ts = torch.stack([torch.tensor(self.views[s].t) for s in sources])
        R, t = relative_pose(Rr, tr, Rs, ts)
        K_src = torch.stack([torch.tensor(self.views[s].K) for s in sources])
        cams = ViewCameras(K_ref[None].float().to(dev), K_src[None].float().to(dev), R[None].float().to(dev),
                           t[None].float().to(dev))
        self.model.source_chunk = auto_source_chunk(*self.padded, len(sources))
        d_min, d_max = torch.tensor([depth_range[0]], device=dev), torch.tensor([depth_range[1]], device=dev)

        def view_features(scale: float = 1.0) -> tuple[Features, Features]:  # (reference, sources), cached
            return self.features(ref)[scale], Features.cat([self.features(s)[scale] for s in sources])

        with autocast(self.device, self.dtype):
            if self.coarse_start or self.fine_end:
                out = coarse_start_passes(self.model, view_features, self.padded, cams, d_min, d_max, iters,
                                          self.coarse_start, fine_end=self.fine_end)
            else:
                out = self.model.infer(*view_features(), cams, d_min, d_max, iters)
        W, H = v.size
        depth = out.depth[0, 0, :H, :W].float().cpu().numpy()
        conf = out.confidence[0, 0, :H, :W].float().cpu().numpy()
        return depth.astype(np.float32), conf.astype(np.float32)
