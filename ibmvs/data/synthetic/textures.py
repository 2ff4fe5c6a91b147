"""Surface appearance: materials (constant, solid noise, uv patterns, image textures) and albedo.

Every texture is a function of the surface point (3D solid noise of the world point) or of the
surface coordinates ``uv`` that the primitive defines, never of the view, so a point has the same
albedo in every image. Image textures come from scikit-image's bundled sample images when
scikit-image is installed, plus a few procedural "dead leaves" images that are always there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
import torch.nn.functional as F

from . import sampling as rs
from .noise import band_limit, fbm

CONSTANT, NOISE, PATTERN, IMAGE = 0, 1, 2, 3

#: scikit-image sample images that ship inside its wheel (no download).
SKIMAGE_TEXTURES = (
    "astronaut", "camera", "coffee", "chelsea", "brick", "grass", "gravel", "rocket",
    "moon", "coins", "hubble_deep_field", "page", "text", "retina",
)
TEXTURE_SIZE = 256
DEAD_LEAVES_COUNT = 4
_ATLAS_CACHE: dict[str, tuple[list[torch.Tensor], int]] = {}


@dataclass
class Materials:
    """Material table; primitives refer to rows by index."""

    kind: torch.Tensor  # [M] long: CONSTANT, NOISE, PATTERN, IMAGE
    variant: torch.Tensor  # [M] long: sub-type (noise/pattern style) or texture index (IMAGE)
    color0: torch.Tensor  # [M, 3] albedo at pattern value 0
    color1: torch.Tensor  # [M, 3] albedo at pattern value 1
    freq: torch.Tensor  # [M] cycles per world unit (noise) or texture repeats per unit (uv)
    angle: torch.Tensor  # [M] rotation of the uv pattern (radians)
    offset: torch.Tensor  # [M, 3] shift of the pattern
    seed: torch.Tensor  # [M] long, noise field
    detail: torch.Tensor  # [M] relative amplitude of a fine noise overlay (0 = none)
    grain: torch.Tensor  # [M] relative amplitude of a pixel-scale grain (0 = none; see with_grain)
    grain_freq: torch.Tensor  # [M] cycles per world unit of the grain

    def to(self, device, dtype=torch.float32):
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device)
        return Materials(**out)


class MaterialTable:
    """Collects materials while a scene is laid out; :meth:`build` stacks them."""

    def __init__(self, g: torch.Generator, num_textures: int):
        self.g = g
        self.num_textures = num_textures
        self.rows: list[dict] = []

    def add(self, feature: float, weights=(0.15, 0.35, 0.25, 0.25), weak: bool = False) -> int:
        """Draw a material and return its index.

        Args:
            feature: typical feature size of the texture in world units (sets its frequency).
            weights: probabilities of CONSTANT, NOISE, PATTERN, IMAGE.
            weak: force a near-constant (weakly textured) material.
        """
        g = self.g
        kind = CONSTANT if weak else rs.choice(g, weights)
        if kind == IMAGE and self.num_textures == 0:
            kind = PATTERN
        c0 = rs.random_color(g)
        if kind == IMAGE and rs.bernoulli(g, 0.5):  # natural colours of the image, slightly tinted
            c0 = rs.uniform(g, 0.0, 0.1, (3,))
            c1 = rs.uniform(g, 0.8, 1.0, (3,))
        elif rs.bernoulli(g, 0.5):  # two unrelated colours
            c1 = rs.random_color(g)
        else:  # one hue, different brightness
            c1 = (c0 * rs.uniform_f(g, 0.2, 0.7)) if rs.bernoulli(g, 0.5) else (c0 + (1 - c0) * rs.uniform_f(g, 0.3, 0.8))
        variant = {CONSTANT: 0, NOISE: rs.randint(g, 0, 2), PATTERN: rs.randint(g, 0, 2)}.get(kind)
        if kind == IMAGE:
            variant = rs.randint(g, 0, self.num_textures - 1)
        if kind == IMAGE:  # a texture tile covers a few feature lengths
            freq = 1.0 / (feature * rs.log_uniform_f(g, 4.0, 20.0))
        else:
            freq = 1.0 / (feature * rs.log_uniform_f(g, 0.5, 3.0))
        detail = rs.uniform_f(g, 0.0, 0.03) if kind == CONSTANT else (rs.uniform_f(g, 0.0, 0.3) if rs.bernoulli(g, 0.5) else 0.0)
        self.rows.append(
            dict(
                kind=kind, variant=variant, color0=c0, color1=c1, freq=freq,
                angle=rs.uniform_f(g, 0, math.pi), offset=rs.uniform(g, -50.0, 50.0, (3,)),
                seed=rs.randint(g, 0, 2**30), detail=detail,
            )
        )
        return len(self.rows) - 1

    def build(self) -> Materials:
        r = self.rows
        return Materials(
            kind=torch.tensor([m["kind"] for m in r], dtype=torch.long),
            variant=torch.tensor([m["variant"] for m in r], dtype=torch.long),
            color0=torch.stack([m["color0"] for m in r]),
            color1=torch.stack([m["color1"] for m in r]),
            freq=torch.tensor([m["freq"] for m in r], dtype=torch.float64),
            angle=torch.tensor([m["angle"] for m in r], dtype=torch.float64),
            offset=torch.stack([m["offset"] for m in r]),
            seed=torch.tensor([m["seed"] for m in r], dtype=torch.long),
            detail=torch.tensor([m["detail"] for m in r], dtype=torch.float64),
            grain=torch.zeros(len(r), dtype=torch.float64),
            grain_freq=torch.ones(len(r), dtype=torch.float64),
        )


#: pixels per cycle of the grain at the reference view's typical depth (log-uniform)
GRAIN_PERIOD_PX = (2.0, 8.0)
#: relative amplitude of the grain (uniform)
GRAIN_AMPLITUDE = (0.04, 0.2)


def with_grain(mat: Materials, g: torch.Generator, share: float, pixel_size: float) -> Materials:
    """The materials with a fine solid-noise grain on a random ``share`` of them (training only).

    Real surfaces (concrete, wood, paint) carry low-contrast texture down to the pixel scale, which
    the materials' patterns, drawn at the scene's feature sizes, rarely have. The grain is a solid
    noise of the world point, so it is the same in every view; its period is ``GRAIN_PERIOD_PX``
    pixels where a pixel covers ``pixel_size`` world units (the reference view's typical depth over
    its focal length), and the renderer's footprint fades it where a view cannot resolve it.

    Args:
        mat: the scene's materials (CPU, float64, as built).
        g: draws which materials get grain and its period and amplitude.
        share: probability per material, in [0, 1].
        pixel_size: world units per pixel at the reference view's typical depth (> 0).
    """
    M = mat.kind.shape[0]
    on = rs.uniform(g, 0.0, 1.0, (M,)) < share
    period = rs.log_uniform(g, GRAIN_PERIOD_PX[0] * pixel_size, GRAIN_PERIOD_PX[1] * pixel_size, (M,))
    amp = rs.uniform(g, *GRAIN_AMPLITUDE, (M,))
    return replace(mat, grain=torch.where(on, amp, torch.zeros_like(amp)), grain_freq=1.0 / period)


#: factor (log-uniform) by which with_finer_patterns raises a material's pattern frequency
FINER_PATTERN_FACTOR = (1.5, 4.0)


def with_finer_patterns(mat: Materials, g: torch.Generator, share: float) -> Materials:
    """The materials with the patterns of a random ``share`` of them made finer (training only).

    The chosen materials' pattern frequencies (noise, patterns, image textures and their detail
    overlay) are multiplied by a factor drawn log-uniformly in ``FINER_PATTERN_FACTOR``: the same
    surfaces and colours with smaller features, down to the pixels where the renderer's footprint
    fades them.

    Args:
        mat: the scene's materials (CPU, float64, as built).
        g: draws which materials change and by how much.
        share: probability per material, in [0, 1].
    """
    M = mat.kind.shape[0]
    on = rs.uniform(g, 0.0, 1.0, (M,)) < share
    factor = rs.log_uniform(g, *FINER_PATTERN_FACTOR, (M,))
    return replace(mat, freq=torch.where(on, mat.freq * factor, mat.freq))


# ---------------------------------------------------------------- texture images
def _skimage_textures() -> list[np.ndarray]:
    try:
        import skimage.data
    except Exception:  # scikit-image is optional: procedural textures only
        return []
    out = []
    for name in SKIMAGE_TEXTURES:
        try:
            img = getattr(skimage.data, name)()
        except Exception:  # a sample missing from this version or needing a download
            continue
        out.append(_square_rgb(np.asarray(img)))
    return out


def _square_rgb(img: np.ndarray) -> np.ndarray:
    """Centre-crop to a square, resize to ``TEXTURE_SIZE``, float RGB ``[S, S, 3]`` in [0, 1]."""
    from PIL import Image as PILImage

    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float64) / max(float(img.max()), 1e-12), 0, 1) * 255).astype(np.uint8)
    h, w = img.shape[:2]
    s = min(h, w)
    img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    pil = PILImage.fromarray(img).resize((TEXTURE_SIZE, TEXTURE_SIZE), PILImage.BICUBIC)
    return np.asarray(pil, dtype=np.float32) / 255.0


def dead_leaves(g: torch.Generator, size: int = TEXTURE_SIZE, discs: int = 500, colored: bool = True) -> torch.Tensor:
    """A "dead leaves" image (overlapping discs, power-law radii): natural-image-like statistics.

    Returns:
        ``[size, size, 3]`` float in [0, 1].
    """
    r_min, r_max = 2.0, size / 4
    u = torch.rand(discs, generator=g, dtype=torch.float64)
    radii = ((r_min ** -2 + u * (r_max ** -2 - r_min ** -2)) ** -0.5).numpy()  # density ~ r^-3
    centers = (torch.rand(discs, 2, generator=g, dtype=torch.float64) * size).numpy()
    colors = torch.rand(discs, 3, generator=g).numpy()
    if not colored:
        colors = np.repeat(colors[:, :1], 3, axis=1)
    img = np.full((size, size, 3), 0.5, dtype=np.float32)
    for (cx, cy), r, col in zip(centers, radii, colors):  # later discs cover earlier ones
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 2, size)
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 2, size)
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        inside = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
        img[y0:y1, x0:x1][inside] = col
    return torch.from_numpy(img)


def texture_atlas(device) -> tuple[list[torch.Tensor], int]:
    """All texture images stacked vertically, as a mip pyramid, cached per device.

    Returns:
        ``(levels, T)``: ``levels[l]`` is ``[1, 3, T * S / 2^l, S / 2^l]`` float32 (level 0 full size).
    """
    key = str(torch.device(device))
    if key not in _ATLAS_CACHE:
        g = torch.Generator().manual_seed(20210101)
        images = [torch.from_numpy(a) for a in _skimage_textures()]
        images += [dead_leaves(g, colored=(k % 2 == 0)) for k in range(DEAD_LEAVES_COUNT)]
        atlas = torch.cat(images, dim=0).permute(2, 0, 1)[None].contiguous()
        levels = [atlas]
        while levels[-1].shape[-1] > 1:  # tiles stay aligned: S is a power of two
            levels.append(F.avg_pool2d(levels[-1], 2))
        _ATLAS_CACHE[key] = ([lv.to(device) for lv in levels], len(images))
    return _ATLAS_CACHE[key]


def num_textures() -> int:
    """Number of texture images available (scikit-image samples + procedural)."""
    return texture_atlas("cpu")[1]


def _sample_level(atlas: torch.Tensor, count: int, index: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup in one atlas level with mirrored tiling: ``uv [n, 2]`` in tiles -> ``[n, 3]``."""
    S = atlas.shape[-1]
    m = 1.0 - ((uv % 2.0) - 1.0).abs()  # mirrored repeat, continuous across tiles
    x = m[:, 0] * (S - 1) + 0.5
    y = index.to(uv.dtype) * S + m[:, 1] * (S - 1) + 0.5
    grid = torch.stack([2 * x / S - 1, 2 * y / (count * S) - 1], dim=1)
    out = F.grid_sample(atlas.to(uv.dtype), grid[None, None], mode="bilinear", align_corners=False)
    return out[0, :, 0].T


def sample_texture(index: torch.Tensor, uv: torch.Tensor, texels_per_pixel: torch.Tensor) -> torch.Tensor:
    """Trilinear (mip-mapped) texture lookup.

    Args:
        index: ``[n]`` texture index; uv: ``[n, 2]`` in tile units; texels_per_pixel: ``[n]``
            footprint of a pixel in level-0 texels (selects the mip level).
    Returns:
        ``[n, 3]``
    """
    levels, count = texture_atlas(uv.device)
    lod = torch.log2(texels_per_pixel.clamp_min(1e-6)).clamp(0.0, len(levels) - 1.0)
    lo = lod.floor()
    frac = lod - lo
    out = torch.zeros(uv.shape[0], 3, device=uv.device, dtype=uv.dtype)
    first, last = int(lo.min()), min(int(lo.max()) + 1, len(levels) - 1)
    for level in range(first, last + 1):
        w = torch.where(lo == level, 1.0 - frac, torch.where(lo + 1 == level, frac, torch.zeros_like(frac)))
        sel = torch.nonzero(w > 0)[:, 0]
        if sel.numel():
            out[sel] += w[sel, None] * _sample_level(levels[level], count, index[sel], uv[sel])
    return out


# ---------------------------------------------------------------- albedo
def albedo(mat: Materials, idx: torch.Tensor, x: torch.Tensor, uv: torch.Tensor, footprint: torch.Tensor | None = None) -> torch.Tensor:
    """Albedo of surface points.

    Args:
        mat: material table (on the device of ``x``).
        idx: ``[n]`` material index per point.
        x: ``[n, 3]`` world points.
        uv: ``[n, 2]`` surface coordinates.
        footprint: optional ``[n]`` size of the pixel on the surface (world units): pattern
            frequencies a pixel cannot resolve fade to their mean (anti-aliasing, mip-mapping).
    Returns:
        ``[n, 3]`` in [0, 1].
    """
    kind = mat.kind[idx]
    variant = mat.variant[idx]
    freq = mat.freq[idx].to(x.dtype)
    seed = mat.seed[idx]
    fp = torch.zeros_like(freq) if footprint is None else footprint.to(x.dtype)
    fpl = fp * freq  # footprint in pattern units (cycles)
    p = torch.zeros_like(x)  # pattern value per channel
    xs = x * freq[:, None] + mat.offset[idx].to(x.dtype)

    sel = torch.nonzero(kind == NOISE)[:, 0]
    if sel.numel():
        n = fbm(xs[sel], seed[sel], footprint=fpl[sel])
        var = variant[sel]
        plain = 0.5 + 1.6 * n
        marble = 0.5 + 0.5 * band_limit(torch.ones_like(n), fpl[sel]) * torch.sin(2 * math.pi * xs[sel, 0] + 6.0 * n)
        spots = torch.sigmoid((n - 0.05) * 25.0)
        v = torch.where(var == 0, plain, torch.where(var == 1, marble, spots)).clamp(0, 1)
        p[sel] = v[:, None].expand(-1, 3)

    sel = torch.nonzero(kind == PATTERN)[:, 0]
    if sel.numel():
        a = mat.angle[idx[sel]].to(x.dtype)
        u0, v0 = uv[sel, 0] * freq[sel], uv[sel, 1] * freq[sel]
        u = torch.cos(a) * u0 - torch.sin(a) * v0
        v = torch.sin(a) * u0 + torch.cos(a) * v0
        var = variant[sel]
        stripes = 0.5 + 0.5 * torch.sin(2 * math.pi * u)
        checker = ((torch.floor(u) + torch.floor(v)) % 2).to(x.dtype)
        fu, fv = u - torch.floor(u) - 0.5, v - torch.floor(v) - 0.5
        dots = (fu * fu + fv * fv < 0.09).to(x.dtype)
        val = torch.where(var == 0, stripes, torch.where(var == 1, checker, dots))
        mean = torch.where(var == 0, 0.5, torch.where(var == 1, 0.5, 0.09 * math.pi)).to(x.dtype)
        keep = band_limit(torch.ones_like(u), fpl[sel])
        p[sel] = (mean + keep * (val - mean))[:, None].expand(-1, 3)

    sel = torch.nonzero(kind == IMAGE)[:, 0]
    if sel.numel():
        a = mat.angle[idx[sel]].to(x.dtype)
        u0, v0 = uv[sel, 0] * freq[sel], uv[sel, 1] * freq[sel]
        tuv = torch.stack([torch.cos(a) * u0 - torch.sin(a) * v0, torch.sin(a) * u0 + torch.cos(a) * v0], dim=1)
        tuv = tuv + mat.offset[idx[sel], :2].to(x.dtype)
        p[sel] = sample_texture(variant[sel].clamp(0, num_textures() - 1), tuv, fpl[sel] * TEXTURE_SIZE)

    c0 = mat.color0[idx].to(x.dtype)
    c1 = mat.color1[idx].to(x.dtype)
    out = c0 + (c1 - c0) * p
    detail = mat.detail[idx].to(x.dtype)
    sel = torch.nonzero(detail > 0)[:, 0]
    if sel.numel():
        fine = fbm(xs[sel] * 4.0 + 31.0, seed[sel] + 7, octaves=2, footprint=fpl[sel] * 4.0)
        out[sel] = out[sel] * (1.0 + 2.0 * detail[sel, None] * fine[:, None])
    grain = mat.grain[idx].to(x.dtype)
    sel = torch.nonzero(grain > 0)[:, 0]
    if sel.numel():
        gf = mat.grain_freq[idx[sel]].to(x.dtype)
        n = fbm(x[sel] * gf[:, None] + 17.0, seed[sel] + 13, octaves=3, footprint=fp[sel] * gf)
        out[sel] = out[sel] * (1.0 + 2.0 * grain[sel, None] * n[:, None])
    return out.clamp(0.0, 1.0)
