"""A calibrated scene: the registered views of a COLMAP sparse model, their cameras and sparse points.

:meth:`Scene.load` reads a model with :func:`ibmvs.io.colmap.read_model` and checks it with
:func:`validate`, which lists *every* problem it finds (missing images, wrong image sizes, NaN/inf
values, non-unit quaternions, unsupported cameras, names escaping the image folder, ...).

Distortion is never dropped: a view whose camera is a distorted perspective model keeps that
camera and has ``needs_undistortion = True``; its ``K`` is the pinhole part of the model, which
describes the image only after undistortion (:mod:`ibmvs.io.undistort`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from ibmvs.errors import InputError
from ibmvs.io.camera_models import has_distortion, is_perspective, split_params
from ibmvs.io.colmap import CAMERA_MODELS, Camera, SparseModel, read_model
from ibmvs.io.images import image_size, resolve_image_path

#: Allowed deviation of a quaternion's norm from 1 (COLMAP normalises; we report it).
QUATERNION_NORM_TOL = 1e-6


@dataclass
class Problem:
    """One finding of :func:`validate`."""

    severity: str
    """``"error"`` (the scene cannot be used as is) or ``"warning"``."""
    message: str
    """One line describing the problem."""
    file: str | None = None
    """The file concerned (model file or image file), if any."""
    image: str | None = None
    """The image name concerned, if any."""

    def __str__(self) -> str:
        where = ": ".join(x for x in (self.file, f"image {self.image!r}" if self.image else None) if x)
        return f"{self.severity}: {where + ': ' if where else ''}{self.message}"

    def as_dict(self) -> dict:
        return {"severity": self.severity, "file": self.file, "image": self.image, "message": self.message}


def pinhole_matrix(camera: Camera) -> np.ndarray:
    """``[3, 3]`` float64 ``K`` from the focal length(s) and principal point of ``camera``.

    For a distorted model this is its pinhole part. Raises :class:`InputError` for unsupported
    models or invalid parameters.
    """
    fx, fy, cx, cy, _ = split_params(camera.model, camera.params)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass
class View:
    """One registered image with its camera and pose (cam_from_world ``X_cam = R X + t``)."""

    image_id: int
    """COLMAP image id."""
    name: str
    """Image name as in the model (relative to the image folder)."""
    image_path: Path | None
    """Resolved image file, or ``None`` when no image folder is known."""
    camera: Camera
    """The COLMAP camera (distortion included)."""
    width: int
    """Image width in pixels (the camera's)."""
    height: int
    """Image height in pixels (the camera's)."""
    K: np.ndarray
    """``[3, 3]`` float64 intrinsics, COLMAP pixel convention (pinhole part if distorted)."""
    R: np.ndarray
    """``[3, 3]`` float64 rotation (from the normalised quaternion)."""
    t: np.ndarray
    """``[3]`` float64 translation."""
    point_indices: np.ndarray
    """``[M]`` int64 sorted indices into :attr:`Scene.points` of the points this view observes."""
    num_points2D: int = 0
    """Number of 2D keypoints of the image in the model (with or without a 3D point)."""
    needs_undistortion: bool = False
    """True for a perspective camera with non-zero distortion: undistort before using ``K``."""

    @property
    def center(self) -> np.ndarray:
        """``[3]`` camera centre ``-R^T t``."""
        return -self.R.T @ self.t


@dataclass
class Scene:
    """The registered views (model order), sparse points and the problems found on loading."""

    views: list[View]
    """Registered images in model (file) order."""
    points: np.ndarray
    """``[P, 3]`` float64 sparse points."""
    point_ids: np.ndarray
    """``[P]`` int64 COLMAP ids of :attr:`points`."""
    model: SparseModel
    """The model as read."""
    sparse_dir: Path | None = None
    """Folder the model was read from."""
    image_dir: Path | None = None
    """Image folder, if known."""
    problems: list[Problem] = field(default_factory=list)
    """Everything :func:`validate` found (errors and warnings)."""

    @property
    def needs_undistortion(self) -> bool:
        """True when any view's camera is distorted."""
        return any(v.needs_undistortion for v in self.views)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @classmethod
    def from_model(
        cls,
        model: SparseModel,
        image_dir: str | Path | None = None,
        sparse_dir: str | Path | None = None,
        check_images: bool = True,
        strict: bool = True,
    ) -> "Scene":
        """Build a scene from a model in memory; see :meth:`load` for the arguments."""
        image_dir = Path(image_dir) if image_dir is not None else None
        if image_dir is not None and check_images and not image_dir.is_dir():
            raise InputError(f"{image_dir}: image folder not found")
        problems = validate(model, image_dir if check_images else None, sparse_dir=sparse_dir)
        if image_dir is None and check_images:
            problems.append(Problem("warning", "no image folder given or found; images were not checked"))
        errors = [p for p in problems if p.severity == "error"]
        if strict and errors:
            more = f" (and {len(errors) - 1} more errors; `ibmvs inspect` lists them)" if len(errors) > 1 else ""
            first = str(errors[0])[len("error: "):]
            raise InputError(first + more)
        return cls._build(model, image_dir, sparse_dir, problems)

    @classmethod
    def load(
        cls,
        sparse_dir: str | Path,
        image_dir: str | Path | None = None,
        check_images: bool = True,
        strict: bool = True,
    ) -> "Scene":
        """Read and validate a COLMAP sparse model (``sparse/`` or ``sparse/0/``, ``.bin`` or ``.txt``).

        Args:
            sparse_dir: the model folder.
            image_dir: the image folder; default: an ``images/`` folder beside ``sparse_dir`` or
                beside its parent, if one exists.
            check_images: check that the images exist with the camera's size (header only).
            strict: raise :class:`InputError` with the first error (one line) when validation
                finds any error; otherwise keep going and leave everything in ``scene.problems``.
        Raises:
            InputError / FormatError: unreadable model, or (``strict``) an invalid scene.
        """
        sparse_dir = Path(sparse_dir)
        if not sparse_dir.is_dir():
            raise InputError(f"{sparse_dir}: sparse model folder not found")
        model = read_model(sparse_dir)
        if image_dir is None and check_images:
            image_dir = find_image_dir(sparse_dir)
        return cls.from_model(model, image_dir, sparse_dir, check_images=check_images, strict=strict)

    @classmethod
    def _build(cls, model: SparseModel, image_dir, sparse_dir, problems) -> "Scene":
        point_ids = np.fromiter(model.points3D.keys(), np.int64, len(model.points3D))
        points = np.array([np.asarray(p.xyz, np.float64).reshape(3) for p in model.points3D.values()]).reshape(-1, 3)
        id_to_index = {int(pid): k for k, pid in enumerate(point_ids)}
        observed: dict[int, set[int]] = {iid: set() for iid in model.images}
        for k, p in enumerate(model.points3D.values()):
            for iid in np.asarray(p.image_ids).reshape(-1).tolist():
                if iid in observed:
                    observed[iid].add(k)
        views = []
        for img in model.images.values():
            for pid in np.asarray(img.point3D_ids).reshape(-1).tolist():
                k = id_to_index.get(int(pid))
                if k is not None:
                    observed[img.id].add(k)
            cam = model.cameras.get(img.camera_id)
            if cam is None:  # reported by validate; such a view cannot be used
                continue
            views.append(
                View(
                    image_id=img.id,
                    name=img.name,
                    image_path=_image_path(image_dir, img.name),
                    camera=cam,
                    width=int(cam.width),
                    height=int(cam.height),
                    K=_safe_K(cam),
                    R=np.asarray(img.rotation(), np.float64) if np.linalg.norm(img.qvec) > 0 else np.full((3, 3), np.nan),
                    t=np.asarray(img.tvec, np.float64).reshape(3).copy(),
                    point_indices=np.array(sorted(observed[img.id]), np.int64),
                    num_points2D=int(len(img.point3D_ids)),
                    needs_undistortion=_needs_undistortion(cam),
                )
            )
        return cls(views, points, point_ids, model, Path(sparse_dir) if sparse_dir else None, image_dir, problems)


def find_image_dir(sparse_dir: str | Path) -> Path | None:
    """``images/`` beside ``sparse_dir`` or beside its parent (for ``sparse/0``), if it exists."""
    sparse_dir = Path(sparse_dir)
    for base in (sparse_dir.parent, sparse_dir.parent.parent):
        candidate = base / "images"
        if candidate.is_dir():
            return candidate
    return None


def _image_path(image_dir: Path | None, name: str) -> Path | None:
    if image_dir is None:
        return None
    try:
        return resolve_image_path(image_dir, name)
    except InputError:  # reported by validate
        return None


def _safe_K(cam: Camera) -> np.ndarray:
    try:
        return pinhole_matrix(cam)
    except InputError:  # reported by validate (unsupported model)
        return np.full((3, 3), np.nan)


def _needs_undistortion(cam: Camera) -> bool:
    try:
        return bool(is_perspective(cam.model) and has_distortion(cam))
    except InputError:  # invalid parameters (reported by validate): assume the model's distortion
        return cam.model not in ("SIMPLE_PINHOLE", "PINHOLE")


def _escapes(name: str) -> bool:
    """Lexical check: an absolute name or one with a ``..`` component leaves the image folder."""
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).is_absolute() or PureWindowsPath(name).drive:
        return True
    return ".." in PurePosixPath(name.replace("\\", "/")).parts


def _model_files(sparse_dir: str | Path | None) -> dict[str, str | None]:
    """Names of the model's cameras/images/points3D files, for the messages."""
    names = {"cameras": None, "images": None, "points3D": None}
    if sparse_dir is None:
        return names
    d = Path(sparse_dir)
    if not (d / "cameras.bin").exists() and not (d / "cameras.txt").exists() and (d / "0").is_dir():
        d = d / "0"
    ext = ".bin" if all((d / f"{k}.bin").exists() for k in names) else ".txt"
    return {k: str(d / f"{k}{ext}") for k in names}


def validate(model: SparseModel, image_dir: str | Path | None = None, sparse_dir: str | Path | None = None) -> list[Problem]:
    """Every problem of a sparse model (and of its images when ``image_dir`` is given).

    Errors: unsupported (non-perspective) camera models, non-positive sizes or focal lengths,
    NaN/inf camera parameters, poses or points, non-unit quaternions (``| |q| - 1 | > 1e-6``),
    images referring to a missing camera, image names escaping the image folder, images missing
    on disk, unreadable or of a size other than their camera's. Warnings: images without
    observed 3D points, observations of unknown 3D points.

    Args:
        model: the sparse model.
        image_dir: image folder to check the images in (``None``: names are only checked lexically).
        sparse_dir: model folder, only used to name the files in the messages.
    Returns:
        The problems, in the order cameras, images, points.
    """
    files = _model_files(sparse_dir)
    problems: list[Problem] = []

    def add(severity, message, file=None, image=None):
        problems.append(Problem(severity, message, file, image))

    for cam in model.cameras.values():
        where = f"camera {cam.id} ({cam.model})"
        params = np.asarray(cam.params, np.float64).reshape(-1)
        names = CAMERA_MODELS.get(cam.model, (None, ()))[1]
        if cam.model not in CAMERA_MODELS:
            add("error", f"{where}: unknown camera model", files["cameras"])
            continue
        if not is_perspective(cam.model):
            add("error", f"{where}: unsupported camera model {cam.model} (not a perspective model); "
                "undistort the images with `colmap image_undistorter` first", files["cameras"])
        if len(params) != len(names):
            add("error", f"{where}: {len(params)} parameters, the model has {len(names)}", files["cameras"])
        bad = [f"{n}={v}" for n, v in zip(names, params.tolist()) if not math.isfinite(v)]
        if bad:
            add("error", f"{where}: non-finite parameters {', '.join(bad)}", files["cameras"])
        if int(cam.width) <= 0 or int(cam.height) <= 0:
            add("error", f"{where}: invalid size {cam.width}x{cam.height}", files["cameras"])
        focal = [(n, v) for n, v in zip(names, params.tolist()) if n in ("f", "fx", "fy")]
        if any(math.isfinite(v) and v <= 0 for _, v in focal):
            add("error", f"{where}: focal length must be > 0, got {', '.join(f'{n}={v}' for n, v in focal)}", files["cameras"])

    if not model.images:
        add("error", "the model has no registered images", files["images"])
    image_dir = Path(image_dir) if image_dir is not None else None
    point_ids = set(model.points3D)
    tracked_images = {int(i) for p in model.points3D.values() for i in np.asarray(p.image_ids).reshape(-1).tolist()}
    for img in model.images.values():
        where = f"image {img.id}"
        q = np.asarray(img.qvec, np.float64).reshape(-1)
        t = np.asarray(img.tvec, np.float64).reshape(-1)
        if not np.isfinite(q).all() or not np.isfinite(t).all():
            add("error", f"{where}: non-finite pose q={q.tolist()} t={t.tolist()}", files["images"], img.name)
        elif abs(float(np.linalg.norm(q)) - 1.0) > QUATERNION_NORM_TOL:
            add("error", f"{where}: quaternion norm {np.linalg.norm(q):.9g} is not 1 (tolerance {QUATERNION_NORM_TOL:g})", files["images"], img.name)
        cam = model.cameras.get(img.camera_id)
        if cam is None:
            add("error", f"{where}: refers to camera {img.camera_id}, which is not in the model", files["images"], img.name)
        pids = np.asarray(img.point3D_ids, np.int64).reshape(-1)
        pids = pids[pids >= 0]
        known = [int(p) in point_ids for p in pids.tolist()]
        if not any(known) and img.id not in tracked_images:
            add("warning", f"{where}: no observed 3D points (its depth range must come from its neighbours)", files["images"], img.name)
        if len(known) - sum(known):
            add("warning", f"{where}: {len(known) - sum(known)} observations of 3D points that are not in the model", files["images"], img.name)
        # image file
        if image_dir is None:
            if _escapes(img.name):
                add("error", f"{where}: image name escapes the image folder", files["images"], img.name)
            continue
        try:
            path = resolve_image_path(image_dir, img.name)
        except InputError as exc:
            add("error", str(exc), None, img.name)
            continue
        if cam is None:
            continue
        try:
            w, h = image_size(path)
        except InputError as exc:
            add("error", str(exc), None, img.name)
            continue
        if (int(w), int(h)) != (int(cam.width), int(cam.height)):
            add("error", f"{path}: image is {w}x{h}, its camera {cam.id} is {cam.width}x{cam.height}", None, img.name)

    bad_points = [pid for pid, p in model.points3D.items() if not np.isfinite(np.asarray(p.xyz, np.float64)).all()]
    if bad_points:
        shown = ", ".join(str(p) for p in bad_points[:5]) + (" ..." if len(bad_points) > 5 else "")
        add("error", f"{len(bad_points)} points with non-finite coordinates (ids {shown})", files["points3D"])
    return problems
