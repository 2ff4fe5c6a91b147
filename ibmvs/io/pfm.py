"""PFM images (Portable Float Map): ground-truth depth of DTU / BlendedMVS, MVSNet outputs.

Layout: three ASCII lines, ``Pf`` (grey) or ``PF`` (RGB); ``W H``; a scale whose sign gives the
byte order (negative = little-endian); then float32 rows from the **bottom** row to the top.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ibmvs.errors import FormatError, InputError
from ibmvs.io.files import read_bytes
from ibmvs.io.atomic import atomic_open

_MAX_HEADER = 256  # bytes; a real header is about 20


def _header_line(data: bytes, pos: int, path: Path, what: str) -> tuple[str, int]:
    end = data.find(b"\n", pos, pos + _MAX_HEADER)
    if end < 0:
        raise FormatError(path, f"not a PFM file: no end of line after the {what}")
    try:
        return data[pos:end].decode("ascii").strip(), end + 1
    except UnicodeDecodeError:
        raise FormatError(path, f"not a PFM file: the {what} is not ASCII") from None


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file (either byte order), top row first.

    Args:
        path: the ``.pfm`` file.

    Returns:
        ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``) float32 array, row 0 = top of the image.

    Raises:
        InputError: the file cannot be read. FormatError: it is not a valid PFM file.
    """
    path = Path(path)
    data = read_bytes(path)
    kind, pos = _header_line(data, 0, path, "identifier")
    if kind not in ("PF", "Pf"):
        raise FormatError(path, f"not a PFM file: identifier {kind[:10]!r}, expected 'PF' or 'Pf'")
    channels = 3 if kind == "PF" else 1
    size, pos = _header_line(data, pos, path, "size line")
    parts = size.split()
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise FormatError(path, f"bad PFM size line {size[:40]!r}, expected 'W H'")
    width, height = int(parts[0]), int(parts[1])
    scale_text, pos = _header_line(data, pos, path, "scale line")
    try:
        scale = float(scale_text)
    except ValueError:
        raise FormatError(path, f"bad PFM scale {scale_text[:40]!r}") from None
    if scale == 0 or not np.isfinite(scale):
        raise FormatError(path, f"bad PFM scale {scale_text!r} (must be a non-zero number)")
    dtype = "<f4" if scale < 0 else ">f4"
    count = width * height * channels
    if len(data) - pos != 4 * count:
        raise FormatError(
            path, f"PFM data holds {len(data) - pos} bytes, expected {4 * count} for {width}x{height}x{channels}"
        )
    array = np.frombuffer(data, dtype, count, pos).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(array.reshape(shape)[::-1])


def write_pfm(path: str | os.PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a PFM file atomically, with the size line exactly ``"W H\\n"`` and scale ``-1``/``1``.

    Args:
        path: the output file.
        array: ``[H, W]``, ``[H, W, 1]`` (written as ``Pf``) or ``[H, W, 3]`` (``PF``), row 0 = top;
            converted to float32.
        little_endian: byte order of the data (scale ``-1.0`` when little-endian, ``1.0`` else).
    """
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise ValueError(f"write_pfm expects [H, W], [H, W, 1] or [H, W, 3], got shape {array.shape}")
    height, width = array.shape[:2]
    kind = "PF" if array.ndim == 3 else "Pf"
    scale = "-1.0" if little_endian else "1.0"
    header = f"{kind}\n{width} {height}\n{scale}\n".encode("ascii")
    body = np.ascontiguousarray(array[::-1], dtype="<f4" if little_endian else ">f4").tobytes()
    with atomic_open(path, "wb") as f:
        f.write(header)
        f.write(body)
