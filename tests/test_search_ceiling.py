"""benchmarks/search_ceiling.py: the perfect-decision binary search against its closed form."""
from __future__ import annotations

import torch

from tests.benchmark_script import load_benchmark


def test_oracle_lands_on_the_centre_of_the_gt_bin():
    """With every decision right, H^T is the centre of the one of 2^T equal inverse-depth bins of
    [1/d_max, 1/d_min] that holds the GT, so it is within |range| / 2^(T+1) of the GT."""
    oracle_depth = load_benchmark("search_ceiling").oracle_depth
    d_min, d_max, T = 0.7, 9.0, 8
    g = torch.Generator().manual_seed(3)
    inv = 1 / d_max + (1 / d_min - 1 / d_max) * torch.rand(64, 48, generator=g, dtype=torch.float64)
    gt = 1 / inv
    gt[0, :5] = 0.0  # invalid pixels are allowed
    pred_inv = 1 / oracle_depth(gt, d_min, d_max, T)
    width = (1 / d_min - 1 / d_max) / 2**T
    centre = 1 / d_max + (torch.floor((inv - 1 / d_max) / width) + 0.5) * width
    valid = gt > 0
    assert torch.allclose(pred_inv[valid], centre[valid], rtol=0, atol=1e-12)
    assert (pred_inv[valid] - inv[valid]).abs().max() <= width / 2 + 1e-12
    # one iteration fewer doubles the worst error (the bound is tight on random GT)
    coarse = (1 / oracle_depth(gt, d_min, d_max, T - 1) - inv)[valid].abs().max()
    assert width / 2 < coarse <= width + 1e-12
