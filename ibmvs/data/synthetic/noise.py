"""Procedural solid noise: 3D gradient (Perlin-like) noise from an integer hash, and its fBm sum.

Pure tensor arithmetic (int64 hashing kept below 2^63), so it gives the same pattern on every
device and is a function of the world point only: a surface shows the same texture in every view.
"""
from __future__ import annotations

import torch

_MASK = 0xFFFFFFFF
_PRIMES = (73856093, 19349663, 83492791)
_MIX = 0x45D9F3B
_CORNERS = tuple((cx, cy, cz) for cx in (0, 1) for cy in (0, 1) for cz in (0, 1))
#: the 12 edge directions of a cube (Perlin's improved-noise gradients), padded to 16
_GRADIENTS = (
    (1, 1, 0), (-1, 1, 0), (1, -1, 0), (-1, -1, 0), (1, 0, 1), (-1, 0, 1), (1, 0, -1), (-1, 0, -1),
    (0, 1, 1), (0, -1, 1), (0, 1, -1), (0, -1, -1), (1, 1, 0), (-1, 1, 0), (0, -1, 1), (0, -1, -1),
)


def _mix(h: torch.Tensor) -> torch.Tensor:
    """Scramble 32-bit values (products stay below 2^59, so int64 never overflows)."""
    h = ((h ^ (h >> 16)) * _MIX) & _MASK
    h = ((h ^ (h >> 16)) * _MIX) & _MASK
    return h ^ (h >> 16)


def _fade(t: torch.Tensor) -> torch.Tensor:
    return t * t * t * (t * (t * 6 - 15) + 10)


def gradient_noise(x: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """Gradient noise at points ``x [N, 3]`` (lattice spacing 1), roughly in ``[-1, 1]``.

    Args:
        x: ``[N, 3]`` points.
        seed: ``[N]`` or scalar int64, selects an independent noise field.
    Returns:
        ``[N]``
    """
    base = torch.floor(x)
    f = x - base  # [N, 3]
    i = base.long()
    corners = torch.tensor(_CORNERS, device=x.device)  # [8, 3]
    ic = i[:, None, :] + corners  # [N, 8, 3], all 8 lattice corners at once
    seed = torch.as_tensor(seed, device=x.device).reshape(-1, 1)
    h = _mix(((ic[..., 0] * _PRIMES[0]) ^ (ic[..., 1] * _PRIMES[1]) ^ (ic[..., 2] * _PRIMES[2]) ^ seed) & _MASK)
    grad = torch.tensor(_GRADIENTS, dtype=x.dtype, device=x.device)[h & 15]  # [N, 8, 3]
    offset = f[:, None, :] - corners.to(x.dtype)
    w = _fade(f)[:, None, :]
    weight = torch.where(corners.bool(), w, 1 - w).prod(dim=-1)  # [N, 8] trilinear (quintic fade)
    return (weight * (offset * grad).sum(-1)).sum(-1)


def band_limit(freq: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
    """Weight of a pattern component of ``freq`` cycles per unit seen with a pixel ``footprint``
    (units per pixel): 1 at 4+ pixels per cycle, fading to 0 at 2 pixels per cycle (Nyquist)."""
    return (2.0 - 4.0 * freq * footprint).clamp(0.0, 1.0)


def fbm(x: torch.Tensor, seed: torch.Tensor, octaves: int = 4, gain: float = 0.5,
        footprint: torch.Tensor | None = None) -> torch.Tensor:
    """Fractal sum of ``octaves`` noise octaves (frequency doubling), normalised to about ``[-1, 1]``.

    Args:
        x: ``[N, 3]`` points in noise lattice units; seed: ``[N]`` or scalar.
        footprint: optional ``[N]`` pixel footprint in lattice units: octaves too fine for the
            pixel fade out to their mean (anti-aliasing), as a camera's pixel would average them.
    Returns:
        ``[N]``
    """
    total = torch.zeros_like(x[:, 0])
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        weight = amp if footprint is None else amp * band_limit(torch.full_like(total, 2.0**o), footprint)
        total = total + weight * gradient_noise(x * (2.0**o) + 17.0 * o, seed + 1013 * o)
        norm += amp
        amp *= gain
    return total / norm
