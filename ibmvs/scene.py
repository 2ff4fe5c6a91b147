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
from ibmvs.io.colmap import CAMERA_MODELS, Camera, SparseModel, find_model_dir, read_model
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
    """``[M]`` int64 sorted, unique indices into :attr:`Scene.points` of the points this view
    observes (from the image's point3D ids and the points' tracks; each point once)."""
    num_points2D: int = 0
    """Number of 2D keypoints of the image in the model (with or without a 3D point)."""
    num_observations: int = 0
    """Number of 2D keypoints with a 3D point (a point seen twice counts twice; see ``point_indices``)."""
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
                    R=_rotation(img),
                    t=np.asarray(img.tvec, np.float64).reshape(3).copy(),
                    point_indices=np.array(sorted(observed[img.id]), np.int64),
                    num_points2D=int(len(img.point3D_ids)),
                    num_observations=int((np.asarray(img.point3D_ids).reshape(-1) >= 0).sum()),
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


def _rotation(img) -> np.ndarray:
    """``[3, 3]`` rotation of the (normalised) quaternion; NaN for a zero or non-finite one."""
    if not np.linalg.norm(img.qvec) > 0:
        return np.full((3, 3), np.nan)
    return np.asarray(img.rotation(), np.float64)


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
    """Paths of the model's cameras/images/points3D files, for the messages."""
    names = {"cameras": None, "images": None, "points3D": None}
    if sparse_dir is None:
        return names
    try:
        folder, ext = find_model_dir(sparse_dir)
    except InputError:
        return names
    return {k: str(folder / f"{k}{ext}") for k in names}


def _camera_problems(cam: Camera, file: str | None) -> list[Problem]:
    where = f"camera {cam.id} ({cam.model})"
    if cam.model not in CAMERA_MODELS:
        return [Problem("error", f"{where}: unknown camera model", file)]
    out = []

    def add(message):
        out.append(Problem("error", f"{where}: {message}", file))

    params = np.asarray(cam.params, np.float64).reshape(-1).tolist()
    names = CAMERA_MODELS[cam.model][1]
    if not is_perspective(cam.model):
        add(f"unsupported camera model {cam.model} (not a perspective model); "
            "undistort the images with `colmap image_undistorter` first")
    if len(params) != len(names):
        add(f"{len(params)} parameters, the model has {len(names)}")
    bad = [f"{n}={v}" for n, v in zip(names, params) if not math.isfinite(v)]
    if bad:
        add(f"non-finite parameters {', '.join(bad)}")
    if int(cam.width) <= 0 or int(cam.height) <= 0:
        add(f"invalid size {cam.width}x{cam.height}")
    focal = [(n, v) for n, v in zip(names, params) if n in ("f", "fx", "fy")]
    if any(math.isfinite(v) and v <= 0 for _, v in focal):
        add(f"focal length must be > 0, got {', '.join(f'{n}={v}' for n, v in focal)}")
    return out


def _image_file_problems(img, cam: Camera | None, image_dir: Path | None, file: str | None) -> list[Problem]:
    if image_dir is None:  # no folder to look in: only the name itself can be checked
        if _escapes(img.name):
            return [Problem("error", f"id {img.id}: image name escapes the image folder", file, img.name)]
        return []
    try:
        path = resolve_image_path(image_dir, img.name)
        if cam is None:
            return []
        w, h = image_size(path)
    except InputError as exc:  # missing, unreadable, or a name escaping the folder
        return [Problem("error", str(exc), None, img.name)]
    if (int(w), int(h)) != (int(cam.width), int(cam.height)):
        msg = f"image is {w}x{h}, its camera {cam.id} is {cam.width}x{cam.height}"
        return [Problem("error", msg, str(path), img.name)]
    return []


def validate(
    model: SparseModel, image_dir: str | Path | None = None, sparse_dir: str | Path | None = None
) -> list[Problem]:
    """Every problem of a sparse model (and of its images when ``image_dir`` is given).

    Errors: unsupported (non-perspective) camera models, non-positive sizes or focal lengths,
    NaN/inf camera parameters, poses or points, non-unit quaternions (``| |q| - 1 | > 1e-6``),
    images referring to a missing camera, image names escaping the image folder, images missing
    on disk, unreadable or of a size other than their camera's (read from the file header).
    Warnings: images without observed 3D points, observations of 3D points not in the model.

    Args:
        model: the sparse model.
        image_dir: image folder to check the images in (``None``: names are only checked lexically).
        sparse_dir: model folder, only used to name the files in the messages.
    Returns:
        The problems, in the order cameras, images, points.
    """
    files = _model_files(sparse_dir)
    problems: list[Problem] = []
    for cam in model.cameras.values():
        problems += _camera_problems(cam, files["cameras"])

    if not model.images:
        problems.append(Problem("error", "the model has no registered images", files["images"]))
    image_dir = Path(image_dir) if image_dir is not None else None
    point_ids = set(model.points3D)
    tracked_images = {int(i) for p in model.points3D.values() for i in np.asarray(p.image_ids).reshape(-1).tolist()}
    for img in model.images.values():

        def add(severity, message):
            problems.append(Problem(severity, f"id {img.id}: {message}", files["images"], img.name))

        q = np.asarray(img.qvec, np.float64).reshape(-1)
        t = np.asarray(img.tvec, np.float64).reshape(-1)
        norm = float(np.linalg.norm(q))
        if not np.isfinite(q).all() or not np.isfinite(t).all():
            add("error", f"non-finite pose q={q.tolist()} t={t.tolist()}")
        elif abs(norm - 1.0) > QUATERNION_NORM_TOL:
            add("error", f"quaternion norm {norm:.9g} is not 1 (tolerance {QUATERNION_NORM_TOL:g})")
        cam = model.cameras.get(img.camera_id)
        if cam is None:
            add("error", f"refers to camera {img.camera_id}, which is not in the model")
        pids = np.asarray(img.point3D_ids, np.int64).reshape(-1)
        unknown = sum(int(p) not in point_ids for p in pids[pids >= 0].tolist())
        if unknown == len(pids[pids >= 0]) and img.id not in tracked_images:
            add("warning", "no observed 3D points (its depth range must come from its neighbours)")
        if unknown:
            add("warning", f"{unknown} observations of 3D points that are not in the model")
        problems += _image_file_problems(img, cam, image_dir, files["images"])

    bad_points = [pid for pid, p in model.points3D.items() if not np.isfinite(np.asarray(p.xyz, np.float64)).all()]
    if bad_points:
        shown = ", ".join(str(p) for p in bad_points[:5]) + (" ..." if len(bad_points) > 5 else "")
        msg = f"{len(bad_points)} points with non-finite coordinates (ids {shown})"
        problems.append(Problem("error", msg, files["points3D"]))
    return problems
