"""Undistortion to PINHOLE cameras, the way ``colmap image_undistorter`` does it, cached in a workspace.

What is implemented (COLMAP's ``UndistortCamera`` / ``UndistortImage`` /
``UndistortReconstruction``, without its ROI options):

* A camera whose distortion parameters are all at most 1e-8 (``has_distortion`` is false) is kept:
  its undistorted camera is the PINHOLE camera with the same ``fx, fy, cx, cy`` and size, and its
  image is copied unchanged (COLMAP keeps such a camera and copies its image).
* Otherwise the new camera is PINHOLE with the original focal lengths. Every pixel centre of the
  four image borders is lifted with the exact inverse distortion and projected with that pinhole
  camera. On each axis two scale factors follow from the extent of the undistorted border (x shown,
  y alike; ``cx`` the original principal point):
  ``s_all = min(cx / (cx - left_min), (W - 0.5 - cx) / (right_max - cx))`` keeps every source pixel
  in view, ``s_valid = max(cx / (cx - left_max), (W - 0.5 - cx) / (right_min - cx))`` keeps only
  pixels that see the source image. The size factor is
  ``scale = 1 / (s_all * blank_pixels + s_valid * (1 - blank_pixels))``, clamped to
  ``[min_scale, max_scale]``; the new width is ``int(max(1, scale * W))`` (truncated) and ``cx`` is
  multiplied by ``new_W / W``. So ``blank_pixels = 0`` crops to the valid region (no black
  pixels), ``1`` keeps the whole source image (black corners).
* ``max_image_size > 0`` then shrinks a camera larger than that (COLMAP's ``Camera::Rescale``:
  sizes rounded, focal lengths and principal point scaled by the rounded size ratios).
* Images: each new pixel centre is lifted with the new camera, projected with the distorted one
  and the source sampled bilinearly; samples outside the source's pixel-centre grid are 0. (COLMAP
  additionally warps at source size and downsamples when the new image is under half the source
  size; that case does not arise with ``max_image_size = -1`` and is not implemented.)
* 2D observations are mapped with the same two steps (:func:`undistort_points`).

Workspace cache (:func:`undistort_scene_images`): undistorted images are written to
``<workspace>/images/<name>`` (the model's image name, so names stay valid there), as 8-bit PNG
content whatever the name's extension (PIL and COLMAP detect the format from the content);
undistorted-camera images are byte copies of the source file. Beside each, in
``<workspace>/cache/undistort/<name>.json``, a small record holds the cache key: both cameras
(model, size, params) and the source file's path, size and mtime, plus the output's size. A view
whose output exists and whose record matches is skipped. Writes are atomic (temp file +
``os.replace``).
"""
from __future__ import annotations

import copy
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from ibmvs.errors import InputError, UnsupportedCameraError
from ibmvs.io.atomic import atomic_open, atomic_write_text
from ibmvs.io.camera_models import (
    cam_from_img,
    check_supported,
    has_distortion,
    img_from_cam,
    split_params,
)
from ibmvs.io.colmap import Camera, SparseModel
from ibmvs.io.images import image_size, load_image, resolve_image_path

#: Version of the cache record; bump when the undistortion output for the same key changes.
_CACHE_FORMAT = 1
#: Rows of the new image warped at once (bounds the memory of the coordinate arrays).
_ROWS_PER_CHUNK = 128


@dataclass
class UndistortOptions:
    """How undistorted cameras are sized (COLMAP's ``UndistortCameraOptions``, without the ROI)."""

    #: Fraction in [0, 1] of blank (black) border allowed: 0 crops to the region that sees the
    #: source image, 1 keeps every source pixel in view.
    blank_pixels: float = 0.0
    #: Smallest allowed ratio of new to original image size, per axis (> 0).
    min_scale: float = 0.2
    #: Largest allowed ratio of new to original image size, per axis (>= min_scale).
    max_scale: float = 2.0
    #: Largest side of the undistorted image in pixels; -1 means no limit (0 is not allowed).
    max_image_size: int = -1

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first bad option."""
        if not 0.0 <= self.blank_pixels <= 1.0:
            raise InputError(f"undistortion option blank_pixels must be in [0, 1], got {self.blank_pixels}")
        if not self.min_scale > 0.0:
            raise InputError(f"undistortion option min_scale must be > 0, got {self.min_scale}")
        if not self.max_scale >= self.min_scale:
            raise InputError(
                f"undistortion option max_scale ({self.max_scale}) must be >= min_scale ({self.min_scale})"
            )
        if int(self.max_image_size) != self.max_image_size or self.max_image_size == 0 or self.max_image_size < -1:
            raise InputError(
                f"undistortion option max_image_size must be -1 or a positive integer, got {self.max_image_size}"
            )


def _pinhole(camera_id: int, width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> Camera:
    return Camera(camera_id, "PINHOLE", int(width), int(height), np.array([fx, fy, cx, cy], dtype=np.float64))


def undistorted_camera(
    camera: Camera,
    blank_pixels: float = 0.0,
    min_scale: float = 0.2,
    max_scale: float = 2.0,
    max_image_size: int = -1,
) -> Camera:
    """The PINHOLE camera that ``colmap image_undistorter`` makes for ``camera``.

    See the module docstring for the exact rules.

    Args:
        camera: a perspective camera (fisheye / equirectangular raise UnsupportedCameraError).
        blank_pixels, min_scale, max_scale, max_image_size: see :class:`UndistortOptions`.
    Returns:
        A new ``Camera`` with model ``PINHOLE`` and the same id.
    """
    UndistortOptions(blank_pixels, min_scale, max_scale, max_image_size).validate()
    check_supported(camera)
    fx, fy, cx, cy, _ = split_params(camera.model, camera.params)
    W, H = int(camera.width), int(camera.height)
    if W <= 0 or H <= 0:
        raise InputError(f"camera {camera.id}: invalid image size {W}x{H}")
    new_w, new_h = W, H

    if has_distortion(camera):
        # Lift the pixel centres of the four borders exactly, project them with the plain pinhole.
        ys = np.arange(H, dtype=np.float64) + 0.5
        xs = np.arange(W, dtype=np.float64) + 0.5

        def border_x(u: float) -> np.ndarray:
            xy = cam_from_img(camera, np.stack([np.full_like(ys, u), ys], axis=1))
            return fx * xy[:, 0] + cx

        def border_y(v: float) -> np.ndarray:
            xy = cam_from_img(camera, np.stack([xs, np.full_like(xs, v)], axis=1))
            return fy * xy[:, 1] + cy

        left, right = border_x(0.5), border_x(W - 0.5)
        top, bottom = border_y(0.5), border_y(H - 0.5)
        for side in (left, right, top, bottom):
            if not np.any(np.isfinite(side)):
                raise UnsupportedCameraError(
                    f"camera {camera.id} ({camera.model}): the distortion cannot be inverted at the "
                    f"image border; undistort the images with `colmap image_undistorter` first"
                )
        with np.errstate(divide="ignore", invalid="ignore"):
            # Scale that keeps every source pixel in view, and scale without blank pixels.
            all_x = min(cx / (cx - np.nanmin(left)), (W - 0.5 - cx) / (np.nanmax(right) - cx))
            all_y = min(cy / (cy - np.nanmin(top)), (H - 0.5 - cy) / (np.nanmax(bottom) - cy))
            valid_x = max(cx / (cx - np.nanmax(left)), (W - 0.5 - cx) / (np.nanmin(right) - cx))
            valid_y = max(cy / (cy - np.nanmax(top)), (H - 0.5 - cy) / (np.nanmin(bottom) - cy))
            scale_x = 1.0 / (all_x * blank_pixels + valid_x * (1.0 - blank_pixels))
            scale_y = 1.0 / (all_y * blank_pixels + valid_y * (1.0 - blank_pixels))
        scale_x = float(np.clip(np.nan_to_num(scale_x, nan=min_scale), min_scale, max_scale))
        scale_y = float(np.clip(np.nan_to_num(scale_y, nan=min_scale), min_scale, max_scale))
        new_w = int(max(1.0, scale_x * W))
        new_h = int(max(1.0, scale_y * H))
        cx = cx * new_w / W
        cy = cy * new_h / H

    if max_image_size > 0:
        s = min(max_image_size / new_w, max_image_size / new_h)
        if s < 1.0:
            # C++ std::round (halves away from zero), not Python's round-half-to-even.
            w2, h2 = int(np.floor(s * new_w + 0.5)), int(np.floor(s * new_h + 0.5))
            sx, sy = w2 / new_w, h2 / new_h
            new_w, new_h = w2, h2
            fx, fy, cx, cy = fx * sx, fy * sy, cx * sx, cy * sy
    return _pinhole(camera.id, new_w, new_h, fx, fy, cx, cy)


def _same_pinhole(a: Camera, b: Camera) -> bool:
    """Whether both cameras are undistorted with identical size and intrinsics."""
    if has_distortion(a) or has_distortion(b) or (a.width, a.height) != (b.width, b.height):
        return False
    return split_params(a.model, a.params)[:4] == split_params(b.model, b.params)[:4]


def _sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples ``[N, C]`` of ``image`` ``[H, W, C]`` at pixels ``uv`` ``[N, 2]``.

    Pixel centres are at ``j + 0.5``; a sample outside the pixel-centre grid
    ``[0.5, W - 0.5] x [0.5, H - 0.5]`` (or NaN) is 0.
    """
    H, W = image.shape[:2]
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    valid = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x = np.where(valid, x, 0.0)
    y = np.where(valid, y, 0.0)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(H - 2, 0))
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    dx = (x - x0)[:, None]
    dy = (y - y0)[:, None]
    top = image[y0, x0] * (1.0 - dx) + image[y0, x1] * dx
    bottom = image[y1, x0] * (1.0 - dx) + image[y1, x1] * dx
    out = top * (1.0 - dy) + bottom * dy
    out[~valid] = 0.0
    return out


def undistort_image(image: np.ndarray, camera: Camera, new_camera: Camera) -> np.ndarray:
    """Resample an image of ``camera`` into ``new_camera`` (usually :func:`undistorted_camera`).

    For each pixel centre of the new image: lift it with ``new_camera``, project the ray with
    ``camera`` (distortion included) and sample the source bilinearly; outside it, 0. When both
    cameras are undistorted with equal size and intrinsics the image is returned unchanged (copy).

    Args:
        image: ``[H, W, C]`` float32 image of ``camera`` (``H, W == camera.height, camera.width``).
        camera: the source (distorted) camera.
        new_camera: the target camera, ``[H', W']`` = its size.
    Returns:
        ``[H', W', C]`` float32.
    """
    image = np.asarray(image)
    if image.ndim != 3:
        raise ValueError(f"image must have shape [H, W, C], got {image.shape}")
    if image.shape[:2] != (camera.height, camera.width):
        raise InputError(
            f"image of size {image.shape[1]}x{image.shape[0]} does not match camera {camera.id} "
            f"({camera.width}x{camera.height})"
        )
    if _same_pinhole(camera, new_camera):
        return image.astype(np.float32, copy=True)
    Hn, Wn = int(new_camera.height), int(new_camera.width)
    out = np.zeros((Hn, Wn, image.shape[2]), dtype=np.float32)
    cols = np.arange(Wn, dtype=np.float64) + 0.5
    for r0 in range(0, Hn, _ROWS_PER_CHUNK):
        rows = np.arange(r0, min(r0 + _ROWS_PER_CHUNK, Hn), dtype=np.float64) + 0.5
        uu, vv = np.meshgrid(cols, rows)
        uv_new = np.stack([uu.ravel(), vv.ravel()], axis=1)
        uv_src = img_from_cam(camera, cam_from_img(new_camera, uv_new))
        out[r0 : r0 + len(rows)] = _sample_bilinear(image, uv_src).reshape(len(rows), Wn, -1)
    return out


def undistort_points(xy: np.ndarray, camera: Camera, new_camera: Camera) -> np.ndarray:
    """Map pixel observations of ``camera`` to pixels of ``new_camera``.

    Args:
        xy: ``[N, 2]`` pixel coordinates in the source image (corner convention).
        camera: the source (distorted) camera.
        new_camera: the target camera (usually :func:`undistorted_camera`).
    Returns:
        ``[N, 2]`` float64 pixel coordinates in the new image; NaN where the distortion has no
        inverse.
    """
    return img_from_cam(new_camera, cam_from_img(camera, xy))


def undistort_sparse_model(model: SparseModel, new_cameras: dict[int, Camera]) -> SparseModel:
    """A copy of ``model`` with the cameras replaced and every 2D observation undistorted.

    Args:
        model: the distorted model.
        new_cameras: camera id -> undistorted camera, for every camera the images use.
    Returns:
        A new ``SparseModel`` (points3D are shared copies, poses unchanged).
    """
    cameras = {cid: new_cameras.get(cid, cam) for cid, cam in model.cameras.items()}
    images = {}
    for iid, image in model.images.items():
        new_image = copy.deepcopy(image)
        if len(image.xys):
            new_image.xys = undistort_points(image.xys, model.cameras[image.camera_id], cameras[image.camera_id])
        images[iid] = new_image
    return SparseModel(cameras=cameras, images=images, points3D=copy.deepcopy(model.points3D))


def _camera_record(camera: Camera) -> dict:
    return {
        "model": camera.model,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(p) for p in np.asarray(camera.params, dtype=np.float64)],
    }


def _cache_is_valid(record_path: Path, key: dict, output: Path) -> bool:
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
        return record.get("key") == key and output.stat().st_size == record.get("output_size")
    except (OSError, ValueError, AttributeError):
        return False


def _write_png(path: Path, image: np.ndarray) -> None:
    data = np.clip(np.rint(np.asarray(image, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    if data.shape[2] == 1:
        data = data[:, :, 0]
    with atomic_open(path, "wb") as f:
        PILImage.fromarray(data).save(f, format="PNG")


def undistort_scene_images(
    model: SparseModel,
    image_dir: str | Path,
    workspace_dir: str | Path,
    options: UndistortOptions | None = None,
) -> tuple[dict[int, Camera], Path]:
    """Undistort every image of ``model`` into ``<workspace>/images/``, reusing cached outputs.

    Args:
        model: the sparse model; every camera used by an image must be perspective.
        image_dir: folder the model's image names are relative to.
        workspace_dir: workspace root (created if missing).
        options: camera sizing, :class:`UndistortOptions` (defaults: COLMAP's).
    Returns:
        ``(new_cameras, images_dir)``: camera id -> PINHOLE camera for every camera used by an
        image, and ``<workspace>/images``, where each image is stored under its model name.
    Raises:
        UnsupportedCameraError: a fisheye / equirectangular camera is used by an image.
        InputError: an image is missing, escapes ``image_dir``, or has the wrong size.
    """
    options = options or UndistortOptions()
    options.validate()
    workspace = Path(workspace_dir)
    images_dir = workspace / "images"
    cache_dir = workspace / "cache" / "undistort"
    images_dir.mkdir(parents=True, exist_ok=True)

    new_cameras: dict[int, Camera] = {}
    for image in model.images.values():
        if image.camera_id not in model.cameras:
            raise InputError(f"image {image.id} ({image.name}) refers to missing camera {image.camera_id}")
        if image.camera_id not in new_cameras:
            new_cameras[image.camera_id] = undistorted_camera(model.cameras[image.camera_id], **asdict(options))

    for image in model.images.values():
        camera, new_camera = model.cameras[image.camera_id], new_cameras[image.camera_id]
        src = Path(resolve_image_path(image_dir, image.name))
        dst = images_dir / image.name
        record_path = cache_dir / (image.name + ".json")
        stat = src.stat()
        copy_source = _same_pinhole(camera, new_camera)
        key = {
            "format": _CACHE_FORMAT,
            "method": "copy" if copy_source else "warp",
            "camera": _camera_record(camera),
            "new_camera": _camera_record(new_camera),
            "source": {"path": str(src.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns},
        }
        if dst.is_file() and _cache_is_valid(record_path, key, dst):
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        if copy_source:
            width, height = image_size(src)
            if (width, height) != (camera.width, camera.height):
                raise InputError(
                    f"{src}: image is {width}x{height} but camera {camera.id} is {camera.width}x{camera.height}"
                )
            with open(src, "rb") as fin, atomic_open(dst, "wb") as fout:
                shutil.copyfileobj(fin, fout)
        else:
            pixels = load_image(src)
            if pixels.shape[:2] != (camera.height, camera.width):
                raise InputError(
                    f"{src}: image is {pixels.shape[1]}x{pixels.shape[0]} but camera {camera.id} is "
                    f"{camera.width}x{camera.height}"
                )
            _write_png(dst, undistort_image(pixels, camera, new_camera))
        record_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(record_path, json.dumps({"key": key, "output_size": dst.stat().st_size}, indent=1))
    return new_cameras, images_dir
