"""The decision trace (:mod:`ibmvs.eval.decisions`) on constructed histories with a known answer."""
from __future__ import annotations

import math

import pytest
import torch

from ibmvs.eval.decisions import decision_trace, pool_traces
from ibmvs.geometry import inverse_depth_range
from ibmvs.model.network import Iteration, LevelOutput


def _history(gt: torch.Tensor, d_min: float, d_max: float, T: int, flip_at: int | None = None, S: int = 2):
    """The binary search of Eq. 2 driven by oracle decisions (all sources agree); at iteration
    ``flip_at`` every decision is reversed."""
    D_min, D_max, R = inverse_depth_range(d_min, d_max)
    Hgt = 1.0 / gt
    H = torch.full_like(gt, (D_min + D_max) / 2)
    hist = []
    for t in range(T):
        B = (Hgt > H).float()
        if t == flip_at:
            B = 1 - B
        masks = B.expand(1, S, *gt.shape).clone()
        levels = [LevelOutput(masks, torch.zeros_like(masks))] * 3
        hist.append(Iteration(t, H[None, None].clone(), levels, masks))
        H = H - (R / 2 ** (t + 1)) * (2 * B - 1)
    return hist


def test_oracle_decisions_are_all_correct_and_keep_every_pixel_in_reach():
    gt = torch.linspace(1.2, 3.7, 48).view(6, 8)
    trace = decision_trace(_history(gt, 1.0, 4.0, 6), gt, 1.0, 4.0, "wnet")
    assert [r["t"] for r in trace] == list(range(6))
    for r in trace:
        assert r["fused_correct"] == 1.0 and r["source_correct"] == 1.0 and r["in_reach"] == 1.0 and r["valid"] == 48


def test_one_reversed_iteration_is_counted_and_puts_pixels_out_of_reach():
    gt = torch.linspace(1.2, 3.7, 48).view(6, 8)
    trace = decision_trace(_history(gt, 1.0, 4.0, 6, flip_at=1), gt, 1.0, 4.0, "mean", tol=0.01)
    assert trace[1]["fused_correct"] == 0.0 and trace[1]["source_correct"] == 0.0
    assert trace[1]["in_reach"] == 1.0  # still within reach before the wrong step ...
    # ... after the wrong step of |R|/4 a pixel is lost unless |H^2 - H_gt| <= |R|/4 + 1 % of H_gt
    D_min, D_max, R = inverse_depth_range(1.0, 4.0)
    h2 = _history(gt, 1.0, 4.0, 6, flip_at=1)[2].inv_depth[0, 0].double()
    inv = 1.0 / gt.double()
    expect = float(((h2 - inv).abs() <= abs(R) / 4 + 0.01 * inv).double().mean())
    assert trace[2]["in_reach"] == pytest.approx(expect) and 0.0 < expect < 1.0
    assert trace[5]["in_reach"] <= expect + 1e-6  # nothing lost comes back


def test_invalid_gt_is_ignored_and_traces_pool_by_pixel_count():
    gt = torch.linspace(1.2, 3.7, 48).view(6, 8)
    gt_holes = gt.clone()
    gt_holes[:3] = 0.0  # 24 pixels without GT
    a = decision_trace(_history(gt, 1.0, 4.0, 3), gt, 1.0, 4.0, "wnet")
    b = decision_trace(_history(gt, 1.0, 4.0, 3, flip_at=0), gt_holes, 1.0, 4.0, "wnet")
    assert b[0]["valid"] == 24 and b[0]["fused_correct"] == 0.0
    pooled = pool_traces([a, b])
    assert pooled[0]["valid"] == 72 and pooled[0]["fused_correct"] == pytest.approx(48 / 72)
    empty = decision_trace(_history(gt, 1.0, 4.0, 1), torch.zeros(6, 8), 1.0, 4.0, "wnet")
    assert math.isnan(empty[0]["fused_correct"]) and empty[0]["valid"] == 0
