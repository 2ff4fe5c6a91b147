"""Coarse start: the first IB-MVS iterations on downscaled images, the rest at full size.

Not part of the paper. A schedule ``((2, 3),)`` runs iterations ``0 .. 2`` of the ``T`` on the
images area-averaged to half size (intrinsics scaled alike), upsamples the hypothesis bilinearly and
runs iterations ``3 .. T-1`` at full size from it; ``((4, 1), (2, 3))`` runs one at quarter size
first. The step sizes ``R / 2^(t+1)`` are those of the whole run, so the empty schedule is the
paper's algorithm. :func:`auto_coarse_start` picks a schedule by the image size (the default of
``ibmvs reconstruct`` and ``ibmvs bench``; the library's :func:`ibmvs.model.estimate_depth` keeps the
paper's algorithm unless asked). The motivation and the measurements are in benchmarks/README.md:
the shipped weights' first decisions get worse as the images grow beyond the training sizes.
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


def check_coarse_start(schedule: Schedule, iterations: int) -> None:
    """Raise :class:`InputError` unless ``schedule`` leaves at least one of the ``iterations`` at full size."""
    if sum(n for _, n in schedule) >= iterations:
        raise InputError(f"--coarse-start must leave at least one of the {iterations} iterations at full size")


def schedule_multiple(schedule: Schedule) -> int:
    """The factor the image sides must be multiples of (times the model's stride)."""
    return max([1, *(f for f, _ in schedule)])


def coarse_start_infer(model: IBMVS, ref_images: torch.Tensor, src_images: torch.Tensor, cams: ViewCameras,
                       depth_min: torch.Tensor, depth_max: torch.Tensor, iterations: int | None,
                       schedule: Schedule, return_history: bool = False) -> DepthOutput:
    """Depth of ``ref_images [B, 3, H, W]`` from ``src_images [B, S, 3, H, W]`` with ``schedule``.

    ``H, W``: multiples of the stride times :func:`schedule_multiple`. Each pass encodes its images
    (area-averaged ``factor`` times); :func:`coarse_start_passes` takes the features from elsewhere.
    """
    B, S = src_images.shape[:2]

    def encode(factor: int) -> tuple[Features, Features]:
        ref, src = ref_images, src_images.flatten(0, 1)
        if factor > 1:
            ref, src = F.avg_pool2d(ref, factor), F.avg_pool2d(src, factor)
        feats = model.encode(torch.cat([ref, src], 0))
        return Features([x[:B] for x in feats.levels]), Features([x[B:] for x in feats.levels])

    return coarse_start_passes(model, encode, ref_images.shape[-2:], cams, depth_min, depth_max, iterations,
                               schedule, return_history)


def coarse_start_passes(model: IBMVS, features: Callable[[int], tuple[Features, Features]], size: tuple[int, int],
                        cams: ViewCameras, depth_min: torch.Tensor, depth_max: torch.Tensor, iterations: int | None,
                        schedule: Schedule, return_history: bool = False) -> DepthOutput:
    """The passes of ``schedule`` on the features ``features(factor)`` returns: ``(reference, sources)``
    as :meth:`IBMVS.infer` takes them, of the images area-averaged ``factor`` times (1: full size,
    ``size = (H, W)``; e.g. from a cache, as ``ibmvs reconstruct`` keeps one per image and factor).

    The confidence is the sum of the passes' shares (coarse ones upsampled); the history, if asked,
    holds the full-size iterations only.
    """
    T = iterations or model.cfg.iterations
    check_coarse_start(schedule, T)
    H, W = size
    init, confidence, start = None, None, 0
    for factor, n in [*schedule, (1, T - sum(n for _, n in schedule))]:
        c = cams
        if factor > 1:
            c = ViewCameras(scale_intrinsics(cams.K_ref, 1 / factor), scale_intrinsics(cams.K_src, 1 / factor),
                            cams.R, cams.t)
        if init is not None:
            init = F.interpolate(init, size=(H // factor, W // factor), mode="bilinear", align_corners=False)
        ref_f, src_f = features(factor)
        out = model.infer(ref_f, src_f, c, depth_min, depth_max, T, return_history and factor == 1, start=start,
                          stop=start + n, init=init)
        share = out.confidence if factor == 1 else F.interpolate(out.confidence, size=(H, W), mode="bilinear",
                                                                 align_corners=False)
        confidence = share if confidence is None else confidence + share
        init, start = out.inv_depth, start + n
    out.confidence = confidence  # bilinear upsampling keeps each share's bounds: the sum stays in [0, 1]
    return out
