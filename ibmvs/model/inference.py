"""Depth estimation for one reference view of any size: padding, inference mode, cropping."""
from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F

from ibmvs.model.coarse_start import FineEnd, Schedule, coarse_start_infer, schedule_multiple
from ibmvs.model.network import IBMVS, DepthOutput, Features, ViewCameras


def pad_to_multiple(images: torch.Tensor, multiple: int, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Zero-pad ``[..., H, W]`` on the right and bottom to ``size`` or the next multiple.

    Padding on the right/bottom leaves the intrinsics unchanged (COLMAP corner convention).
    """
    H, W = images.shape[-2:]
    Ht, Wt = size if size is not None else (-(-H // multiple) * multiple, -(-W // multiple) * multiple)
    if (Ht, Wt) == (H, W):
        return images
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:])
    x = F.pad(x, (0, Wt - W, 0, Ht - H))
    return x.reshape(*lead, *x.shape[-3:])


#: Pixels times sources that one D-Net/W-Net batch holds at most under automatic chunking
#: (:attr:`IBMVS.source_chunk`): 2^21, i.e. all four sources up to 0.5 Mpx, two up to 1 Mpx, one
#: per batch from 2 Mpx on (the paper's 1984x1312 setting).
SOURCE_CHUNK_PIXELS = 1 << 21


def auto_source_chunk(height: int, width: int, sources: int) -> int:
    """Sources per batch for an ``height x width`` view with ``sources`` sources (>= 1, <= sources)."""
    return max(1, min(sources, SOURCE_CHUNK_PIXELS // max(height * width, 1)))


def auto_image_chunk(height: int, width: int, images: int) -> int:
    """Images per FPN batch (:attr:`IBMVS.image_chunk`) for ``images`` images of ``height x width``:
    the same pixel budget as :func:`auto_source_chunk` (one image at a time from 2 Mpx on)."""
    return auto_source_chunk(height, width, images)


def use_channels_last(device: torch.device) -> bool:
    """Whether inference on ``device`` runs channels-last (NHWC): on CUDA, where cuDNN's
    convolutions were faster with it (benchmarks/README.md, H200: 553 vs 672 ms per 1984x1312
    view), and on the CPU, where oneDNN's were (2-core VM, 640x480: 33-37 vs 41-43 s per view;
    the compiled sampling reads and writes NHWC there as well)."""
    return torch.device(device).type in ("cuda", "cpu")


def default_dtype(device: torch.device) -> str:
    """The network dtype that ``--dtype auto`` means on ``device``: bfloat16 autocast on CUDA (on an
    H100 at 1984x1312: 623 vs 849 ms per view eagerly, the share of pixels under 1 % error within 0.01
    points of float32; benchmarks/README.md), float32 elsewhere (the CPU's bfloat16 is not faster)."""
    return "bfloat16" if torch.device(device).type == "cuda" else "float32"


def autocast(device: torch.device, dtype: str):
    """The context a network ``dtype`` (``'bfloat16'`` or ``'float32'``) runs in on ``device``:
    bfloat16 autocast, or nothing (float32)."""
    if dtype == "bfloat16":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def use_compile(device: torch.device) -> bool:
    """Whether ``--compile auto`` compiles the networks (:mod:`ibmvs.model.compile`): on CUDA when
    Triton is there (H100, 1984x1312, bfloat16: 415-446 vs 610-623 ms per view; benchmarks/README.md),
    not on the CPU (minutes of compilation on a small machine for no measured gain)."""
    from ibmvs.model.compile import compile_unavailable_reason

    return torch.device(device).type == "cuda" and compile_unavailable_reason(device) is None


@torch.inference_mode()
def estimate_depth(model: IBMVS, ref_image: torch.Tensor, src_images: torch.Tensor, cams: ViewCameras,
                   depth_min: torch.Tensor, depth_max: torch.Tensor, iterations: int | None = None,
                   return_history: bool = False, coarse_start: Schedule = (), fine_end: FineEnd = ()) -> DepthOutput:
    """Depth of references of any size.

    Args:
        ref_image: ``[B, 3, H, W]`` RGB in [0, 1].
        src_images: ``[B, S, 3, Hs, Ws]`` (all sources of one size; pad beforehand otherwise).
        cams: cameras at the images' own grids (unchanged by the padding done here).
        depth_min, depth_max: ``[B]``.
        coarse_start: the first iterations on downscaled images (:mod:`ibmvs.model.coarse_start`);
            ``()``, the default, is the paper's algorithm.
        fine_end: the last iterations on magnified images (:mod:`ibmvs.model.coarse_start`); ``()``: none.
    Returns:
        :class:`DepthOutput` cropped back to ``[B, 1, H, W]`` (history tensors stay padded).
    """
    H, W = ref_image.shape[-2:]
    stride = model.cfg.stride * schedule_multiple(coarse_start)
    Hp = -(-max(H, src_images.shape[-2]) // stride) * stride
    Wp = -(-max(W, src_images.shape[-1]) // stride) * stride
    ref = pad_to_multiple(ref_image, stride, (Hp, Wp))
    src = pad_to_multiple(src_images, stride, (Hp, Wp))
    if coarse_start or fine_end:
        out = coarse_start_infer(model, ref, src, cams, depth_min, depth_max, iterations, coarse_start, return_history,
                                 fine_end)
    else:
        out = model(ref, src, cams, depth_min, depth_max, iterations, return_history)
    out.depth = out.depth[..., :H, :W]
    out.inv_depth = out.inv_depth[..., :H, :W]
    out.confidence = out.confidence[..., :H, :W]
    return out


__all__ = ["SOURCE_CHUNK_PIXELS", "auto_image_chunk", "auto_source_chunk", "default_dtype", "estimate_depth",
           "pad_to_multiple", "use_channels_last", "use_compile",
           "Features", "ViewCameras"]
