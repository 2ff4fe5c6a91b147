"""MVSNet-style scene files: ``cams/%08d_cam.txt`` and ``pair.txt``.

A cam file holds the keyword ``extrinsic`` and a 4x4 world-to-camera matrix (cam_from_world),
the keyword ``intrinsic`` and a 3x3 K, then a depth line in one of these forms:

- ``depth_min depth_interval num_depth depth_max`` (MVSNet's ``colmap2mvsnet.py``): the last
  number is depth_max.
- ``depth_min depth_interval num_depth``: depth_max = depth_min + depth_interval * (num_depth - 1).
- two numbers ``a b``: either ``depth_min depth_interval`` (MVSNet's DTU files) or
  ``depth_min depth_max`` (files written for PatchmatchNet-style readers, which take the first and
  the last number). ``two_values="auto"`` (default) decides by size: ``b > a`` is read as
  ``min max``, otherwise ``b`` is an interval and depth_max = a + b * (192 - 1), MVSNet's default of
  192 depth planes. (An interval is far smaller than depth_min in real scenes; a maximum is always
  larger.) Pass ``two_values="interval"`` or ``"max"`` to force one reading.

``pair.txt``: the number of views N, then per reference view its index on one line and
``n src0 score0 src1 score1 ...`` on the next.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ibmvs.errors import FormatError, InputError
from ibmvs.io.files import read_bytes
from ibmvs.io.atomic import atomic_write_text

#: Depth planes that MVSNet assumes when a cam file gives only ``depth_min depth_interval``.
MVSNET_DEFAULT_NUM_DEPTH = 192


def _read_tokens(path: Path) -> list[str]:
    data = read_bytes(path)
    try:
        return data.decode("utf-8").split()
    except UnicodeDecodeError as e:
        raise FormatError(path, f"not UTF-8 text (invalid byte at offset {e.start})") from None


def _numbers(tokens: list[str], path: Path, what: str) -> np.ndarray:
    out = np.empty(len(tokens), np.float64)
    for i, token in enumerate(tokens):
        try:
            out[i] = float(token)
        except ValueError:
            raise FormatError(path, f"{what}: {token[:30]!r} is not a number") from None
    return out


def read_cam_txt(
    path: str | os.PathLike, two_values: str = "auto"
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Read an MVSNet cam file.

    Args:
        path: the ``*_cam.txt`` file.
        two_values: how to read a two-number depth line: ``"auto"``, ``"interval"``
            (``depth_min depth_interval``) or ``"max"`` (``depth_min depth_max``); see the module
            docstring.

    Returns:
        ``(extrinsic [4, 4] float64 cam_from_world, intrinsic [3, 3] float64, depth_min, depth_max)``.

    Raises:
        InputError: the file cannot be read. FormatError: it does not follow the format.
    """
    if two_values not in ("auto", "interval", "max"):
        raise ValueError(f"two_values must be 'auto', 'interval' or 'max', not {two_values!r}")
    path = Path(path)
    tokens = _read_tokens(path)
    if len(tokens) < 27 or tokens[0].lower() != "extrinsic" or tokens[17].lower() != "intrinsic":
        raise FormatError(
            path, "not an MVSNet cam file: expected 'extrinsic', 16 numbers, 'intrinsic', 9 numbers, a depth line"
        )
    extrinsic = _numbers(tokens[1:17], path, "extrinsic").reshape(4, 4)
    intrinsic = _numbers(tokens[18:27], path, "intrinsic").reshape(3, 3)
    depth = _numbers(tokens[27:], path, "depth line")
    if len(depth) == 4:
        depth_min, depth_max = depth[0], depth[3]
    elif len(depth) == 3:
        num = depth[2]
        if not (num >= 1 and float(num).is_integer()):
            raise FormatError(path, f"depth line: number of depths {num:g} is not a positive integer")
        depth_min, depth_max = depth[0], depth[0] + depth[1] * (num - 1)
    elif len(depth) == 2:
        a, b = depth
        as_max = two_values == "max" or (two_values == "auto" and b > a)
        depth_min, depth_max = (a, b) if as_max else (a, a + b * (MVSNET_DEFAULT_NUM_DEPTH - 1))
    else:
        raise FormatError(
            path, f"depth line has {len(depth)} numbers, expected 'min interval [num [max]]' or 'min max'"
        )
    return extrinsic, intrinsic, float(depth_min), float(depth_max)


def write_cam_txt(
    path: str | os.PathLike,
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    depth_min: float,
    depth_max: float,
    num_depth: int = MVSNET_DEFAULT_NUM_DEPTH,
) -> None:
    """Write an MVSNet cam file atomically, depth line ``min interval num max``.

    Args:
        path: the output file.
        extrinsic: ``[4, 4]`` cam_from_world (``[3, 4]`` is completed with ``0 0 0 1``).
        intrinsic: ``[3, 3]`` K.
        depth_min, depth_max: the depth range; interval = (max - min) / (num_depth - 1).
        num_depth: number of depth planes (>= 2).
    """
    extrinsic = np.asarray(extrinsic, np.float64)
    if extrinsic.shape == (3, 4):
        extrinsic = np.vstack([extrinsic, [0.0, 0.0, 0.0, 1.0]])
    intrinsic = np.asarray(intrinsic, np.float64)
    if extrinsic.shape != (4, 4) or intrinsic.shape != (3, 3):
        raise ValueError(
            f"write_cam_txt expects extrinsic [4, 4] and intrinsic [3, 3], got {extrinsic.shape}, {intrinsic.shape}"
        )
    if num_depth < 2:
        raise ValueError(f"num_depth must be >= 2, got {num_depth}")
    interval = (float(depth_max) - float(depth_min)) / (num_depth - 1)
    lines = ["extrinsic"]
    lines += [" ".join(repr(float(v)) for v in row) for row in extrinsic]
    lines += ["", "intrinsic"]
    lines += [" ".join(repr(float(v)) for v in row) for row in intrinsic]
    lines += ["", f"{float(depth_min)!r} {interval!r} {int(num_depth)} {float(depth_max)!r}"]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_pair_txt(path: str | os.PathLike) -> list[tuple[int, list[tuple[int, float]]]]:
    """Read an MVSNet ``pair.txt``.

    Returns:
        ``[(ref_index, [(src_index, score), ...]), ...]`` in file order.

    Raises:
        InputError: the file cannot be read. FormatError: it does not follow the format.
    """
    path = Path(path)
    tokens = _read_tokens(path)
    pos = 0

    def take_int(what: str) -> int:
        nonlocal pos
        if pos >= len(tokens):
            raise FormatError(path, f"truncated: the file ends before {what}")
        token = tokens[pos]
        pos += 1
        if not token.isascii() or not token.isdigit():
            raise FormatError(path, f"{what}: {token[:30]!r} is not a non-negative integer")
        return int(token)

    n_views = take_int("the number of views")
    if n_views > len(tokens):
        raise FormatError(path, f"claims {n_views} views but holds only {len(tokens)} values")
    pairs: list[tuple[int, list[tuple[int, float]]]] = []
    for v in range(n_views):
        ref = take_int(f"the index of reference view {v}")
        n_src = take_int(f"the number of source views of view {ref}")
        if pos + 2 * n_src > len(tokens):
            raise FormatError(path, f"truncated: view {ref} lists {n_src} source views but the file ends earlier")
        sources = []
        for _ in range(n_src):
            src = take_int(f"a source view of view {ref}")
            score = _numbers([tokens[pos]], path, f"the score of source {src} of view {ref}")[0]
            pos += 1
            sources.append((src, float(score)))
        pairs.append((ref, sources))
    if pos != len(tokens):
        raise FormatError(path, f"{len(tokens) - pos} unexpected values after the last view")
    return pairs


def write_pair_txt(path: str | os.PathLike, pairs: list[tuple[int, list[tuple[int, float]]]]) -> None:
    """Write an MVSNet ``pair.txt`` atomically (``pairs`` as returned by :func:`read_pair_txt`)."""
    lines = [str(len(pairs))]
    for ref, sources in pairs:
        lines.append(str(int(ref)))
        lines.append(" ".join([str(len(sources))] + [f"{int(s)} {float(score)!r}" for s, score in sources]))
    atomic_write_text(path, "\n".join(lines) + "\n")
