"""Where the binary search of a depth estimate goes wrong: the decisions of each iteration vs GT.

IB-MVS moves the hypothesis by ``+-|dR^t| = |R| / 2^(t+1)`` per iteration (Eq. 2-3; ``R`` is half
the inverse-depth range), so after iteration ``t`` only ``|R| / 2^t`` of correction is left. A
pixel whose hypothesis is farther than that from its GT inverse depth can no longer reach it,
whatever later decisions are. :func:`decision_trace` reports, per iteration and over the valid
GT pixels, how often the fused decision ``B^t`` points the right way (towards the GT) and how
many pixels are still within reach; it shows whether the coarse or the fine decisions lose a
network its accuracy.
"""
from __future__ import annotations

import torch

from ibmvs import ops
from ibmvs.geometry import inverse_depth_range
from ibmvs.model.network import Iteration


def decision_trace(history: list[Iteration], gt_depth: torch.Tensor, depth_min: float, depth_max: float,
                   fusion: str, tol: float = 0.01) -> list[dict]:
    """Per iteration ``t``: ``{t, fused_correct, source_correct, in_reach, valid}``.

    Args:
        history: the iterations of one reference view (``return_history=True``; batch 1; the
            maps may be padded beyond the GT's size, the top-left part is used).
        gt_depth: ``[H, W]`` GT depth (0 or non-finite = no GT).
        depth_min, depth_max: the view's search range.
        fusion: ``"wnet"`` or ``"mean"``, as the model fuses.
        tol: relative inverse-depth error of ``in_reach`` (about the relative depth error).
    Returns:
        ``fused_correct``: share of the valid pixels where ``B^t > 0.5`` exactly when the GT is
        nearer than ``H^t`` (a decision to move towards it); ``source_correct``: the same for the
        individual ``B_s^t``, averaged over the sources; ``in_reach``: share with
        ``|H^t - H_gt| <= |R| / 2^t + tol * H_gt`` (``|R| / 2^t``: the correction still possible
        from iteration ``t`` on); ``valid``: the number of GT pixels.
    """
    gt = gt_depth.float()
    H, W = gt.shape
    valid = torch.isfinite(gt) & (gt > 0)
    n = int(valid.sum())
    inv_gt = 1.0 / gt[valid]
    _, _, R = inverse_depth_range(float(depth_min), float(depth_max))
    rows = []
    for it in history:
        h = it.inv_depth[0, 0, :H, :W].float()[valid]
        full = it.levels[-1]
        towards_nearer = inv_gt > h  # the GT is nearer: the update should raise H (B = 1)
        fused = ops.fuse_masks(full.masks.float(), full.weights_logit, fusion)[0, 0, :H, :W][valid] > 0.5
        per_src = full.masks[0, :, :H, :W].float()[:, valid] > 0.5  # [S, n]
        rows.append({
            "t": it.t,
            "fused_correct": float((fused == towards_nearer).float().mean()) if n else float("nan"),
            "source_correct": float((per_src == towards_nearer[None]).float().mean()) if n else float("nan"),
            "in_reach": float(((h - inv_gt).abs() <= abs(R) / 2 ** it.t + tol * inv_gt).float().mean()) if n
            else float("nan"),
            "valid": n,
        })
    return rows


def pool_traces(traces: list[list[dict]]) -> list[dict]:
    """Pixel-weighted mean of several views' :func:`decision_trace` (same iterations)."""
    out = []
    for rows in zip(*traces):
        n = sum(r["valid"] for r in rows)
        row = {"t": rows[0]["t"], "valid": n}
        for key in ("fused_correct", "source_correct", "in_reach"):
            row[key] = sum(r[key] * r["valid"] for r in rows if r["valid"]) / n if n else float("nan")
        out.append(row)
    return out
