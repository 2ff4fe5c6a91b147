"""Which dataset layout a folder holds."""
from __future__ import annotations

from pathlib import Path

from ibmvs.errors import InputError


def is_blended_scene(p: Path) -> bool:
    """Whether ``p`` is one BlendedMVS scene (``cams/pair.txt`` and ``blended_images/``)."""
    return (p / "cams" / "pair.txt").is_file() and (p / "blended_images").is_dir()


def detect_layout(root) -> str:
    """``"dtu"``, ``"blendedmvs"`` or ``"colmap"`` for a dataset folder (InputError otherwise)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: dataset folder not found")
    if (root / "Rectified").is_dir() and ((root / "Cameras").is_dir() or (root / "cams").is_dir()):
        return "dtu"
    if is_blended_scene(root) or any(is_blended_scene(p) for p in root.iterdir() if p.is_dir()):
        return "blendedmvs"
    if (root / "sparse").is_dir() or any((p / "sparse").is_dir() and (p / "gt").is_dir() for p in root.iterdir() if p.is_dir()):
        return "colmap"
    raise InputError(
        f"{root}: unknown dataset layout (expected DTU Cameras/ + Rectified/, BlendedMVS <scene>/cams/pair.txt, "
        "or COLMAP sparse/ + images/ + gt/depth/)"
    )
