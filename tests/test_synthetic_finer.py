"""Finer patterns on training scenes (TrainConfig.synthetic_finer, textures.with_finer_patterns): the
draws, the patterns against scaled coordinates, and that the geometry stays (its config and CLI:
tests/test_synthetic_training_options.py)."""
from __future__ import annotations


import pytest
import torch

from ibmvs.data.synthetic import sample_training_batch, textures
from ibmvs.data.synthetic.layouts import room_layout
from ibmvs.errors import InputError


def test_with_finer_patterns_draws_share_and_factor():
    mat = room_layout(torch.Generator().manual_seed(0))[0].materials
    same = textures.with_finer_patterns(mat, torch.Generator().manual_seed(1), 0.0)
    assert torch.equal(same.freq, mat.freq)
    every = textures.with_finer_patterns(mat, torch.Generator().manual_seed(1), 1.0)
    ratio = every.freq / mat.freq
    lo, hi = textures.FINER_PATTERN_FACTOR
    assert ((ratio >= lo) & (ratio <= hi)).all() and float(ratio.std()) > 0
    half = textures.with_finer_patterns(mat, torch.Generator().manual_seed(2), 0.5)
    assert 0 < int((half.freq != mat.freq).sum()) < mat.freq.numel()
    for name in ("kind", "variant", "color0", "color1", "detail", "grain"):
        assert torch.equal(getattr(every, name), getattr(mat, name)), name


def test_finer_patterns_are_the_old_ones_at_scaled_coordinates():
    """Without a footprint, a material made k times finer shows at (x, uv) what it showed at (k x, k uv)."""
    mat = room_layout(torch.Generator().manual_seed(3))[0].materials
    fine = textures.with_finer_patterns(mat, torch.Generator().manual_seed(4), 1.0)
    M, n = mat.kind.shape[0], 400
    g = torch.Generator().manual_seed(5)
    idx = torch.arange(M).repeat_interleave(n)
    x = torch.rand(M * n, 3, generator=g, dtype=torch.float64) * 2.0
    uv = torch.rand(M * n, 2, generator=g, dtype=torch.float64) * 2.0
    k = (fine.freq / mat.freq)[idx]
    torch.testing.assert_close(textures.albedo(fine, idx, x, uv), textures.albedo(mat, idx, x * k[:, None], uv * k[:, None]),
                               rtol=0, atol=1e-9)


def test_finer_keeps_the_geometry_and_changes_the_images():
    g = lambda: torch.Generator().manual_seed(11)  # noqa: E731
    a = sample_training_batch("object", 2, 64, 48, g())
    b = sample_training_batch("object", 2, 64, 48, g(), finer=0.0)
    assert all(torch.equal(a[k], b[k]) for k in a)  # 0 draws nothing: the stream as it was
    c = sample_training_batch("object", 2, 64, 48, g(), finer=1.0)
    for k in ("ref_depth", "src_depths", "ref_K", "src_K", "rel_R", "rel_t"):
        assert torch.equal(a[k], c[k]), k
    assert (a["ref_image"] - c["ref_image"]).abs().mean() > 1e-3
    with pytest.raises(InputError, match="finer"):
        sample_training_batch("room", 1, 64, 48, g(), finer=2.0)
