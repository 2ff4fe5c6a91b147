"""Colour-mapped PNG previews of depth and confidence maps."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from ibmvs.io.atomic import atomic_open

# A perceptually ordered blue -> cyan -> yellow -> red ramp (near = blue, far = red).
_RAMP = np.array([[0.19, 0.07, 0.55], [0.13, 0.44, 0.91], [0.16, 0.75, 0.73], [0.62, 0.87, 0.27],
                  [0.99, 0.75, 0.16], [0.89, 0.27, 0.09]])


def colormap(values: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``[H, W]`` values -> ``[H, W, 3]`` uint8 colours; invalid pixels black."""
    x = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(_RAMP) - 2)
    f = (x - i)[..., None]
    rgb = _RAMP[i] * (1 - f) + _RAMP[i + 1] * f
    rgb[~valid] = 0.0
    return (rgb * 255 + 0.5).astype(np.uint8)


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as fh:
        PILImage.fromarray(rgb).save(fh, format="PNG")


def write_depth_preview(path: Path, depth: np.ndarray) -> None:
    """Depth preview scaled between the 2nd and 98th percentile of the valid depths."""
    valid = np.isfinite(depth) & (depth > 0)
    lo, hi = (np.percentile(depth[valid], [2, 98]) if valid.any() else (0.0, 1.0))
    write_png(path, colormap(depth, valid, float(lo), float(hi)))


def write_confidence_preview(path: Path, confidence: np.ndarray) -> None:
    write_png(path, colormap(confidence, np.isfinite(confidence), 0.0, 1.0))
