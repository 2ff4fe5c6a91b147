"""Middlebury data: the multi-view rings (``*_par.txt``) and scikit-image's stereo motorcycle.

Pixel convention. Middlebury's calibrations say only that "the image origin is top-left"; we take
their integer coordinates to be pixel *centres* (the usual convention of calibration toolboxes),
so that COLMAP's corner convention (:mod:`ibmvs.geometry`) needs ``+0.5`` on the principal point
(:data:`MIDDLEBURY_PIXEL_OFFSET`). The ring converter takes the offset as an argument; the effect
of the choice is half a pixel of principal point, i.e. a rotation of every camera by
``0.5 / f`` radians (0.02 degrees for the temple).

Multi-view rings (``templeSparseRing``, ``dinoSparseRing``, ...): ``<name>_par.txt`` holds the
number of images, then one line per image ``name k11 .. k33 r11 .. r33 t1 t2 t3`` with
``P = K [R | t]`` (world -> camera, i.e. COLMAP's cam_from_world). There is no sparse model;
the folder's ``README.txt`` gives the object's bounding box, from which a depth range follows
(:func:`bbox_depth_range`).

Stereo motorcycle (Middlebury 2014, downsampled x4 by scikit-image, bundled with it): left image
= reference, right image = the one source. Calibration (scikit-image's docstring):
``f = 994.978 px``, ``cx = 311.193``, ``cy = 254.877``, ``doffs = cx_right - cx_left = 31.086 px``,
baseline ``B = 193.001 mm``; depth ``Z = f B / (d + doffs)`` from the disparity ``d`` (``inf`` =
no ground truth). Both cameras have the identity rotation; the right camera sits at ``+B`` along
x, so its cam_from_world translation is ``(-B, 0, 0)``. Then a left pixel at ``u`` with depth
``Z`` projects to ``u - f B / Z + doffs = u - d`` in the right image, which is the Middlebury
definition of the disparity (verified photometrically in the tests). Units: metres. The
downsampled principal point is given for Middlebury's full-resolution pixel centres divided by
4, so in the corner convention it is ``(c + 0.5) / 4 = c / 4 + 0.125``
(:data:`MOTORCYCLE_PIXEL_OFFSET`).
"""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import torch

from ibmvs.errors import FormatError, InputError
from ibmvs.geometry import rotation_to_quaternion
from ibmvs.io import Camera, Image, SparseModel, atomic_write_text, image_size, write_model

#: Added to Middlebury's principal points to get COLMAP's corner convention (see module docstring).
MIDDLEBURY_PIXEL_OFFSET = 0.5

#: Calibration of scikit-image's ``stereo_motorcycle`` pair (its docstring; pixels of the x4
#: downsampled images, millimetres for the baseline).
MOTORCYCLE_CALIB = {"f": 994.978, "cx": 311.193, "cy": 254.877, "doffs": 31.086, "baseline_mm": 193.001}

#: Principal-point shift of the motorcycle's downsampled calibration into the corner convention.
MOTORCYCLE_PIXEL_OFFSET = MIDDLEBURY_PIXEL_OFFSET / 4

_ORTHONORMAL_TOL = 1e-3


# ----------------------------------------------------------------------------- multi-view rings
def read_middlebury_par(path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Cameras of a Middlebury multi-view ``*_par.txt`` file.

    Args:
        path: the ``*_par.txt`` file.
    Returns:
        One ``(name, K [3, 3], R [3, 3], t [3])`` per image, float64, in file order, with
        ``X_cam = R X_world + t`` and ``K`` exactly as written (Middlebury's pixel convention; see
        :data:`MIDDLEBURY_PIXEL_OFFSET`).
    Raises:
        InputError: the file is missing. FormatError: a malformed line, a count that does not
            match, non-finite values, a rotation that is not orthonormal.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: Middlebury camera file not found")
    try:
        lines = [ln.split() for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read the file as text ({type(exc).__name__})") from None
    if not lines:
        raise FormatError(path, "empty file")
    if len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise FormatError(path, f"line 1: expected the number of images, got {' '.join(lines[0])[:60]!r}")
    count = int(lines[0][0])
    if count != len(lines) - 1:
        raise FormatError(path, f"line 1 announces {count} images but {len(lines) - 1} camera lines follow")
    cams = []
    for n, tok in enumerate(lines[1:], start=2):
        if len(tok) != 22:
            raise FormatError(path, f"line {n}: expected a name and 21 numbers, got {len(tok)} fields")
        try:
            v = np.array([float(x) for x in tok[1:]], dtype=np.float64)
        except ValueError:
            raise FormatError(path, f"line {n}: non-numeric camera value") from None
        if not np.all(np.isfinite(v)):
            raise FormatError(path, f"line {n}: non-finite camera value")
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]
        if np.abs(R @ R.T - np.eye(3)).max() > _ORTHONORMAL_TOL or np.linalg.det(R) < 0:
            raise FormatError(path, f"line {n}: the rotation of {tok[0]} is not a rotation matrix")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - (0, 0, 1)).max() > 1e-9:
            raise FormatError(path, f"line {n}: intrinsics of {tok[0]} are not a pinhole matrix with positive focal lengths")
        cams.append((tok[0], K, R, t))
    return cams


def read_middlebury_bbox(readme) -> tuple[np.ndarray, np.ndarray]:
    """The object's bounding box ``(min [3], max [3])`` from a ring's ``README.txt``.

    The README states it as two parenthesised triples after the words "bounding box".
    """
    readme = Path(readme)
    if not readme.is_file():
        raise InputError(f"{readme}: README with the bounding box not found (pass the box explicitly)")
    text = readme.read_text(encoding="utf-8", errors="replace")
    at = text.lower().find("bounding box")
    num = r"\s*([-+0-9.eE]+)"
    triples = re.findall(r"\(" + num + r"[\s,]+" + num[3:] + r"[\s,]+" + num[3:] + r"\s*\)", text[at:] if at >= 0 else "")
    if at < 0 or len(triples) < 2:
        raise FormatError(readme, "no bounding box '(x y z)' '(x y z)' found")
    try:
        lo, hi = (np.array([float(x) for x in tr], dtype=np.float64) for tr in triples[:2])
    except ValueError:
        raise FormatError(readme, "bounding box values are not numbers") from None
    if not np.all(hi > lo):
        raise FormatError(readme, f"bounding box max {hi.tolist()} is not above min {lo.tolist()}")
    return lo, hi


def box_corners(bbox_min, bbox_max) -> np.ndarray:
    """``[8, 3]`` corners of an axis-aligned box."""
    lo, hi = np.asarray(bbox_min, np.float64), np.asarray(bbox_max, np.float64)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def bbox_depth_range(R, t, bbox_min, bbox_max, margin: float = 0.05) -> tuple[float, float]:
    """Depth range of a camera that contains an axis-aligned world box.

    The z-depths of the 8 corners bound the depth of every point of the box; the range is widened
    by ``margin``: ``(z_min / (1 + margin), z_max * (1 + margin))``.

    Args:
        R: ``[3, 3]``; t: ``[3]`` cam_from_world.
        bbox_min, bbox_max: ``[3]`` world corners of the box.
        margin: relative widening (>= 0).
    Returns:
        ``(d_min, d_max)`` with ``0 < d_min < d_max``.
    Raises:
        InputError: part of the box lies behind the camera (no positive depth range).
    """
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    z = (box_corners(bbox_min, bbox_max) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64))[:, 2]
    if z.min() <= 0:
        raise InputError(f"bounding box reaches behind the camera (corner depth {z.min():.6g}); no depth range")
    return float(z.min() / (1 + margin)), float(z.max() * (1 + margin))


def middlebury_to_colmap(folder, out_dir, bbox=None, margin: float = 0.05,
                         pixel_offset: float = MIDDLEBURY_PIXEL_OFFSET, ext: str = ".bin",
                         copy_images: bool = True) -> dict:
    """Convert a Middlebury ring folder into a COLMAP scene without sparse points.

    Writes ``out_dir/sparse/0/{cameras,images,points3D}<ext>`` (PINHOLE cameras, one per distinct
    intrinsics; poses from ``*_par.txt``; no 3D points and no 2D observations),
    ``out_dir/images/`` (the PNGs, copied) and ``out_dir/depth_ranges.json`` (per-view depth ranges
    from the bounding box, and their union, to pass as ``--depth-range``, since there are no
    points to derive them from).

    Args:
        folder: the ring folder (one ``*_par.txt``, the images, ``README.txt``).
        out_dir: output scene folder.
        bbox: ``(min [3], max [3])``; default: read from ``folder/README.txt``.
        margin: relative widening of the depth ranges (:func:`bbox_depth_range`).
        pixel_offset: added to ``cx, cy`` (Middlebury -> COLMAP pixel convention).
        ext: ``".bin"`` or ``".txt"``.
        copy_images: copy the images into ``out_dir/images`` (otherwise only the model is written).
    Returns:
        ``{"model_dir", "images_dir", "depth_range": [d_min, d_max], "views": {name: [d_min, d_max]},
        "pixel_offset", "bbox"}``, also written to ``depth_ranges.json``.
    """
    folder, out_dir = Path(folder), Path(out_dir)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    pars = sorted(folder.glob("*_par.txt"))
    if len(pars) != 1:
        raise InputError(f"{folder}: expected one *_par.txt camera file, found {len(pars)}")
    cams = read_middlebury_par(pars[0])
    lo, hi = read_middlebury_bbox(folder / "README.txt") if bbox is None else (np.asarray(b, np.float64) for b in bbox)
    cameras: dict[int, Camera] = {}
    by_key: dict[tuple, int] = {}
    images: dict[int, Image] = {}
    views = {}
    for image_id, (name, K, R, t) in enumerate(cams, start=1):
        width, height = image_size(folder / name)
        params = (K[0, 0], K[1, 1], K[0, 2] + pixel_offset, K[1, 2] + pixel_offset)
        key = (width, height) + params
        if key not in by_key:
            by_key[key] = len(cameras) + 1
            cameras[by_key[key]] = Camera(by_key[key], "PINHOLE", width, height, np.array(params, np.float64))
        q = rotation_to_quaternion(torch.tensor(R, dtype=torch.float64)).numpy()
        images[image_id] = Image(image_id, q, np.asarray(t, np.float64), by_key[key], name)
        views[name] = list(bbox_depth_range(R, t, lo, hi, margin))
    model_dir = out_dir / "sparse" / "0"
    write_model(SparseModel(cameras, images, {}), model_dir, ext)
    images_dir = out_dir / "images"
    if copy_images:
        images_dir.mkdir(parents=True, exist_ok=True)
        for name, *_ in cams:
            shutil.copy2(folder / name, images_dir / name)
    summary = {
        "source": str(folder), "model_dir": str(model_dir), "images_dir": str(images_dir),
        "depth_range": [min(v[0] for v in views.values()), max(v[1] for v in views.values())],
        "views": views, "pixel_offset": pixel_offset, "margin": margin, "bbox": [lo.tolist(), hi.tolist()],
    }
    atomic_write_text(out_dir / "depth_ranges.json", json.dumps(summary, indent=2) + "\n")
    return summary


# ---------------------------------------------------------------------------- stereo motorcycle
def _bundled_motorcycle_files() -> None:
    """Refuse to let scikit-image download anything: the pair must be in its distribution."""
    try:
        import skimage.data  # noqa: PLC0415 (optional dependency)
    except ImportError:
        raise InputError("the Middlebury motorcycle pair needs scikit-image (pip install scikit-image)") from None
    base = Path(skimage.data.__file__).resolve().parent
    missing = [n for n in ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz") if not (base / n).is_file()]
    if missing:
        raise InputError(f"{base}: this scikit-image does not bundle {', '.join(missing)} (it would download them)")


def motorcycle_depth_from_disparity(disp: np.ndarray) -> np.ndarray:
    """GT depth in metres ``Z = f B / (d + doffs)`` of the motorcycle; 0 where ``d`` is not finite."""
    c = MOTORCYCLE_CALIB
    d = np.asarray(disp, np.float64)
    ok = np.isfinite(d) & (d + c["doffs"] > 0)
    z = np.zeros_like(d)
    z[ok] = c["f"] * c["baseline_mm"] * 1e-3 / (d[ok] + c["doffs"])
    return z


def load_stereo_motorcycle(margin: float = 0.1) -> dict:
    """scikit-image's bundled Middlebury motorcycle pair as a one-source MVS sample.

    Args:
        margin: relative widening of the GT depth range used as the search range:
            ``(min / (1 + margin), max * (1 + margin))`` of the valid GT depths (both methods of
            the benchmark get the same range; it is derived from the GT since the pair has no
            sparse points).
    Returns:
        The sample dict of :mod:`ibmvs.data.datasets` (float32 tensors): ``ref_image [3, H, W]``
        (left), ``src_images [1, 3, H, W]`` (right), ``ref_K [3, 3]``, ``src_K [1, 3, 3]``,
        ``rel_R [1, 3, 3]``, ``rel_t [1, 3]`` (metres), ``ref_depth [H, W]`` (metres, 0 =
        invalid), ``depth_min``, ``depth_max`` (0-dim); plus ``disparity [H, W]`` (float32, inf =
        invalid). ``H, W = 500, 741``.
    Raises:
        InputError: scikit-image is missing or does not bundle the pair.
    """
    _bundled_motorcycle_files()
    import skimage.data  # noqa: PLC0415

    left, right, disp = skimage.data.stereo_motorcycle()
    c = MOTORCYCLE_CALIB
    cx, cy = c["cx"] + MOTORCYCLE_PIXEL_OFFSET, c["cy"] + MOTORCYCLE_PIXEL_OFFSET
    K_left = np.array([[c["f"], 0, cx], [0, c["f"], cy], [0, 0, 1.0]])
    K_right = K_left.copy()
    K_right[0, 2] += c["doffs"]
    depth = motorcycle_depth_from_disparity(disp)
    valid = depth[depth > 0]

    def img(a):
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32) / 255.0).permute(2, 0, 1).contiguous()

    f32 = torch.float32
    return {
        "ref_image": img(left),
        "src_images": img(right)[None],
        "ref_K": torch.tensor(K_left, dtype=f32),
        "src_K": torch.tensor(K_right, dtype=f32)[None],
        "rel_R": torch.eye(3, dtype=f32)[None],
        "rel_t": torch.tensor([[-c["baseline_mm"] * 1e-3, 0.0, 0.0]], dtype=f32),
        "ref_depth": torch.tensor(depth, dtype=f32),
        "depth_min": torch.tensor(valid.min() / (1 + margin), dtype=f32),
        "depth_max": torch.tensor(valid.max() * (1 + margin), dtype=f32),
        "disparity": torch.tensor(np.where(np.isfinite(disp), disp, np.inf), dtype=f32),
    }


__all__ = [
    "read_middlebury_par", "read_middlebury_bbox", "box_corners", "bbox_depth_range", "middlebury_to_colmap",
    "load_stereo_motorcycle", "motorcycle_depth_from_disparity", "MOTORCYCLE_CALIB", "MIDDLEBURY_PIXEL_OFFSET",
    "MOTORCYCLE_PIXEL_OFFSET",
]
