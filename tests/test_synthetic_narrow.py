"""Narrowed source baselines of training samples (TrainConfig.synthetic_narrow,
cameras.shrink_baselines): the pose arithmetic against float64 camera centres, what the option
changes in a sample and what it leaves alone (its config and CLI: tests/test_synthetic_training_options.py)."""
from __future__ import annotations


import pytest
import torch

from ibmvs.data.synthetic import sample_training_batch
from ibmvs.data.synthetic.cameras import shrink_baselines
from ibmvs.data.synthetic.generate import NARROW_BASELINE_RANGE
from ibmvs.errors import InputError


def _poses(V: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(V, 3, 3, generator=g, dtype=torch.float64))
    R = q * torch.linalg.det(q).sign()[:, None, None]  # proper rotations
    return R, torch.randn(V, 3, generator=g, dtype=torch.float64)


def _centres(R, t):  # C = -R^T t, written out per view
    return torch.stack([-(R[v].T @ t[v]) for v in range(R.shape[0])])


@pytest.mark.parametrize("factor", [0.0, 0.3, 1.0])
def test_shrink_baselines_moves_the_centres_towards_view_0(factor):
    R, t = _poses()
    c = _centres(R, t)
    t2 = shrink_baselines(R, t, factor)
    c2 = _centres(R, t2)
    torch.testing.assert_close(c2, c[:1] + factor * (c - c[:1]), rtol=0, atol=1e-12)
    torch.testing.assert_close(t2[0], t[0], rtol=0, atol=1e-12)
    base, base2 = ((x[1:] - x[:1]).norm(dim=1) for x in (c, c2))
    torch.testing.assert_close(base2, factor * base, rtol=0, atol=1e-12)


def test_narrow_shrinks_the_baselines_and_keeps_the_reference_geometry():
    a = sample_training_batch("object", 2, 64, 48, torch.Generator().manual_seed(7))
    b = sample_training_batch("object", 2, 64, 48, torch.Generator().manual_seed(7), narrow=0.0)
    assert all(torch.equal(a[k], b[k]) for k in a)  # 0 draws nothing: the stream as it was
    c = sample_training_batch("object", 2, 64, 48, torch.Generator().manual_seed(7), narrow=1.0)
    for k in ("ref_depth", "ref_K", "src_K", "rel_R"):  # the margins and the noise are drawn later: they differ
        assert torch.equal(a[k], c[k]), k
    # rel_t = -rel_R (C_src - C_ref) in the reference frame: its length is the baseline
    ratio = c["rel_t"].norm(dim=1) / a["rel_t"].norm(dim=1)
    lo, hi = NARROW_BASELINE_RANGE
    assert ((ratio > lo - 1e-4) & (ratio < hi + 1e-4)).all()
    torch.testing.assert_close(ratio, ratio[:1].expand_as(ratio), rtol=1e-4, atol=0)  # one factor per sample
    assert float(ratio[0]) < 0.999  # this seed's draw narrows it
    with pytest.raises(InputError, match="narrow"):
        sample_training_batch("room", 1, 64, 48, torch.Generator().manual_seed(7), narrow=-0.5)
