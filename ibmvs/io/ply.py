"""Point clouds as PLY (COLMAP's ``fused.ply`` layout, via ``plyfile``) and ``fused.ply.vis``.

``fused.ply``: one ``vertex`` element with ``float x, y, z``, ``float nx, ny, nz`` and
``uchar red, green, blue``, binary little-endian.

``fused.ply.vis``: ``u64 n``, then per point ``u32 count`` and ``count`` ``u32`` image indices
(indices into the registered images in model order, not image ids).
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from ibmvs.errors import FormatError, InputError
from ibmvs.io.files import read_bytes
from ibmvs.io.atomic import atomic_open

_U64 = struct.Struct("<Q")


def _as_n3(name: str, array, n: int | None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] != 3 or (n is not None and array.shape[0] != n):
        want = "[N, 3]" if n is None else f"[{n}, 3]"
        raise ValueError(f"{name} must have shape {want}, got {array.shape}")
    return array


def write_point_cloud(
    path: str | os.PathLike,
    xyz: np.ndarray,
    normals: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    binary: bool = True,
) -> None:
    """Write a point cloud atomically in COLMAP's ``fused.ply`` layout.

    Args:
        path: the output ``.ply`` file.
        xyz: ``[N, 3]`` positions (written as float32 ``x y z``).
        normals: optional ``[N, 3]`` normals (float32 ``nx ny nz``).
        rgb: optional ``[N, 3]`` colours, integers in [0, 255] (uchar ``red green blue``).
        binary: binary little-endian (COLMAP's choice) or ASCII.
    """
    xyz = _as_n3("xyz", xyz, None)
    n = xyz.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns = [xyz[:, 0], xyz[:, 1], xyz[:, 2]]
    if normals is not None:
        normals = _as_n3("normals", normals, n)
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        columns += [normals[:, 0], normals[:, 1], normals[:, 2]]
    if rgb is not None:
        rgb = _as_n3("rgb", rgb, n)
        if not np.issubdtype(rgb.dtype, np.integer) or (rgb.size and (rgb.min() < 0 or rgb.max() > 255)):
            raise ValueError(f"rgb must hold integers in [0, 255], got dtype {rgb.dtype}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    vertices = np.empty(n, dtype=fields)
    for (name, _), column in zip(fields, columns):
        vertices[name] = column
    ply = PlyData([PlyElement.describe(vertices, "vertex")], text=not binary, byte_order="<")
    with atomic_open(path, "wb") as f:
        ply.write(f)


def read_point_cloud(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a PLY point cloud.

    Args:
        path: the ``.ply`` file (binary either byte order, or ASCII).

    Returns:
        ``{"xyz": [N, 3]}`` plus ``"normals": [N, 3]`` when ``nx ny nz`` are present and
        ``"rgb": [N, 3] uint8`` when ``red green blue`` are present. Floats keep the stored type
        (float32 in COLMAP's files).

    Raises:
        InputError: the file cannot be read. FormatError: not a PLY file, or no ``vertex``
            element with ``x y z``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
    try:
        ply = PlyData.read(str(path))
    except OSError as e:
        raise InputError(f"{path}: cannot read the file ({e.strerror or e})") from None
    except Exception as e:  # plyfile raises assorted errors on corrupted files
        detail = " ".join(str(e).split())[:120]
        raise FormatError(path, f"not a readable PLY file ({type(e).__name__}: {detail})") from None
    if "vertex" not in [el.name for el in ply.elements]:
        raise FormatError(path, "PLY file has no 'vertex' element")
    vertex = ply["vertex"]
    names = set(vertex.data.dtype.names or ())

    def stack(keys: tuple[str, str, str]) -> np.ndarray | None:
        if not set(keys) <= names:
            return None
        columns = [vertex.data[k] for k in keys]
        if any(c.dtype.kind not in "fiu" for c in columns):
            raise FormatError(path, f"PLY properties {', '.join(keys)} are not scalar numbers")
        return np.stack(columns, axis=1).astype(np.result_type(*columns).newbyteorder("="))

    xyz = stack(("x", "y", "z"))
    if xyz is None:
        raise FormatError(path, "PLY 'vertex' element has no x, y, z properties")
    out = {"xyz": xyz}
    normals = stack(("nx", "ny", "nz"))
    if normals is not None:
        out["normals"] = normals
    rgb = stack(("red", "green", "blue"))
    if rgb is not None:
        out["rgb"] = rgb.astype(np.uint8)
    return out


def write_vis(path: str | os.PathLike, lists: list[np.ndarray]) -> None:
    """Write ``fused.ply.vis`` atomically.

    Args:
        path: the output file.
        lists: per point, a ``[count]`` array of image indices (uint32 range).
    """
    arrays = [np.asarray(a).reshape(-1) for a in lists]
    counts = np.array([a.size for a in arrays], dtype=np.int64)
    flat = np.concatenate(arrays) if arrays else np.zeros(0, np.int64)
    if flat.size and (flat.min() < 0 or flat.max() > 2**32 - 1):
        raise ValueError("vis image indices must be in the uint32 range")
    words = np.empty(len(arrays) + flat.size, dtype="<u4")
    starts = np.cumsum(counts + 1) - (counts + 1)  # position of each point's count
    is_count = np.zeros(words.size, bool)
    is_count[starts] = True
    words[starts] = counts
    words[~is_count] = flat
    with atomic_open(path, "wb") as f:
        f.write(_U64.pack(len(arrays)))
        f.write(words.tobytes())


def read_vis(path: str | os.PathLike) -> list[np.ndarray]:
    """Read ``fused.ply.vis``.

    Returns:
        Per point, a ``[count]`` uint32 array of image indices.

    Raises:
        InputError: the file cannot be read. FormatError: truncated or trailing data.
    """
    path = Path(path)
    data = read_bytes(path)
    if len(data) < 8:
        raise FormatError(path, "truncated: shorter than the 8-byte point count")
    (n,) = _U64.unpack_from(data, 0)
    if (len(data) - 8) % 4:
        raise FormatError(path, f"corrupted: {len(data) - 8} data bytes is not a multiple of 4")
    words = np.frombuffer(data, "<u4", offset=8).astype(np.uint32)
    if n > words.size:
        raise FormatError(path, f"truncated or corrupted: claims {n} points but holds at most {words.size}")
    values = words.tolist()
    bounds = []
    pos = 0
    for i in range(n):
        if pos >= len(values):
            raise FormatError(path, f"truncated: the file ends before point {i} of {n}")
        count = values[pos]
        end = pos + 1 + count
        if end > len(values):
            raise FormatError(path, f"truncated or corrupted: point {i} lists {count} images but the file ends earlier")
        bounds.append((pos + 1, end))
        pos = end
    if pos != len(values):
        raise FormatError(path, f"corrupted: {4 * (len(values) - pos)} unexpected bytes after the last point")
    return [words[a:b] for a, b in bounds]
