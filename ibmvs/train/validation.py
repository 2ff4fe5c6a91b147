"""Held-out validation: full depth inference on fixed synthetic scenes, depth accuracy per kind.

The scenes use the seeds ``0, 1, ...`` of :data:`ibmvs.data.datasets.VALIDATION_SEEDS`, which
the training stream never uses. Each scene is inferred with the iterative algorithm (``T``
iterations, ``S`` sources, W-Net fusion) and scored with :func:`ibmvs.eval.depth.depth_metrics`
over all valid pixels of the kind's scenes together (pixel-weighted): the share of pixels under
1 %, 2 % and 5 % relative depth error and the mean absolute relative error.
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch

from ibmvs.data.datasets import VALIDATION_SEEDS, collate, synthetic_sample
from ibmvs.eval.depth import depth_metrics
from ibmvs.model.inference import estimate_depth
from ibmvs.model.network import IBMVS, ViewCameras


@dataclass
class ValidationScene:
    kind: str
    seed: int
    sample: dict  # a sample dict (see ibmvs.data.datasets), on the validation device


def validation_scenes(kinds, per_kind: int, num_src: int, width: int, height: int, device="cpu") -> list[ValidationScene]:
    """The fixed validation scenes: seeds ``0 .. per_kind - 1`` of each kind."""
    if per_kind > len(VALIDATION_SEEDS):
        raise ValueError(f"at most {len(VALIDATION_SEEDS)} validation scenes per kind, got {per_kind}")
    return [ValidationScene(kind, seed, synthetic_sample(kind, VALIDATION_SEEDS[seed], num_src, width, height, device))
            for kind in kinds for seed in range(per_kind)]


def _summary(m: dict) -> dict:
    return {"under_1": m["under"]["1%"], "under_2": m["under"]["2%"], "under_5": m["under"]["5%"],
            "abs_rel": m["abs_rel"], "num_valid": m["num_valid"]}


@torch.no_grad()
def validate(model: IBMVS, scenes: list[ValidationScene], iterations: int, amp: bool = False) -> dict:
    """Depth accuracy of ``model`` on ``scenes``.

    Args:
        model: the network (evaluated in eval mode; its mode is restored).
        scenes: from :func:`validation_scenes`.
        iterations: ``T``.
        amp: bfloat16 autocast (CUDA only).
    Returns:
        ``{kind: {"under_1", "under_2", "under_5", "abs_rel", "num_valid"}, ..., "all": {...}}``
        (shares in [0, 1]).
    """
    was_training = model.training
    model.eval()
    preds: dict[str, list] = {}
    gts: dict[str, list] = {}
    try:
        for sc in scenes:
            b = collate([sc.sample])
            device = next(model.parameters()).device
            b = {k: v.to(device) for k, v in b.items()}
            cams = ViewCameras(b["ref_K"], b["src_K"], b["rel_R"], b["rel_t"])
            ctx = torch.autocast("cuda", dtype=torch.bfloat16) if amp and device.type == "cuda" else nullcontext()
            with ctx:
                out = estimate_depth(model, b["ref_image"], b["src_images"], cams, b["depth_min"], b["depth_max"], iterations)
            preds.setdefault(sc.kind, []).append(out.depth[0, 0].float().cpu().numpy().ravel())
            gts.setdefault(sc.kind, []).append(b["ref_depth"][0].float().cpu().numpy().ravel())
    finally:
        model.train(was_training)
    result = {}
    for kind in preds:
        p, g = np.concatenate(preds[kind])[None], np.concatenate(gts[kind])[None]
        result[kind] = _summary(depth_metrics(p, g))
    if preds:
        p = np.concatenate([x for k in preds for x in preds[k]])[None]
        g = np.concatenate([x for k in gts for x in gts[k]])[None]
        result["all"] = _summary(depth_metrics(p, g))
    return result


def validation_score(result: dict) -> float:
    """The number that ranks checkpoints: the mean over the kinds of the share under 1 % (the aims' measure)."""
    shares = [m["under_1"] for kind, m in result.items() if kind != "all"]
    return sum(shares) / len(shares) if shares else float("nan")


def format_validation(result: dict) -> str:
    """One line: ``object: <1% 81.2 <2% ... abs-rel 0.0123 | room: ...``."""
    parts = []
    for kind, m in result.items():
        if kind == "all":
            continue
        parts.append(f"{kind}: <1% {100 * m['under_1']:.1f} <2% {100 * m['under_2']:.1f} "
                     f"<5% {100 * m['under_5']:.1f} abs-rel {m['abs_rel']:.4f}")
    return " | ".join(parts)
