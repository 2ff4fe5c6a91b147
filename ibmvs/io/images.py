"""Image files: loading as float RGB, reading sizes, and resolving model image names safely.

EXIF orientation is **not** applied: COLMAP reads the stored pixel grid as it is (its bitmap
reader does not honour the EXIF orientation tag, deliberately, so that images of one camera
share intrinsics; colmap/colmap#1406 reverted an attempt to apply it). Cameras and 2D points of
a COLMAP model therefore refer to the stored, unrotated pixels, and so do these functions.
"""
from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
from PIL import Image as PILImage

from ibmvs.errors import InputError


def _open(path: Path) -> PILImage.Image:
    if not path.exists():
        raise InputError(f"{path}: image file not found")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        return PILImage.open(path)
    except PILImage.DecompressionBombError as e:
        raise InputError(f"{path}: image too large to load safely ({e})") from None
    except Exception as e:  # Pillow raises assorted errors (OSError, SyntaxError, TypeError...) on bad files
        detail = " ".join(str(e).split())[:120]
        raise InputError(f"{path}: cannot read the image ({detail})") from None


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Load an image (JPEG, PNG, TIFF, anything Pillow reads) as RGB floats in [0, 1].

    Grey images are repeated over the three channels; alpha is dropped; palette images are
    expanded. 8-bit data is divided by 255, 16-bit data (modes ``I;16*`` and ``I``, which is how
    Pillow opens 16-bit PNG/TIFF) by 65535; float images (mode ``F``) are taken as they are.
    Every result is clipped to [0, 1]. Pillow decodes 16-bit *colour* images to 8 bits per
    channel, so their extra precision is lost. EXIF orientation is not applied (see the module
    docstring).

    Args:
        path: the image file.

    Returns:
        ``[H, W, 3]`` float32 array in [0, 1].

    Raises:
        InputError: missing, unreadable, truncated or unsupported file.
    """
    path = Path(path)
    img = _open(path)
    try:
        with img:
            img.load()
            mode = img.mode
            if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
                grey = np.asarray(img).astype(np.float32) / 65535.0
            elif mode == "F":
                grey = np.asarray(img, dtype=np.float32)
            elif mode in ("1", "L", "LA", "La"):
                grey = np.asarray(img.convert("L"), dtype=np.float32) / 255.0
            else:
                rgb = img.convert("RGB") if mode not in ("RGB",) else img
                out = np.asarray(rgb, dtype=np.float32) / 255.0
                return np.clip(out, 0.0, 1.0)
    except Exception as e:  # Pillow's decoders raise assorted errors on corrupted data
        detail = " ".join(str(e).split())[:120]
        raise InputError(f"{path}: cannot decode the image ({detail})") from None
    grey = np.clip(grey, 0.0, 1.0)
    return np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of the stored pixel grid, read from the header only (no EXIF rotation).

    Raises:
        InputError: missing or unreadable file.
    """
    path = Path(path)
    with _open(path) as img:
        return int(img.size[0]), int(img.size[1])


def resolve_image_path(image_dir: str | os.PathLike, name: str) -> Path:
    """Path of the image ``name`` (a path relative to ``image_dir``, as in a COLMAP model).

    Refuses names that could read outside the image folder: absolute paths, ``..`` components,
    and symbolic links (in any component) that resolve outside ``image_dir``.

    Args:
        image_dir: the image folder.
        name: the image name from the model, ``/``-separated.

    Returns:
        ``image_dir / name`` (not resolved).

    Raises:
        InputError: a refused name, or no such file.
    """
    image_dir = Path(image_dir)
    if not name or "\0" in name:
        raise InputError(f"image name {name!r} is empty or contains a NUL byte")
    posix = PurePosixPath(name)
    if posix.is_absolute() or PureWindowsPath(name).drive or name.startswith("\\"):
        raise InputError(f"image name {name!r} is an absolute path; names must be relative to {image_dir}")
    if ".." in posix.parts:
        raise InputError(f"image name {name!r} contains '..' and could point outside {image_dir}")
    if not image_dir.is_dir():
        raise InputError(f"{image_dir}: image folder not found")
    root = Path(os.path.realpath(image_dir))
    current = image_dir
    for part in posix.parts:
        current = current / part
        if current.is_symlink():
            target = Path(os.path.realpath(current))
            if target != root and root not in target.parents:
                raise InputError(f"image {name!r}: {current} is a symbolic link to {target}, outside {image_dir}")
    if not current.exists():
        raise InputError(f"{current}: image file not found (name {name!r} in the model)")
    if not current.is_file():
        raise InputError(f"{current}: not a file (image {name!r} in the model)")
    return image_dir / posix
