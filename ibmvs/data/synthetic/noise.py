"""Procedural solid noise: 3D gradient (Perlin-like) noise from an integer hash, and its fBm sum.

Pure tensor arithmetic (int64 hashing kept below 2^63), so it gives the same pattern on every
device and is a function of the world point only: a surface shows the same texture in every view.
"""
from __future__ import annotations

import torch

_MASK = 0xFFFFFFFF


def hash3(ix: torch.Tensor, iy: torch.Tensor, iz: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """32-bit hash of integer lattice points (int64 tensors of one shape; ``seed`` broadcasts)."""
    h = ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ seed) & _MASK
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & _MASK
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & _MASK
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
    f = x - base
    i = base.long()
    w = _fade(f)
    out = torch.zeros_like(x[:, 0])
    for cx in (0, 1):
        wx = w[:, 0] if cx else 1 - w[:, 0]
        for cy in (0, 1):
            wy = w[:, 1] if cy else 1 - w[:, 1]
            for cz in (0, 1):
                wz = w[:, 2] if cz else 1 - w[:, 2]
                h = hash3(i[:, 0] + cx, i[:, 1] + cy, i[:, 2] + cz, seed)
                g = torch.stack([(h & 1023), (h >> 10) & 1023, (h >> 20) & 1023], dim=1).to(x.dtype) / 511.5 - 1.0
                dot = (g[:, 0] * (f[:, 0] - cx) + g[:, 1] * (f[:, 1] - cy) + g[:, 2] * (f[:, 2] - cz))
                out = out + wx * wy * wz * dot
    return out * 1.6


def fbm(x: torch.Tensor, seed: torch.Tensor, octaves: int = 4, gain: float = 0.5) -> torch.Tensor:
    """Fractal sum of ``octaves`` noise octaves (frequency doubling), normalised to about ``[-1, 1]``."""
    total = torch.zeros_like(x[:, 0])
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        total = total + amp * gradient_noise(x * (2.0**o) + 17.0 * o, seed + 1013 * o)
        norm += amp
        amp *= gain
    return total / norm
