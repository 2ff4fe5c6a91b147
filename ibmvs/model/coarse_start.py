"""Coarse start and fine end: the first IB-MVS iterations on downscaled images, the last ones on
magnified images, the rest at full size.

Not part of the paper. A schedule ``((2, 3),)`` runs iterations ``0 .. 2`` of the ``T`` on the
images area-averaged to half size (intrinsics scaled alike), upsamples the hypothesis bilinearly and
runs iterations ``3 .. T-1`` at full size from it; ``((4, 1), (2, 3))`` runs one at quarter size
first. The step sizes ``R / 2^(t+1)`` are those of the whole run, so the empty schedule is the
paper's algorithm. :func:`auto_coarse_start` picks a schedule by the image size (the default of
``ibmvs reconstruct`` and ``ibmvs bench``; the library's :func:`ibmvs.model.estimate_depth` keeps the
paper's algorithm unless asked). The motivation and the measurements are in benchmarks/README.md:
the shipped weights' first decisions get worse as the images grow beyond the training sizes.

A fine end ``(2, 3)`` runs the last three iterations on the images magnified twice (bicubic,
intrinsics scaled alike) from the hypothesis upsampled bilinearly, and averages the final inverse
depth over each 2x2 block back to the full-size grid. Not the paper's either: on real images the
shipped weights' late, fine decisions are better on magnified inputs (benchmarks/README.md, "A fine
end"). :func:`auto_fine_end` picks one by the image size.
"""
from __future__ import annotations

from typing import Callable, Literal, Sequence, Union

import torch
import torch.nn.functional as F

from ibmvs.errors import InputError
from ibmvs.geometry import scale_intrinsics
from ibmvs.model.network import IBMVS, DepthOutput, Features, ViewCameras

#: ``(factor, iterations)`` pairs, factors decreasing: the iterations run at ``1 / factor`` size first.
Schedule = Sequence[tuple[int, int]]
#: A schedule, or ``"auto"``: :func:`auto_coarse_start` of the image size (the default of reconstruct and bench).
CoarseStart = Union[Schedule, Literal["auto"]]
#: ``(magnification, iterations)``: the last iterations on images magnified that many times; ``()``: none.
FineEnd = Union[tuple[int, int], tuple[()]]
#: A fine end, or ``"auto"``: :func:`auto_fine_end` of the image size (the default of reconstruct and bench).
FineEndSpec = Union[FineEnd, Literal["auto"]]
#: :func:`auto_fine_end`'s fine end, where it runs one.
AUTO_FINE_END = (2, 3)
#: The magnifications a fine end may use.
FINE_END_FACTORS = (2, 3, 4)

#: :func:`auto_coarse_start`: the first decisions at a longest side of at most this many pixels ...
AUTO_FIRST_SIDE = 512
#: ... for images whose longest side is at least this (smaller ones: the paper's algorithm) ...
AUTO_MIN_SIDE = 640
#: ... and runs of at least this many iterations (the schedule takes up to four).
AUTO_MIN_ITERATIONS = 6


def auto_coarse_start(width: int, height: int, iterations: int) -> tuple[tuple[int, int], ...]:
    """The coarse start for ``width x height`` images: two iterations at the first factor (2, 4 or 8)
    that brings the longest side to at most :data:`AUTO_FIRST_SIDE`, then one at each halving down
    to half size: 640x480 -> ``2:2``, 1600x1067 and 1984x1312 -> ``4:2,2:1``, 4000x3000 -> ``8:2,4:1,2:1``.

    Chosen on validation scenes with the shipped weights, trained at 640x480 and below, whose first
    decisions get worse as the images grow (benchmarks/README.md, "Coarse start"). ``()`` (the
    paper's algorithm) below :data:`AUTO_MIN_SIDE` or :data:`AUTO_MIN_ITERATIONS`.
    """
    side = max(width, height)
    if side < AUTO_MIN_SIDE or iterations < AUTO_MIN_ITERATIONS:
        return ()
    first = next((f for f in (2, 4) if side / f <= AUTO_FIRST_SIDE), 8)
    return ((first, 2), *((f, 1) for f in (4, 2) if f < first))


def resolve_coarse_start(spec: CoarseStart, width: int, height: int, iterations: int) -> tuple[tuple[int, int], ...]:
    """``spec`` as a schedule: ``"auto"`` -> :func:`auto_coarse_start`, a schedule unchanged."""
    return auto_coarse_start(width, height, iterations) if spec == "auto" else tuple(spec)


def format_coarse_start(schedule: Schedule) -> str:
    """``((4, 2), (2, 1))`` -> ``"4:2,2:1"``; ``()`` -> ``"none"`` (the inverse of :func:`parse_coarse_start`)."""
    return ",".join(f"{f}:{n}" for f, n in schedule) or "none"


def parse_coarse_start(text: str) -> CoarseStart:
    """``"4:1,2:3"`` -> ``((4, 1), (2, 3))``; ``"none"`` or ``""`` -> ``()``, the paper's algorithm;
    ``"auto"`` -> ``"auto"``.

    Raises :class:`InputError` (one line naming ``--coarse-start``) for anything else.
    """
    word = text.strip().lower()
    if word in ("auto", "none"):
        return "auto" if word == "auto" else ()
    out = []
    for part in filter(None, text.replace(" ", "").split(",")):
        try:
            factor, n = (int(x) for x in part.split(":"))
        except ValueError:
            raise InputError(f"--coarse-start: {part!r} is not FACTOR:ITERATIONS") from None
        if factor not in (2, 4, 8) or n < 1:
            raise InputError(f"--coarse-start: {part!r}: the factor must be 2, 4 or 8 and the iterations at least 1")
        out.append((factor, n))
    factors = [f for f, _ in out]
    if factors != sorted(set(factors), reverse=True):
        raise InputError(f"--coarse-start: {text!r}: the factors must decrease")
    return tuple(out)


def check_coarse_start(schedule: Schedule, iterations: int, fine_end: FineEnd = ()) -> None:
    """Raise :class:`InputError` unless ``schedule`` and ``fine_end`` leave at least one of the
    ``iterations`` at full size."""
    if sum(n for _, n in schedule) + (fine_end[1] if fine_end else 0) >= iterations:
        which = "--coarse-start and --fine-end" if fine_end else "--coarse-start"
        raise InputError(f"{which} must leave at least one of the {iterations} iterations at full size")


def format_fine_end(fine_end: FineEnd) -> str:
    """``(2, 3)`` -> ``"2:3"``; ``()`` -> ``"none"`` (the inverse of :func:`parse_fine_end`)."""
    return f"{fine_end[0]}:{fine_end[1]}" if fine_end else "none"


def auto_fine_end(width: int, height: int, iterations: int) -> FineEnd:
    """The fine end for ``width x height`` images: :data:`AUTO_FINE_END` (the last three iterations at
    twice the size) where :func:`auto_coarse_start` runs ``2:2`` (a longest side of 640-1024 pixels,
    at least :data:`AUTO_MIN_ITERATIONS` iterations), else ``()``.

    Chosen by a rule set before the measurements (benchmarks/README.md, "A fine end"): on the 72
    validation scenes per kind at 640x480 it gains 0.8 (objects) and 0.3 (rooms) points under 1 %,
    on the Middlebury motorcycle 7.7 and on the Lund door's sparse points 1.5; other sizes were not
    measured. It costs about 2.5 times the CPU time per view and, on an H200 (``ibmvs bench
    --no-compile``), 1.35 times the time and 3.8 times the peak memory at 640x480.
    """
    return AUTO_FINE_END if auto_coarse_start(width, height, iterations) == ((2, 2),) else ()


def resolve_fine_end(spec: FineEndSpec, width: int, height: int, iterations: int) -> FineEnd:
    """``spec`` as a fine end: ``"auto"`` -> :func:`auto_fine_end`, a fine end unchanged."""
    return auto_fine_end(width, height, iterations) if spec == "auto" else tuple(spec)


def parse_fine_end(text: str) -> FineEndSpec:
    """``"2:3"`` -> ``(2, 3)``; ``"none"`` or ``""`` -> ``()``; ``"auto"`` -> ``"auto"``.

    Raises :class:`InputError` (one line naming ``--fine-end``) for anything else.
    """
    word = text.strip().lower()
    if word in ("auto", "none", ""):
        return "auto" if word == "auto" else ()
    try:
        factor, n = (int(x) for x in word.replace(" ", "").split(":"))
    except ValueError:
        raise InputError(f"--fine-end: {text!r} is not FACTOR:ITERATIONS") from None
    if factor not in FINE_END_FACTORS or n < 1:
        raise InputError(f"--fine-end: {text!r}: the factor must be 2, 3 or 4 and the iterations at least 1")
    return (factor, n)


def resize_images(images: torch.Tensor, scale: float) -> torch.Tensor:
    """``images [N, 3, H, W]`` at ``scale`` times their size: area-averaged ``1 / scale`` times for
    ``scale < 1`` (``H, W`` multiples of it), magnified bicubically and clamped to [0, 1] for ``scale > 1``."""
    if scale == 1:
        return images
    if scale < 1:
        return F.avg_pool2d(images, round(1 / scale))
    return F.interpolate(images, scale_factor=int(scale), mode="bicubic", align_corners=False).clamp(0, 1)


def pass_scales(schedule: Schedule, fine_end: FineEnd, iterations: int) -> list[tuple[float, int]]:
    """``(scale, iterations)`` of each pass, in order: ``1 / factor`` for the coarse ones, 1, then the
    fine end's magnification."""
    fine = [(float(fine_end[0]), fine_end[1])] if fine_end else []
    full = iterations - sum(n for _, n in schedule) - sum(n for _, n in fine)
    return [*((1 / f, n) for f, n in schedule), (1.0, full), *fine]


def schedule_multiple(schedule: Schedule) -> int:
    """The factor the image sides must be multiples of (times the model's stride)."""
    return max([1, *(f for f, _ in schedule)])


def coarse_start_infer(model: IBMVS, ref_images: torch.Tensor, src_images: torch.Tensor, cams: ViewCameras,
                       depth_min: torch.Tensor, depth_max: torch.Tensor, iterations: int | None,
                       schedule: Schedule, return_history: bool = False, fine_end: FineEnd = ()) -> DepthOutput:
    """Depth of ``ref_images [B, 3, H, W]`` from ``src_images [B, S, 3, H, W]`` with ``schedule`` and ``fine_end``.

    ``H, W``: multiples of the stride times :func:`schedule_multiple`. Each pass encodes its images
    (:func:`resize_images`); :func:`coarse_start_passes` takes the features from elsewhere.
    """
    B, S = src_images.shape[:2]

    def encode(scale: float) -> tuple[Features, Features]:
        images = resize_images(torch.cat([ref_images, src_images.flatten(0, 1)], 0), scale)
        feats = model.encode(images)
        return Features([x[:B] for x in feats.levels]), Features([x[B:] for x in feats.levels])

    return coarse_start_passes(model, encode, ref_images.shape[-2:], cams, depth_min, depth_max, iterations,
                               schedule, return_history, fine_end)


def coarse_start_passes(model: IBMVS, features: Callable[[float], tuple[Features, Features]], size: tuple[int, int],
                        cams: ViewCameras, depth_min: torch.Tensor, depth_max: torch.Tensor, iterations: int | None,
                        schedule: Schedule, return_history: bool = False, fine_end: FineEnd = ()) -> DepthOutput:
    """The passes of ``schedule`` and ``fine_end`` (:func:`pass_scales`) on the features
    ``features(scale)`` returns: ``(reference, sources)`` as :meth:`IBMVS.infer` takes them, of the
    images at ``scale`` times their size (:func:`resize_images`; 1: full size, ``size = (H, W)``; e.g.
    from a cache, as ``ibmvs reconstruct`` keeps one per image and scale).

    The confidence is the sum of the passes' shares (coarse ones upsampled, a fine end's averaged
    back); the history, if asked, holds the full-size iterations only. A fine end's inverse depth is
    averaged over each block of ``factor x factor`` pixels back to ``size``.
    """
    T = iterations or model.cfg.iterations
    check_coarse_start(schedule, T, fine_end)
    H, W = size
    init, confidence, start, history = None, None, 0, []
    for scale, n in pass_scales(schedule, fine_end, T):
        c, grid = cams, (round(H * scale), round(W * scale))
        if scale != 1:
            c = ViewCameras(scale_intrinsics(cams.K_ref, scale), scale_intrinsics(cams.K_src, scale), cams.R, cams.t)
        if init is not None:
            init = F.interpolate(init, size=grid, mode="bilinear", align_corners=False)
        ref_f, src_f = features(scale)
        out = model.infer(ref_f, src_f, c, depth_min, depth_max, T, return_history and scale == 1, start=start,
                          stop=start + n, init=init)
        share = out.confidence
        if scale < 1:
            share = F.interpolate(share, size=(H, W), mode="bilinear", align_corners=False)
        elif scale > 1:
            share = F.avg_pool2d(share, int(scale))
        confidence = share if confidence is None else confidence + share
        init, start, history = out.inv_depth, start + n, out.history if scale == 1 else history
    # upsampling and averaging keep each share's bounds: the confidence stays in [0, 1]
    if not fine_end:
        out.confidence = confidence
        return out
    inv_depth = F.avg_pool2d(init, fine_end[0])  # back to the full-size grid, block by block
    return DepthOutput(1.0 / inv_depth, inv_depth, confidence, history)
