"""Random draws for scene and camera sampling, from one CPU ``torch.Generator`` (float64).

Scene and camera parameters are always drawn on the CPU, so a seed gives the same scene on every
device; only per-pixel noise is drawn on the rendering device.
"""
from __future__ import annotations

import math

import torch


def uniform(g: torch.Generator, lo: float, hi: float, shape=()) -> torch.Tensor:
    """Uniform draws in ``[lo, hi)`` as a float64 tensor of ``shape``."""
    return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64)


def uniform_f(g: torch.Generator, lo: float, hi: float) -> float:
    """One uniform draw in ``[lo, hi)`` as a Python float."""
    return float(uniform(g, lo, hi))


def log_uniform_f(g: torch.Generator, lo: float, hi: float) -> float:
    """One log-uniform draw in ``[lo, hi)`` (``lo > 0``)."""
    return math.exp(uniform_f(g, math.log(lo), math.log(hi)))


def log_uniform(g: torch.Generator, lo: float, hi: float, shape=()) -> torch.Tensor:
    """Log-uniform draws in ``[lo, hi)`` (``lo > 0``) as a float64 tensor of ``shape``."""
    return torch.exp(uniform(g, math.log(lo), math.log(hi), shape))


def randint(g: torch.Generator, lo: int, hi: int) -> int:
    """One integer in ``[lo, hi]`` (both inclusive)."""
    return int(torch.randint(lo, hi + 1, (1,), generator=g))


def bernoulli(g: torch.Generator, p: float) -> bool:
    """True with probability ``p``."""
    return uniform_f(g, 0.0, 1.0) < p


def choice(g: torch.Generator, weights) -> int:
    """Index drawn with probability proportional to ``weights``."""
    w = torch.as_tensor(weights, dtype=torch.float64)
    return int(torch.multinomial(w / w.sum(), 1, generator=g))


def seed_from(g: torch.Generator) -> int:
    """A fresh 62-bit seed drawn from ``g`` (to seed a generator on another device)."""
    return int(torch.randint(0, 2**62, (1,), generator=g))


def rotation_z(angle: float) -> torch.Tensor:
    """``[3, 3]`` rotation about the world z axis (float64)."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def random_rotation(g: torch.Generator) -> torch.Tensor:
    """Uniformly distributed ``[3, 3]`` rotation (from a random unit quaternion)."""
    q = torch.randn(4, generator=g, dtype=torch.float64)
    w, x, y, z = (q / q.norm()).tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )


def random_color(g: torch.Generator, sat=(0.1, 0.9), val=(0.2, 1.0)) -> torch.Tensor:
    """``[3]`` RGB colour from a random hue and a saturation/value drawn in the given ranges."""
    h = uniform_f(g, 0.0, 1.0)
    s = uniform_f(g, *sat)
    v = uniform_f(g, *val)
    k = (torch.tensor([5.0, 3.0, 1.0], dtype=torch.float64) + h * 6.0) % 6.0
    return v - v * s * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)
