"""COLMAP dense maps (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

Layout: ASCII header ``W&H&C&``, then ``W*H*C`` little-endian float32 values, one plane per
channel: element (row, col, ch) is at index ``ch*W*H + row*W + col`` (numpy ``reshape(C, H, W)``).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ibmvs.errors import FormatError, InputError
from ibmvs.io.files import read_bytes
from ibmvs.io.atomic import atomic_open

_HEADER = re.compile(rb"(\d{1,12})&(\d{1,12})&(\d{1,12})&")


def read_dense_map(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP depth / normal / consistency map.

    Args:
        path: the ``.bin`` file.

    Returns:
        ``[H, W]`` float32 for one channel (depth maps), else ``[H, W, C]`` (normal maps: C = 3).

    Raises:
        InputError: the file cannot be read. FormatError: bad header or wrong data size.
    """
    path = Path(path)
    data = read_bytes(path)
    match = _HEADER.match(data)
    if match is None:
        raise FormatError(path, f"not a COLMAP dense map: header {data[:24]!r} is not 'W&H&C&'")
    width, height, channels = (int(g) for g in match.groups())
    if width == 0 or height == 0 or channels == 0:
        raise FormatError(path, f"COLMAP dense map of size {width}x{height}x{channels} is empty")
    count = width * height * channels
    start = match.end()
    if len(data) - start != 4 * count:
        raise FormatError(
            path,
            f"COLMAP dense map holds {len(data) - start} data bytes, "
            f"expected {4 * count} for {width}&{height}&{channels}&",
        )
    planes = np.frombuffer(data, "<f4", count, start).astype(np.float32).reshape(channels, height, width)
    if channels == 1:
        return planes[0]
    return np.ascontiguousarray(planes.transpose(1, 2, 0))


def write_dense_map(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a COLMAP dense map atomically.

    Args:
        path: the output file.
        array: ``[H, W]`` (one channel) or ``[H, W, C]``; converted to float32.
    """
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or 0 in array.shape:
        raise ValueError(f"write_dense_map expects a non-empty [H, W] or [H, W, C] array, got shape {array.shape}")
    height, width, channels = array.shape
    header = f"{width}&{height}&{channels}&".encode("ascii")
    body = np.ascontiguousarray(array.transpose(2, 0, 1), dtype="<f4").tobytes()
    with atomic_open(path, "wb") as f:
        f.write(header)
        f.write(body)
