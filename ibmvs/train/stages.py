"""The three training stages of Sec. 4.1, one function each: a batch in, the loss out.

A batch is the collated form of the samples of :mod:`ibmvs.data.datasets`:
``ref_image [B, 3, H, W]``, ``src_images [B, S, 3, H, W]``, ``ref_K [B, 3, 3]``,
``src_K [B, S, 3, 3]``, ``rel_R [B, S, 3, 3]``, ``rel_t [B, S, 3]`` (source from reference),
``ref_depth [B, H, W]`` (0 = invalid), ``depth_min [B]``, ``depth_max [B]``; with the ``"seen"``
loss pixels also ``src_depths [B, S, H, W]`` (:attr:`TrainConfig.loss_pixels`).

Randomness of a step (``D_rand``, the chosen sources, the iteration ``t``) comes from the
``rand`` CPU generator passed in, so that a step is reproducible from its seed (see
:func:`ibmvs.train.loop.step_generator`).

:class:`TrainingStep` wraps the network as one ``nn.Module`` whose ``forward`` computes a stage's
loss: that is the module to hand to ``DistributedDataParallel``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from ibmvs import ops
from ibmvs.errors import InputError
from ibmvs.geometry import inverse_depth_range, source_visibility
from ibmvs.model.network import IBMVS, Features, ViewCameras
from ibmvs.train.config import TrainConfig
from ibmvs.train.losses import GroundTruth, LossTerms, ground_truth_pyramid, mask_pyramid, multilevel_loss

BATCH_KEYS = ("ref_image", "src_images", "ref_K", "src_K", "rel_R", "rel_t", "ref_depth", "depth_min", "depth_max")


@dataclass
class StageLoss:
    """The loss of one step: ``loss`` (scalar), per-level parts summed over iterations and masks,
    and stage-specific numbers for the log (``per_iteration`` in stage 2, ``t`` in stage 3)."""

    loss: torch.Tensor
    levels: list[torch.Tensor]
    info: dict = field(default_factory=dict)


def check_batch(batch: dict) -> tuple[int, int, int, int]:
    """Check the shapes of a collated batch; returns ``(B, S, H, W)``."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}")
    B, S, _, H, W = batch["src_images"].shape
    expected = {
        "ref_image": (B, 3, H, W), "src_images": (B, S, 3, H, W), "ref_K": (B, 3, 3), "src_K": (B, S, 3, 3),
        "rel_R": (B, S, 3, 3), "rel_t": (B, S, 3), "ref_depth": (B, H, W), "depth_min": (B,), "depth_max": (B,),
    }
    if "src_depths" in batch:
        expected["src_depths"] = (B, S, H, W)
    for k, shape in expected.items():
        if tuple(batch[k].shape) != shape:
            raise ValueError(f"batch[{k!r}] has shape {tuple(batch[k].shape)}, expected {shape}")
    return B, S, H, W


def pick_sources(batch: dict, num: int, rand: torch.Generator) -> dict:
    """The batch restricted to ``num`` of its sources, drawn at random per sample (identity when
    the batch holds exactly ``num``)."""
    B, S, _, _ = check_batch(batch)
    if num > S:
        raise ValueError(f"the batch holds {S} source views, the stage needs {num}")
    if num == S:
        return batch
    idx = torch.stack([torch.randperm(S, generator=rand)[:num] for _ in range(B)])  # [B, num]
    out = dict(batch)
    for k in ("src_images", "src_K", "rel_R", "rel_t", "src_depths"):
        if k not in batch:
            continue
        x = batch[k]
        i = idx.to(x.device).view(B, num, *([1] * (x.dim() - 2))).expand(B, num, *x.shape[2:])
        out[k] = torch.gather(x, 1, i)
    return out


def _context(model: IBMVS, batch: dict):
    """FPN features of reference and sources, and the network's per-view context."""
    B, S = batch["src_images"].shape[:2]
    feats = model.encode(torch.cat([batch["ref_image"], batch["src_images"].flatten(0, 1)], 0))
    ref = Features([x[:B] for x in feats.levels])
    src = Features([x[B:] for x in feats.levels])
    cams = ViewCameras(batch["ref_K"].float(), batch["src_K"].float(), batch["rel_R"].float(), batch["rel_t"].float())
    return model.prepare(ref, src, cams)


def seen_pixels(batch: dict, cfg: TrainConfig) -> list[torch.Tensor] | None:
    """The pixels each source's masks are trained on besides the GT validity, per level
    (:func:`~ibmvs.train.losses.mask_pyramid` of ``[B, S, H, W]``): with ``cfg.loss_pixels ==
    "seen"`` those whose GT point the source sees; None (every valid pixel) with ``"valid"``."""
    if cfg.loss_pixels == "valid":
        return None
    if "src_depths" not in batch:
        raise InputError("loss pixels 'seen': the batch has no src_depths (synthetic data with src_depths=True)")
    with torch.autocast(batch["ref_depth"].device.type, enabled=False):  # projections in the batch's dtype, not bfloat16
        seen = source_visibility(*(batch[k] for k in ("ref_depth", "src_depths", "ref_K", "src_K", "rel_R", "rel_t")))
    return mask_pyramid(seen)


def _uniform(rand: torch.Generator, shape, device) -> torch.Tensor:
    return torch.rand(shape, generator=rand, dtype=torch.float32).to(device)


def _accumulate(acc: LossTerms | None, terms: LossTerms) -> LossTerms:
    if acc is None:
        return terms
    return LossTerms(acc.total + terms.total, [a + b for a, b in zip(acc.levels, terms.levels)])


def stage1_loss(model: IBMVS, batch: dict, cfg: TrainConfig, rand: torch.Generator) -> StageLoss:
    """Stage 1: D-Net on random inverse-depth hypotheses (:func:`stage1_hypotheses`); loss on the
    masks of all ``S`` sources at the three levels. W-Net outputs do not enter the loss.
    """
    batch = pick_sources(batch, cfg.num_sources, rand)
    gt = ground_truth_pyramid(batch["ref_depth"])
    ctx = _context(model, batch)
    hyp = stage1_hypotheses(batch, gt, cfg, rand)
    levels = model.decide(ctx, hyp, weights=False)  # (the W-Nets are frozen and unused here)
    terms = multilevel_loss([lv.masks for lv in levels], hyp, gt, cfg.level_weights, cfg.prob_eps, seen_pixels(batch, cfg))
    return StageLoss(terms.total, terms.levels)


def stage1_hypotheses(batch: dict, gt: GroundTruth, cfg: TrainConfig, rand: torch.Generator) -> torch.Tensor:
    """The ``[B, 1, H, W]`` hypotheses of a stage-1 step, by ``cfg.stage1_hypothesis``.

    ``"constant"``: ``D_rand ~ U[D_max, D_min]`` per sample, constant over the image (paper, after
    Bi3D); ``"pixel"``: a draw per pixel; ``"near_gt"``: at valid pixels
    ``H_gt + u |R| / 2^k`` clamped to the range, ``k ~ U{1, ..., T-1}`` per sample and ``u`` a
    smooth field in ``[-1, 1]`` (bilinear over a grid of cells of at most 16 pixels), which is where the
    hypotheses of iteration ``k`` lie when the earlier decisions were right; ``"mixed"``: per
    sample one of ``"constant"`` and ``"near_gt"``. Invalid pixels keep the uniform draw.
    Draws are made for the whole (global) batch and then sliced to this rank's samples, so that
    DDP steps equal one-process steps.
    """
    B, _, H, W = check_batch(batch)
    mode = cfg.stage1_hypothesis
    D_min, D_max, R = inverse_depth_range(batch["depth_min"].float(), batch["depth_max"].float())
    offset, total = int(batch.get("sample_offset", 0)), int(batch.get("global_batch", B))
    mine = slice(offset, offset + B)
    device = D_min.device
    u = _uniform(rand, (total, 1, H, W) if mode == "pixel" else (total, 1, 1, 1), device)[mine]
    hyp = (D_max.view(-1, 1, 1, 1) + u * (D_min - D_max).view(-1, 1, 1, 1)).expand(B, 1, H, W)
    if mode in ("near_gt", "mixed"):
        k = torch.randint(1, max(cfg.iterations, 2), (total,), generator=rand)[mine].to(device)
        smooth = _uniform(rand, (total, 1, H // 16 + 2, W // 16 + 2), device)[mine] * 2 - 1
        smooth = F.interpolate(smooth, size=(H, W), mode="bilinear", align_corners=True)
        reach = (R.abs() / 2.0 ** k).view(-1, 1, 1, 1)  # |R| / 2^k
        near = torch.clamp(gt.inv_depth[-1] + smooth * reach, D_max.view(-1, 1, 1, 1), D_min.view(-1, 1, 1, 1))
        use = gt.valid[-1]
        if mode == "mixed":
            use = use & (_uniform(rand, (total,), device)[mine] < 0.5).view(-1, 1, 1, 1)
        hyp = torch.where(use, near, hyp)
    return hyp.contiguous()


def stage2_loss(model: IBMVS, batch: dict, cfg: TrainConfig, rand: torch.Generator) -> StageLoss:
    """Stage 2: the iterative algorithm with one random source, loss summed over ``T`` iterations.

    ``H^0 = (D_max + D_min) / 2``; at each ``t``: masks ``B^t`` for ``H^t``, loss ``L^t``, and
    ``H^{t+1} = H^t - R / 2^(t+1) (2 B^t - 1)`` (Eq. 2, one source, no fusion). ``H^{t+1}`` is
    detached: no back-propagation across iterations (the shared features still receive the
    gradients of every ``L^t``).
    """
    batch = pick_sources(batch, 1, rand)
    B, S, H, W = check_batch(batch)
    gt = ground_truth_pyramid(batch["ref_depth"])
    ctx = _context(model, batch)
    D_min, D_max, R = inverse_depth_range(batch["depth_min"].float(), batch["depth_max"].float())
    hyp = ((D_max + D_min) / 2).view(-1, 1, 1, 1).expand(B, 1, H, W).contiguous()  # H^0
    seen = seen_pixels(batch, cfg)
    acc, per_iteration = None, []
    for t in range(cfg.iterations):
        levels = model.decide(ctx, hyp, weights=False)  # B^t at all levels (no W-Net: unused, frozen)
        terms = multilevel_loss([lv.masks for lv in levels], hyp, gt, cfg.level_weights, cfg.prob_eps, seen)  # L^t
        acc = _accumulate(acc, terms)
        per_iteration.append(terms.total.detach())
        step = R / 2 ** (t + 1)  # ΔR^t (negative)
        full = levels[-1]
        # Eq. 2 with the single source: H^{t+1} = H^t - ΔR^t (2 B^t - 1)
        hyp, _ = ops.hypothesis_update(hyp, full.masks.detach(), None, step, "mean", per_source=False)
        hyp = hyp.detach()
    return StageLoss(acc.total, acc.levels, {"per_iteration": per_iteration})


def stage3_loss(model: IBMVS, batch: dict, cfg: TrainConfig, rand: torch.Generator) -> StageLoss:
    """Stage 3: W-Net jointly with D-Net, ``S`` random sources, one random iteration ``t``.

    ``t ~ U{0, ..., T-1}``; iterations ``0..t-1`` run without gradients exactly as in inference
    (Eq. 2 per source, Eq. 3 fusion with the W-Net weights); at ``t`` the loss is the sum of the
    losses of the ``S`` individual masks ``B_s^t`` and of the fused mask
    ``B^t = sum_s W_s B_s / sum_s W_s`` at every level.
    """
    batch = pick_sources(batch, cfg.num_sources, rand)
    B, S, H, W = check_batch(batch)
    gt = ground_truth_pyramid(batch["ref_depth"])
    ctx = _context(model, batch)
    D_min, D_max, R = inverse_depth_range(batch["depth_min"].float(), batch["depth_max"].float())
    hyp = ((D_max + D_min) / 2).view(-1, 1, 1, 1).expand(B, 1, H, W).contiguous()  # H^0
    t_loss = int(torch.randint(cfg.iterations, (1,), generator=rand))
    with torch.no_grad():
        for t in range(t_loss):
            full = model.decide(ctx, hyp)[-1]
            # Eq. 2 and 3: H_s^{t+1} = H^t - ΔR^t (2 B_s^t - 1);  H^{t+1} = Σ_s W_s H_s / Σ_s W_s
            hyp, _ = ops.hypothesis_update(hyp, full.masks, full.weights_logit, R / 2 ** (t + 1), cfg.fusion,
                                           per_source=False)
    hyp = hyp.detach()
    levels = model.decide(ctx, hyp)
    masks = [torch.cat([lv.masks, ops.fuse_masks(lv.masks, lv.weights_logit, cfg.fusion)], 1) for lv in levels]
    seen = seen_pixels(batch, cfg)
    if seen is not None:  # the fused mask: every valid pixel
        seen = [torch.cat([v, torch.ones_like(v[:, :1])], 1) for v in seen]
    terms = multilevel_loss(masks, hyp, gt, cfg.level_weights, cfg.prob_eps, seen)
    return StageLoss(terms.total, terms.levels, {"t": t_loss})


STAGE_LOSSES = {1: stage1_loss, 2: stage2_loss, 3: stage3_loss}


def trainable_parameters(model: IBMVS, stage: int, wnet_only: bool = False) -> list[nn.Parameter]:
    """Set ``requires_grad`` for ``stage`` (W-Net frozen in stages 1 and 2; with ``wnet_only``
    everything but the W-Net frozen) and return the parameters to optimise."""
    for p in model.parameters():
        p.requires_grad_(not wnet_only)
    for p in model.wnets.parameters():
        p.requires_grad_(stage == 3)
    return [p for p in model.parameters() if p.requires_grad]


class TrainingStep(nn.Module):
    """The network and one stage's loss as a module: ``forward(batch, rand) -> StageLoss``.

    Wrap this module (not the bare network) in ``DistributedDataParallel``: its ``forward`` runs
    every parameterised computation of the step.
    """

    def __init__(self, model: IBMVS, cfg: TrainConfig):
        super().__init__()
        self.model = model
        self.cfg = cfg
        self.loss_fn = STAGE_LOSSES[cfg.stage]

    def forward(self, batch: dict, rand: torch.Generator) -> StageLoss:
        return self.loss_fn(self.model, batch, self.cfg, rand)


__all__ = [
    "StageLoss", "stage1_loss", "stage2_loss", "stage3_loss", "STAGE_LOSSES", "TrainingStep",
    "trainable_parameters", "pick_sources", "check_batch", "GroundTruth",
]
