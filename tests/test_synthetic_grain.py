"""The pixel-scale grain of training scenes (TrainConfig.synthetic_grain, textures.with_grain): its
draws, its anti-aliasing against the analytic band limit, that it leaves the geometry and the
default stream alone (its config and CLI: tests/test_synthetic_training_options.py)."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from ibmvs.data.synthetic import sample_training_batch
from ibmvs.data.synthetic import textures
from ibmvs.data.synthetic.layouts import room_layout
from ibmvs.errors import InputError


def _materials(seed: int = 0) -> textures.Materials:
    scene, _ = room_layout(torch.Generator().manual_seed(seed))
    return scene.materials


def test_with_grain_draws_share_amplitude_and_period_in_pixels():
    mat = _materials()
    M, px = mat.kind.shape[0], 0.004
    none = textures.with_grain(mat, torch.Generator().manual_seed(1), 0.0, px)
    assert torch.equal(none.grain, torch.zeros(M, dtype=torch.float64))
    every = textures.with_grain(mat, torch.Generator().manual_seed(1), 1.0, px)
    lo, hi = textures.GRAIN_AMPLITUDE
    assert ((every.grain >= lo) & (every.grain <= hi)).all()
    period_px = 1.0 / every.grain_freq / px
    assert ((period_px >= textures.GRAIN_PERIOD_PX[0] - 1e-9) & (period_px <= textures.GRAIN_PERIOD_PX[1] + 1e-9)).all()
    half = textures.with_grain(mat, torch.Generator().manual_seed(2), 0.5, px)
    assert 0 < int((half.grain > 0).sum()) < M
    for name in ("kind", "variant", "color0", "freq", "detail"):  # the rest of the table is untouched
        assert torch.equal(getattr(every, name), getattr(mat, name)), name
    assert torch.equal(mat.grain, torch.zeros(M, dtype=torch.float64))  # the input is not modified


def test_grain_is_band_limited_by_the_pixel_footprint():
    """Sharp (footprint 0): the grain modulates the albedo by about its amplitude. A footprint of one
    grain period or more (every octave at <= 1 pixel per cycle, band_limit = 0): no grain at all."""
    mat = textures.with_grain(_materials(), torch.Generator().manual_seed(3), 1.0, 0.01)
    mat = replace(mat, grain=torch.full_like(mat.grain, 0.2), grain_freq=torch.full_like(mat.grain_freq, 50.0))
    plain = replace(mat, grain=torch.zeros_like(mat.grain))
    n = 4000
    g = torch.Generator().manual_seed(4)
    x = torch.rand(n, 3, generator=g, dtype=torch.float64)
    uv = torch.rand(n, 2, generator=g, dtype=torch.float64)
    idx = torch.zeros(n, dtype=torch.long)  # the first material: the room's floor or a wall
    base = textures.albedo(plain, idx, x, uv, torch.zeros(n, dtype=torch.float64))
    inside = ((base > 0.05) & (base < 0.7)).all(1)  # away from the clamp at 0 and 1
    sharp = textures.albedo(mat, idx, x, uv, torch.zeros(n, dtype=torch.float64))
    rel = (sharp / base - 1.0)[inside]
    assert inside.sum() > 500
    assert 0.02 < float(rel.std()) < 0.4
    blurred = textures.albedo(mat, idx, x, uv, torch.full((n,), 1.0 / 50.0, dtype=torch.float64))
    base_blurred = textures.albedo(plain, idx, x, uv, torch.full((n,), 1.0 / 50.0, dtype=torch.float64))
    torch.testing.assert_close(blurred, base_blurred, rtol=0, atol=1e-12)


def test_grain_changes_appearance_not_geometry_and_zero_is_the_old_stream():
    a = sample_training_batch("room", 2, 64, 48, torch.Generator().manual_seed(7))
    b = sample_training_batch("room", 2, 64, 48, torch.Generator().manual_seed(7), grain=0.0)
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = sample_training_batch("room", 2, 64, 48, torch.Generator().manual_seed(7), grain=1.0)
    for k in ("ref_depth", "src_depths", "ref_K", "src_K", "rel_R", "rel_t"):
        assert torch.equal(a[k], c[k]), k
    assert (a["ref_image"] - c["ref_image"]).abs().mean() > 1e-3
    with pytest.raises(InputError, match="grain"):
        sample_training_batch("room", 1, 64, 48, torch.Generator().manual_seed(7), grain=1.5)
