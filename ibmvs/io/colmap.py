"""COLMAP sparse models: data types, and readers/writers for the ``.bin`` and ``.txt`` formats.

See ``FORMATS.md`` of the project documentation: poses are cam_from_world, quaternions are
``(w, x, y, z)``, pixel (0, 0) is the upper-left image corner.

Error policy of the readers:

- A file that does not follow the format (truncated, trailing bytes, a count larger than the
  file, a missing NUL, a name that is not UTF-8, a token that is not a number, a wrong number of
  camera parameters, an unknown camera model, a duplicate id) raises
  :class:`~ibmvs.errors.FormatError` naming the file and the problem.
- Values that parse but are unusable (NaN or inf in parameters, poses or points; non-unit
  quaternions; references to missing cameras, images or points) are read as they are, so that a
  caller (``ibmvs inspect``) can report every problem at once; :func:`validate_model` lists them.
- Optional ``rigs`` and ``frames`` files of newer COLMAP versions are ignored on reading and not
  written (a folder written by :func:`write_model` should not hold stale ones).
"""
from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ibmvs.errors import FormatError, InputError
from ibmvs.io.files import read_bytes
from ibmvs.io.atomic import atomic_open

#: model name -> (model id, parameter names), in COLMAP's order (src/colmap/sensor/models.h).
CAMERA_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    "RAD_TAN_THIN_PRISM_FISHEYE": (
        11,
        ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
    ),
    "SIMPLE_DIVISION": (12, ("f", "cx", "cy", "k")),
    "DIVISION": (13, ("fx", "fy", "cx", "cy", "k")),
    "SIMPLE_FISHEYE": (14, ("f", "cx", "cy")),
    "FISHEYE": (15, ("fx", "fy", "cx", "cy")),
    "EUCM": (16, ("fx", "fy", "cx", "cy", "alpha", "beta")),
    "EQUIRECTANGULAR": (17, ("w", "h")),  # params: the panorama's width, height
}
CAMERA_MODEL_NAMES: dict[int, str] = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}

#: COLMAP's "no 3D point" marker in images.bin (2^64 - 1); -1 in text files and in memory here.
INVALID_POINT3D_ID = 2**64 - 1


@dataclass
class Camera:
    """One COLMAP camera. ``params`` follow ``CAMERA_MODELS[model]``'s order."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # [P] float64

    @property
    def model_id(self) -> int:
        return CAMERA_MODELS[self.model][0]


@dataclass
class Image:
    """One registered image: pose (cam_from_world) and its 2D observations."""

    id: int
    qvec: np.ndarray  # [4] float64, (w, x, y, z)
    tvec: np.ndarray  # [3] float64
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [N, 2] float64
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))  # [N], -1 = none

    def rotation(self) -> np.ndarray:
        """``[3, 3]`` rotation matrix of ``qvec`` (normalised)."""
        w, x, y, z = self.qvec / np.linalg.norm(self.qvec)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    def center(self) -> np.ndarray:
        """Camera centre ``-R^T t`` in world coordinates."""
        return -self.rotation().T @ self.tvec


@dataclass
class Point3D:
    """One triangulated point and its track."""

    id: int
    xyz: np.ndarray  # [3] float64
    rgb: np.ndarray  # [3] uint8
    error: float
    image_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))  # [L]
    point2D_idxs: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))  # [L]


@dataclass
class SparseModel:
    """A COLMAP reconstruction. Image ids may have gaps; dict order is the file order."""

    cameras: dict[int, Camera]
    images: dict[int, Image]
    points3D: dict[int, Point3D]


# ---------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------

_U32_MAX = 2**32 - 1
_MAX_ID = 2**32 - 2  # COLMAP's camera_t / image_t; 2^32 - 1 is its "invalid id" marker
_I64_MAX = 2**63 - 1
_U64 = struct.Struct("<Q")
_CAMERA_HEAD = struct.Struct("<IiQQ")  # camera_id, model_id, width, height
_IMAGE_HEAD = struct.Struct("<I4d3dI")  # image_id, qw qx qy qz, tx ty tz, camera_id
_POINT_HEAD = struct.Struct("<Q3d3Bd")  # point3D_id, x y z, r g b, error
_OBSERVATION = 24  # bytes of one 2D point in images.bin: f64 x, f64 y, u64 point3D_id
_TRACK_ELEMENT = 8  # bytes of one track element in points3D.bin: u32 image_id, u32 point2D_idx

#: The three files of a sparse model (without extension).
MODEL_FILES = ("cameras", "images", "points3D")


def _read_bytes(path: Path) -> bytes:
    return read_bytes(path)


def _read_lines(path: Path) -> list[str]:
    """Lines of a UTF-8 text file split at ``\\n`` only (``\\r`` and a BOM removed)."""
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(path, f"not UTF-8 text (invalid byte at offset {e.start})") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [line.rstrip("\r") for line in lines]


def _records(path: Path):
    """(`"line N"`, the stripped line) for each non-empty, non-comment line of a COLMAP text file."""
    for lineno, raw in enumerate(_read_lines(path), 1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield f"line {lineno}", line


class _Cursor:
    """Bounds-checked reading of a little-endian binary file held in memory."""

    def __init__(self, path: Path, data: bytes):
        self.path = path
        self.data = data
        self.pos = 0

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def _truncated(self, what: str) -> FormatError:
        return FormatError(self.path, f"truncated or corrupted: the file ends inside {what} (offset {self.pos})")

    def unpack(self, st: struct.Struct, what: str) -> tuple:
        if self.remaining() < st.size:
            raise self._truncated(what)
        values = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return values

    def take(self, nbytes: int, what: str) -> int:
        """Skip ``nbytes`` and return their offset."""
        if nbytes > self.remaining():
            raise self._truncated(what)
        offset = self.pos
        self.pos += nbytes
        return offset

    def count(self, min_record_bytes: int, what: str) -> int:
        """Read a ``u64`` record count and check that the rest of the file can hold it."""
        (n,) = self.unpack(_U64, f"the number of {what}")
        if n * min_record_bytes > self.remaining():
            raise FormatError(
                self.path,
                f"truncated or corrupted: claims {n} {what} but the file can hold at most "
                f"{self.remaining() // min_record_bytes}",
            )
        return n

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise FormatError(self.path, f"truncated or corrupted: {what} has no terminating NUL byte")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise FormatError(self.path, f"{what} is not valid UTF-8: {raw[:40]!r}") from None

    def finish(self) -> None:
        if self.remaining():
            raise FormatError(
                self.path, f"corrupted: {self.remaining()} unexpected bytes after the last record (offset {self.pos})"
            )


def _int(token: str, path: Path, where: str, what: str, lo: int, hi: int) -> int:
    try:
        value = int(token)
    except ValueError:
        raise FormatError(path, f"{where}: {what} {token!r} is not an integer") from None
    if not lo <= value <= hi:
        raise FormatError(path, f"{where}: {what} {value} is out of range [{lo}, {hi}]")
    return value


def _floats(tokens: list[str], path: Path, where: str, what: str) -> np.ndarray:
    """Parse numbers; NaN and inf are accepted (see the module docstring)."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        pass
    out = np.empty(len(tokens), np.float64)
    for j, token in enumerate(tokens):
        try:
            out[j] = float(token)
        except ValueError:
            raise FormatError(path, f"{where}: {what} {token!r} is not a number") from None
    return out


def _ints(tokens: list[str], path: Path, where: str, what: str, lo: int, hi: int) -> np.ndarray:
    try:
        values = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        return np.array([_int(t, path, where, what, lo, hi) for t in tokens], dtype=np.int64)
    if values.size and (values.min() < lo or values.max() > hi):
        bad = values[(values < lo) | (values > hi)][0]
        raise FormatError(path, f"{where}: {what} {bad} is out of range [{lo}, {hi}]")
    return values


def _point3d_ids(tokens: list[str], path: Path, where: str) -> np.ndarray:
    """POINT3D_ID tokens of images.txt; ``-1`` and ``2^64 - 1`` both mean "none" (-1)."""
    try:
        ids = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        ids = np.empty(len(tokens), np.int64)
        for j, token in enumerate(tokens):
            value = _int(token, path, where, "POINT3D_ID", -1, INVALID_POINT3D_ID)
            if value == INVALID_POINT3D_ID:
                value = -1
            elif value > _I64_MAX:
                raise FormatError(path, f"{where}: POINT3D_ID {value} is out of range")
            ids[j] = value
    if ids.size and ids.min() < -1:
        raise FormatError(path, f"{where}: POINT3D_ID {ids[ids < -1][0]} is negative")
    return ids


def _camera_params(camera: Camera) -> np.ndarray:
    if camera.model not in CAMERA_MODELS:
        raise ValueError(f"camera {camera.id}: unknown camera model {camera.model!r}")
    params = np.asarray(camera.params, dtype=np.float64).reshape(-1)
    expected = len(CAMERA_MODELS[camera.model][1])
    if params.size != expected:
        raise ValueError(f"camera {camera.id}: {camera.model} needs {expected} parameters, got {params.size}")
    return params


def _check_name(image: Image) -> None:
    name = image.name
    if not name or name != name.strip() or any(c in name for c in "\0\n\r"):
        raise ValueError(
            f"image {image.id}: name {name!r} cannot be written (empty, surrounding spaces, NUL or newline)"
        )


def _observations(image: Image) -> tuple[np.ndarray, np.ndarray]:
    xys = np.asarray(image.xys, dtype=np.float64).reshape(-1, 2)
    ids = np.asarray(image.point3D_ids, dtype=np.int64).reshape(-1)
    if len(xys) != len(ids):
        raise ValueError(f"image {image.id}: {len(xys)} 2D points but {len(ids)} point3D ids")
    return xys, ids


def _track(point: Point3D) -> tuple[np.ndarray, np.ndarray]:
    image_ids = np.asarray(point.image_ids, dtype=np.int64).reshape(-1)
    idxs = np.asarray(point.point2D_idxs, dtype=np.int64).reshape(-1)
    if len(image_ids) != len(idxs):
        raise ValueError(f"point {point.id}: {len(image_ids)} track image ids but {len(idxs)} point2D indices")
    return image_ids, idxs


def _fmt(values) -> str:
    """Floats in the shortest form that reads back exactly (``repr``)."""
    return " ".join(repr(float(v)) for v in values)


def _write_text(path: Path, lines: list[str]) -> None:
    with atomic_open(path, "w") as f:
        f.write("\n".join(lines))
        f.write("\n")


# ---------------------------------------------------------------------------------------------
# cameras
# ---------------------------------------------------------------------------------------------


def read_cameras_bin(path: str | os.PathLike) -> dict[int, Camera]:
    """Read ``cameras.bin``.

    Args:
        path: the file.

    Returns:
        ``{camera_id: Camera}`` in file order.

    Raises:
        InputError: the file cannot be read. FormatError: it does not follow the format.
    """
    path = Path(path)
    cur = _Cursor(path, _read_bytes(path))
    n = cur.count(_CAMERA_HEAD.size, "cameras")
    cameras: dict[int, Camera] = {}
    for i in range(n):
        camera_id, model_id, width, height = cur.unpack(_CAMERA_HEAD, f"camera record {i}")
        if camera_id > _MAX_ID:
            raise FormatError(path, f"camera record {i}: camera id {camera_id} is COLMAP's invalid-id marker")
        model = CAMERA_MODEL_NAMES.get(model_id)
        if model is None:
            raise FormatError(path, f"camera {camera_id}: unknown camera model id {model_id}")
        k = len(CAMERA_MODELS[model][1])
        offset = cur.take(8 * k, f"the {k} parameters of camera {camera_id} ({model})")
        params = np.frombuffer(cur.data, "<f8", k, offset).astype(np.float64)
        if camera_id in cameras:
            raise FormatError(path, f"duplicate camera id {camera_id}")
        cameras[camera_id] = Camera(camera_id, model, int(width), int(height), params)
    cur.finish()
    return cameras


def read_cameras_txt(path: str | os.PathLike) -> dict[int, Camera]:
    """Read ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; ``#`` comments).

    Returns:
        ``{camera_id: Camera}`` in file order.

    Raises:
        InputError, FormatError: as :func:`read_cameras_bin`.
    """
    path = Path(path)
    cameras: dict[int, Camera] = {}
    for where, line in _records(path):
        parts = line.split()
        if len(parts) < 4:
            raise FormatError(path, f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line[:60]!r}")
        camera_id = _int(parts[0], path, where, "CAMERA_ID", 0, _MAX_ID)
        model = parts[1]
        if model not in CAMERA_MODELS:
            raise FormatError(path, f"{where}: unknown camera model {model!r}")
        width = _int(parts[2], path, where, "WIDTH", 0, 2**64 - 1)
        height = _int(parts[3], path, where, "HEIGHT", 0, 2**64 - 1)
        expected = len(CAMERA_MODELS[model][1])
        if len(parts) - 4 != expected:
            raise FormatError(
                path, f"{where}: camera {camera_id} ({model}) needs {expected} parameters, got {len(parts) - 4}"
            )
        params = _floats(parts[4:], path, where, "parameter")
        if camera_id in cameras:
            raise FormatError(path, f"{where}: duplicate camera id {camera_id}")
        cameras[camera_id] = Camera(camera_id, model, width, height, params)
    return cameras


def write_cameras_bin(cameras: dict[int, Camera], path: str | os.PathLike) -> None:
    """Write ``cameras.bin`` atomically."""
    chunks = [_U64.pack(len(cameras))]
    for camera in cameras.values():
        params = _camera_params(camera)
        chunks.append(_CAMERA_HEAD.pack(camera.id, camera.model_id, camera.width, camera.height))
        chunks.append(params.astype("<f8").tobytes())
    with atomic_open(path, "wb") as f:
        f.write(b"".join(chunks))


def write_cameras_txt(cameras: dict[int, Camera], path: str | os.PathLike) -> None:
    """Write ``cameras.txt`` atomically (floats written so that they read back exactly)."""
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cameras)}",
    ]
    for camera in cameras.values():
        params = _camera_params(camera)
        head = f"{int(camera.id)} {camera.model} {int(camera.width)} {int(camera.height)}"
        lines.append(f"{head} {_fmt(params)}".rstrip())
    _write_text(Path(path), lines)


# ---------------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------------


def read_images_bin(path: str | os.PathLike) -> dict[int, Image]:
    """Read ``images.bin``; point3D id ``2^64 - 1`` becomes ``-1``.

    Returns:
        ``{image_id: Image}`` in file order (ids may have gaps and be unsorted).

    Raises:
        InputError, FormatError: as :func:`read_cameras_bin`.
    """
    path = Path(path)
    cur = _Cursor(path, _read_bytes(path))
    n = cur.count(_IMAGE_HEAD.size + 1 + _U64.size, "images")
    images: dict[int, Image] = {}
    for i in range(n):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = cur.unpack(_IMAGE_HEAD, f"image record {i}")
        if image_id > _MAX_ID:
            raise FormatError(path, f"image record {i}: image id {image_id} is COLMAP's invalid-id marker")
        name = cur.cstring(f"the name of image {image_id}")
        (n2d,) = cur.unpack(_U64, f"the number of 2D points of image {image_id}")
        offset = cur.take(n2d * _OBSERVATION, f"the {n2d} 2D points of image {image_id}")
        xys = np.frombuffer(cur.data, "<f8", 3 * n2d, offset).reshape(n2d, 3)[:, :2].astype(np.float64)
        ids = np.frombuffer(cur.data, "<u8", 3 * n2d, offset).reshape(n2d, 3)[:, 2].astype(np.int64)
        if n2d and ids.min() < -1:
            raise FormatError(path, f"image {image_id}: point3D id {int(ids[ids < -1][0]) + 2**64} is out of range")
        if image_id in images:
            raise FormatError(path, f"duplicate image id {image_id}")
        images[image_id] = Image(
            image_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), camera_id, name, xys, ids
        )
    cur.finish()
    return images


def read_images_txt(path: str | os.PathLike) -> dict[int, Image]:
    """Read ``images.txt``: two lines per image, the second (2D points) possibly empty.

    The line after an image's header line is always its 2D-point line, even when blank; blank
    lines and ``#`` comments elsewhere are skipped. A file that ends right after a header line
    gives that image no 2D points. NAME is the rest of the header line (it may contain spaces,
    which COLMAP itself does not read back).

    Returns:
        ``{image_id: Image}`` in file order.

    Raises:
        InputError, FormatError: as :func:`read_cameras_bin`.
    """
    path = Path(path)
    lines = _read_lines(path)
    images: dict[int, Image] = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        where = f"line {i}"
        parts = line.split(maxsplit=9)
        if len(parts) < 10:
            raise FormatError(
                path, f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {line[:60]!r}"
            )
        image_id = _int(parts[0], path, where, "IMAGE_ID", 0, _MAX_ID)
        pose = _floats(parts[1:8], path, where, "pose value")
        camera_id = _int(parts[8], path, where, "CAMERA_ID", 0, _U32_MAX)
        name = parts[9].strip()
        tokens: list[str] = []
        if i < len(lines):
            tokens = lines[i].split()
            i += 1
        where = f"line {i} (2D points of image {image_id})"
        if len(tokens) % 3:
            raise FormatError(
                path,
                f"{where}: expected triplets 'X Y POINT3D_ID', got {len(tokens)} values "
                "(the 2D-point line may be empty but must be present)",
            )
        xs = _floats(tokens[0::3], path, where, "X")
        ys = _floats(tokens[1::3], path, where, "Y")
        ids = _point3d_ids(tokens[2::3], path, where)
        if image_id in images:
            raise FormatError(path, f"line {i}: duplicate image id {image_id}")
        images[image_id] = Image(image_id, pose[:4], pose[4:], camera_id, name, np.stack([xs, ys], axis=1), ids)
    return images


def write_images_bin(images: dict[int, Image], path: str | os.PathLike) -> None:
    """Write ``images.bin`` atomically (point3D id ``-1`` is written as ``2^64 - 1``)."""
    chunks = [_U64.pack(len(images))]
    obs_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<u8")])
    for image in images.values():
        _check_name(image)
        xys, ids = _observations(image)
        qvec = np.asarray(image.qvec, np.float64).reshape(4)
        tvec = np.asarray(image.tvec, np.float64).reshape(3)
        chunks.append(_IMAGE_HEAD.pack(image.id, *qvec.tolist(), *tvec.tolist(), image.camera_id))
        chunks.append(image.name.encode("utf-8") + b"\0")
        chunks.append(_U64.pack(len(xys)))
        obs = np.empty(len(xys), obs_dtype)
        obs["x"], obs["y"] = xys[:, 0], xys[:, 1]
        obs["id"] = ids.astype(np.uint64)  # -1 wraps to 2^64 - 1
        chunks.append(obs.tobytes())
    with atomic_open(path, "wb") as f:
        f.write(b"".join(chunks))


def write_images_txt(images: dict[int, Image], path: str | os.PathLike) -> None:
    """Write ``images.txt`` atomically; an image without 2D points gets an empty second line."""
    n_obs = sum(len(np.asarray(im.point3D_ids).reshape(-1)) for im in images.values())
    mean = n_obs / len(images) if images else 0
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(images)}, mean observations per image: {mean}",
    ]
    for image in images.values():
        _check_name(image)
        xys, ids = _observations(image)
        qvec = np.asarray(image.qvec, np.float64).reshape(4)
        pose = np.concatenate([qvec, np.asarray(image.tvec, np.float64).reshape(3)])
        lines.append(f"{int(image.id)} {_fmt(pose)} {int(image.camera_id)} {image.name}")
        lines.append(" ".join(f"{x!r} {y!r} {p}" for (x, y), p in zip(xys.tolist(), ids.tolist())))
    _write_text(Path(path), lines)


# ---------------------------------------------------------------------------------------------
# points3D
# ---------------------------------------------------------------------------------------------


def read_points3D_bin(path: str | os.PathLike) -> dict[int, Point3D]:
    """Read ``points3D.bin``.

    Returns:
        ``{point3D_id: Point3D}`` in file order.

    Raises:
        InputError, FormatError: as :func:`read_cameras_bin`.
    """
    path = Path(path)
    cur = _Cursor(path, _read_bytes(path))
    data = cur.data
    n = cur.count(_POINT_HEAD.size + _U64.size, "points")
    points: dict[int, Point3D] = {}
    for i in range(n):
        point_id, x, y, z, r, g, b, error = cur.unpack(_POINT_HEAD, f"point record {i}")
        if point_id > _I64_MAX:
            raise FormatError(path, f"point3D id {point_id} is out of range")
        (length,) = cur.unpack(_U64, f"the track length of point {point_id}")
        offset = cur.take(length * _TRACK_ELEMENT, f"the track of point {point_id} ({length} elements)")
        track = np.frombuffer(data, "<u4", 2 * length, offset).astype(np.int64).reshape(length, 2)
        if point_id in points:
            raise FormatError(path, f"duplicate point3D id {point_id}")
        points[point_id] = Point3D(
            point_id,
            np.array([x, y, z]),
            np.array([r, g, b], np.uint8),
            error,
            np.ascontiguousarray(track[:, 0]),
            np.ascontiguousarray(track[:, 1]),
        )
    cur.finish()
    return points


def read_points3D_txt(path: str | os.PathLike) -> dict[int, Point3D]:
    """Read ``points3D.txt`` (``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``).

    Returns:
        ``{point3D_id: Point3D}`` in file order.

    Raises:
        InputError, FormatError: as :func:`read_cameras_bin`.
    """
    path = Path(path)
    points: dict[int, Point3D] = {}
    for where, line in _records(path):
        parts = line.split()
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise FormatError(
                path,
                f"{where}: expected 'POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...', "
                f"got {len(parts)} values",
            )
        point_id = _int(parts[0], path, where, "POINT3D_ID", 0, _I64_MAX)
        xyz = _floats(parts[1:4], path, where, "coordinate")
        rgb = np.array([_int(t, path, where, "colour value", 0, 255) for t in parts[4:7]], np.uint8)
        error = float(_floats(parts[7:8], path, where, "ERROR")[0])
        track = _ints(parts[8:], path, where, "track value", 0, _U32_MAX)
        if point_id in points:
            raise FormatError(path, f"{where}: duplicate point3D id {point_id}")
        points[point_id] = Point3D(point_id, xyz, rgb, error, track[0::2].copy(), track[1::2].copy())
    return points


def write_points3D_bin(points: dict[int, Point3D], path: str | os.PathLike) -> None:
    """Write ``points3D.bin`` atomically."""
    chunks = [_U64.pack(len(points))]
    for point in points.values():
        image_ids, idxs = _track(point)
        xyz = np.asarray(point.xyz, np.float64).reshape(3).tolist()
        rgb = np.asarray(point.rgb).reshape(3).astype(np.uint8).tolist()
        chunks.append(_POINT_HEAD.pack(point.id, *xyz, *rgb, float(point.error)))
        chunks.append(_U64.pack(len(image_ids)))
        chunks.append(np.stack([image_ids, idxs], axis=1).astype("<u4").tobytes())
    with atomic_open(path, "wb") as f:
        f.write(b"".join(chunks))


def write_points3D_txt(points: dict[int, Point3D], path: str | os.PathLike) -> None:
    """Write ``points3D.txt`` atomically."""
    n_track = sum(len(np.asarray(p.image_ids).reshape(-1)) for p in points.values())
    mean = n_track / len(points) if points else 0
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}, mean track length: {mean}",
    ]
    for point in points.values():
        image_ids, idxs = _track(point)
        rgb = " ".join(str(v) for v in np.asarray(point.rgb).reshape(3).astype(np.uint8).tolist())
        track = " ".join(f"{a} {b}" for a, b in zip(image_ids.tolist(), idxs.tolist()))
        head = f"{int(point.id)} {_fmt(np.asarray(point.xyz).reshape(3))} {rgb} {float(point.error)!r}"
        lines.append(f"{head} {track}" if track else head)
    _write_text(Path(path), lines)


# ---------------------------------------------------------------------------------------------
# whole models
# ---------------------------------------------------------------------------------------------

_READERS = {
    ".bin": (read_cameras_bin, read_images_bin, read_points3D_bin),
    ".txt": (read_cameras_txt, read_images_txt, read_points3D_txt),
}
_WRITERS = {
    ".bin": (write_cameras_bin, write_images_bin, write_points3D_bin),
    ".txt": (write_cameras_txt, write_images_txt, write_points3D_txt),
}


def _model_ext(folder: Path) -> str | None:
    """``".bin"`` or ``".txt"`` when ``folder`` holds all three files of that kind (bin first)."""
    for ext in (".bin", ".txt"):
        if all((folder / f"{name}{ext}").is_file() for name in MODEL_FILES):
            return ext
    return None


def find_model_dir(path: str | os.PathLike) -> tuple[Path, str]:
    """Locate the model files for ``sparse/`` or ``sparse/0/``.

    ``path`` itself is used when it holds ``cameras``, ``images`` and ``points3D`` as ``.bin``
    (preferred, as COLMAP does) or ``.txt``. Otherwise, when it has exactly one numeric
    sub-folder holding a model (``sparse/0``), that one is used.

    Returns:
        ``(folder, ext)`` with ``ext`` ``".bin"`` or ``".txt"``.

    Raises:
        InputError: no such folder, no model, an incomplete model or several models.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such folder")
    if not path.is_dir():
        raise InputError(f"{path}: not a folder (expected a COLMAP sparse model folder)")
    ext = _model_ext(path)
    if ext is not None:
        return path, ext
    try:
        subdirs = sorted(p for p in path.iterdir() if p.name.isascii() and p.name.isdigit() and p.is_dir())
    except OSError as e:
        raise InputError(f"{path}: cannot list the folder ({e.strerror or e})") from None
    with_model = [(d, _model_ext(d)) for d in subdirs if _model_ext(d) is not None]
    if len(with_model) == 1:
        return with_model[0]  # type: ignore[return-value]
    if len(with_model) > 1:
        names = ", ".join(d.name for d, _ in with_model)
        raise InputError(f"{path}: holds {len(with_model)} models ({names}); pass one of them, e.g. {with_model[0][0]}")
    present = sorted(p.name for p in path.glob("*") if p.stem in MODEL_FILES and p.suffix in (".bin", ".txt"))
    if present:
        raise InputError(
            f"{path}: incomplete COLMAP model (found {', '.join(present)}; needs cameras, images and points3D "
            "all as .bin or all as .txt)"
        )
    raise InputError(f"{path}: no COLMAP model (cameras/images/points3D .bin or .txt) here or in a numeric sub-folder")


def read_model(path: str | os.PathLike) -> SparseModel:
    """Read a COLMAP sparse model from ``sparse/`` or ``sparse/0/`` (see :func:`find_model_dir`).

    ``rigs`` / ``frames`` files are ignored. NaN/inf values are read as they are; use
    :func:`validate_model` to list them.

    Args:
        path: the model folder, or its parent holding a single numeric sub-folder.

    Returns:
        The model, dicts in file order.

    Raises:
        InputError: missing folder or files. FormatError: a file does not follow the format.
    """
    folder, ext = find_model_dir(path)
    read_cameras, read_images, read_points = _READERS[ext]
    return SparseModel(
        cameras=read_cameras(folder / f"cameras{ext}"),
        images=read_images(folder / f"images{ext}"),
        points3D=read_points(folder / f"points3D{ext}"),
    )


def write_model(model: SparseModel, path: str | os.PathLike, ext: str = ".bin") -> None:
    """Write ``cameras``, ``images`` and ``points3D`` into the folder ``path`` (created if needed).

    Each file is written atomically. ``rigs`` / ``frames`` files are not written (and existing
    ones are left alone: write into a fresh folder).

    Args:
        model: the model.
        path: the output folder.
        ext: ``".bin"`` or ``".txt"``.

    Raises:
        ValueError: bad ``ext`` or a model that cannot be written (wrong number of camera
            parameters, an image name with a newline, ids out of the format's range).
    """
    ext = ext if ext.startswith(".") else f".{ext}"
    if ext not in _WRITERS:
        raise ValueError(f"ext must be '.bin' or '.txt', not {ext!r}")
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    write_cameras, write_images, write_points = _WRITERS[ext]
    try:
        write_cameras(model.cameras, folder / f"cameras{ext}")
        write_images(model.images, folder / f"images{ext}")
        write_points(model.points3D, folder / f"points3D{ext}")
    except struct.error as e:
        raise ValueError(f"{folder}: value out of range for the COLMAP binary format ({e})") from None


def validate_model(model: SparseModel, quaternion_tol: float = 1e-3) -> list[str]:
    """List the problems of a model that the readers accept but the pipeline cannot use.

    Checks: unknown camera models and wrong parameter counts, non-positive image sizes,
    NaN/inf in camera parameters, poses, 2D points and 3D points, quaternions whose norm differs
    from 1 by more than ``quaternion_tol``, images whose camera is missing, observations of
    missing 3D points, tracks naming missing images or 2D points, and tracks that disagree with
    the images' point3D ids.

    Returns:
        One line per problem (empty when the model is consistent).
    """
    problems: list[str] = []
    for cam in model.cameras.values():
        label = f"camera {cam.id} ({cam.model})"
        params = np.asarray(cam.params, dtype=np.float64).reshape(-1)
        if cam.model not in CAMERA_MODELS:
            problems.append(f"camera {cam.id}: unknown camera model {cam.model!r}")
        elif params.size != len(CAMERA_MODELS[cam.model][1]):
            problems.append(f"{label}: {params.size} parameters, expected {len(CAMERA_MODELS[cam.model][1])}")
        if not np.all(np.isfinite(params)):
            problems.append(f"{label}: non-finite parameters {params.tolist()}")
        if cam.width <= 0 or cam.height <= 0:
            problems.append(f"{label}: image size {cam.width}x{cam.height} is not positive")
    for im in model.images.values():
        label = f"image {im.id} ({im.name})"
        qvec = np.asarray(im.qvec, np.float64)
        tvec = np.asarray(im.tvec, np.float64)
        if not im.name:
            problems.append(f"image {im.id}: empty name")
        if im.camera_id not in model.cameras:
            problems.append(f"{label}: camera {im.camera_id} does not exist")
        if not (np.all(np.isfinite(qvec)) and np.all(np.isfinite(tvec))):
            problems.append(f"{label}: non-finite pose q={qvec.tolist()} t={tvec.tolist()}")
        elif abs(math.sqrt(float(qvec @ qvec)) - 1.0) > quaternion_tol:
            problems.append(f"{label}: quaternion norm {math.sqrt(float(qvec @ qvec)):.6g} is not 1")
        xys = np.asarray(im.xys, np.float64).reshape(-1, 2)
        ids = np.asarray(im.point3D_ids, np.int64).reshape(-1)
        if len(xys) != len(ids):
            problems.append(f"{label}: {len(xys)} 2D points but {len(ids)} point3D ids")
            continue
        bad = int((~np.isfinite(xys)).any(axis=1).sum())
        if bad:
            problems.append(f"{label}: {bad} 2D points with non-finite coordinates")
        valid = ids[ids >= 0]
        missing = [p for p in valid.tolist() if p not in model.points3D]
        if missing:
            problems.append(f"{label}: {len(missing)} observations of missing 3D points (first: {missing[0]})")
    nonfinite: list[int] = []
    bad_tracks: list[str] = []
    for pt in model.points3D.values():
        if not np.all(np.isfinite(np.asarray(pt.xyz, np.float64))):
            nonfinite.append(pt.id)
        for image_id, idx in zip(np.asarray(pt.image_ids).tolist(), np.asarray(pt.point2D_idxs).tolist()):
            im = model.images.get(image_id)
            if im is None:
                bad_tracks.append(f"point {pt.id}: track names missing image {image_id}")
            elif not 0 <= idx < len(im.point3D_ids):
                bad_tracks.append(
                    f"point {pt.id}: track names 2D point {idx} of image {image_id}, which has {len(im.point3D_ids)}"
                )
            elif int(im.point3D_ids[idx]) != pt.id:
                bad_tracks.append(
                    f"point {pt.id}: 2D point {idx} of image {image_id} refers to point {int(im.point3D_ids[idx])}"
                )
    if nonfinite:
        problems.append(f"{len(nonfinite)} 3D points with non-finite coordinates (first: point {nonfinite[0]})")
    if bad_tracks:
        more = f" (and {len(bad_tracks) - 1} more track problems)" if len(bad_tracks) > 1 else ""
        problems.append(bad_tracks[0] + more)
    return problems
