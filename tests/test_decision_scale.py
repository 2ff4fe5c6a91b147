"""benchmarks/decision_scale.py: its source projection and matching oracle on analytic cases."""
from __future__ import annotations

import pytest
import torch

from tests.benchmark_script import load_benchmark

F, CX, CY, H, W = 40.0, 24.0, 16.0, 32, 48


@pytest.fixture(scope="module")
def script():
    return load_benchmark("decision_scale")


def stereo_sample(ref_image: torch.Tensor, src_image: torch.Tensor, tx: float) -> dict:
    """A rectified pair: same K, no rotation, the source moved so that ``X_src = X_ref + (tx, 0, 0)``."""
    K = torch.tensor([[F, 0, CX], [0, F, CY], [0, 0, 1]], dtype=torch.float64)
    return {"ref_image": ref_image, "src_images": src_image[None], "ref_K": K, "src_K": K[None],
            "rel_R": torch.eye(3)[None], "rel_t": torch.tensor([[tx, 0.0, 0.0]], dtype=torch.float64)}


def test_source_points_are_the_rectified_disparity(script):
    inv = 0.2 + torch.rand(H, W, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    sample = stereo_sample(torch.zeros(3, H, W), torch.zeros(3, H, W), 0.3)
    points = script.source_points(sample, inv, offsets=(0.0, 1.5))  # [H, W, 2, 2]
    u = torch.arange(W, dtype=torch.float64) + 0.5
    v = torch.arange(H, dtype=torch.float64) + 0.5
    disparity = F * 0.3 * inv  # u_src = u + f tx / z
    torch.testing.assert_close(points[..., 0, 0], u[None, :] + disparity, rtol=0, atol=1e-9)
    torch.testing.assert_close(points[..., 0, 1], v[:, None].expand(H, W), rtol=0, atol=1e-9)
    # 1.5 px along the line towards increasing depth: the disparity shrinks
    torch.testing.assert_close(points[..., 1, 0], u[None, :] + disparity - 1.5, rtol=0, atol=1e-9)


@pytest.mark.parametrize("wrong_by", [0.0, 3.0])
def test_oracle_finds_the_match_of_a_shifted_texture(script, wrong_by):
    # A fronto-parallel plane at z = 2 seen with tx = 0.1: disparity f tx / z = 2 px, so the source is the
    # reference shifted right by 2 px. With the true depth the oracle finds every interior match at 0;
    # told a depth 3 px off, its search (+-6 px) finds the match 3 px away, outside the 2-px share.
    g = torch.Generator().manual_seed(2)
    ref = torch.rand(1, H, W, generator=g).expand(3, H, W)
    src = torch.roll(ref, shifts=2, dims=2)
    sample = stereo_sample(ref, src, 0.1)
    valid = torch.zeros(H, W, dtype=torch.bool)
    valid[4:-4, 10:-10] = True  # away from the wrapped columns and the borders of the 7x7 windows
    inv = torch.full((H, W), 0.5 + wrong_by / (F * 0.1), dtype=torch.float64)
    shares = script.oracle_shares(sample, inv, valid)
    if wrong_by == 0:
        assert shares == {"within_0.5px": 1.0, "within_1px": 1.0, "within_2px": 1.0}
    else:
        assert shares["within_2px"] < 0.05
