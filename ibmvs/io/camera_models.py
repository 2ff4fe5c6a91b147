"""COLMAP's perspective camera models in float64 numpy: distortion, its exact inverse, pixel maps.

The models and their parameter orders are COLMAP's (``src/colmap/sensor/models.h``; the table is
``ibmvs.io.colmap.CAMERA_MODELS``). Points are in three frames:

* *normalized* (undistorted) image coordinates ``(X/Z, Y/Z)`` of a camera-frame point;
* *distorted* normalized coordinates, after the lens model;
* *pixels* ``(u, v)`` with COLMAP's convention: the upper-left image corner is ``(0, 0)``, the
  centre of pixel (row i, col j) is ``(j + 0.5, i + 0.5)``; ``u = fx * x_d + cx``.

Distortion of the supported models (``x, y`` normalized, ``r2 = x^2 + y^2``):

* ``SIMPLE_PINHOLE``, ``PINHOLE``: none.
* ``SIMPLE_RADIAL`` (k), ``RADIAL`` (k1, k2), ``OPENCV`` (k1, k2, p1, p2) and ``FULL_OPENCV``
  (k1, k2, p1, p2, k3, k4, k5, k6) are one family:
  ``R = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)``,
  ``x_d = x R + 2 p1 x y + p2 (r2 + 2 x^2)``, ``y_d = y R + 2 p2 x y + p1 (r2 + 2 y^2)``.
  Its inverse is Newton's method with the analytic Jacobian, started at the distorted point and
  with COLMAP's trust region (a step is at most ``max(0.1 |x|, 0.1)``), run until the step is
  below 1e-12 (at most 100 iterations); a point whose residual stays above 1e-9 has no inverse
  (it lies beyond the fold of a strong distortion) and comes out NaN.
* ``FOV`` (omega): ``x_d = x atan(2 r tan(omega / 2)) / (r omega)``, inverse in closed form
  ``x = x_d tan(r_d omega) / (2 r_d tan(omega / 2))``, evaluated with stable series near 0.
  (COLMAP's own small-omega branch, omega < 0.01, has the sign of its omega^2 terms flipped; we
  use the exact expansion, so the two differ there by O(omega^2 r^2).)
* ``SIMPLE_DIVISION``, ``DIVISION`` (k), Fitzgibbon's division model, both directions in closed
  form: ``x = x_d / (1 + k r_d^2)`` and ``x_d = x * 2 / (1 + sqrt(1 - 4 k r^2))``; NaN where the
  square root is imaginary, or where ``|k| r_d^2 >= 1`` (beyond the fold the inverse is not the
  inverse of the projection).

Fisheye models and ``EQUIRECTANGULAR`` are refused with :class:`UnsupportedCameraError`.
"""
from __future__ import annotations

import numpy as np

from ibmvs.errors import InputError, UnsupportedCameraError
from ibmvs.io.colmap import CAMERA_MODELS, Camera

#: Models whose image is a pinhole projection followed by a lens distortion of the image plane.
PERSPECTIVE_MODELS: tuple[str, ...] = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "FULL_OPENCV",
    "FOV",
    "SIMPLE_DIVISION",
    "DIVISION",
)

#: The radial/tangential family: model -> names of its extra parameters in FULL_OPENCV's terms.
_RADTAN_TERMS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": (),
    "PINHOLE": (),
    "SIMPLE_RADIAL": ("k1",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}

# Newton inversion (COLMAP's IterativeUndistortion uses 100 iterations and the same trust region).
_MAX_ITERATIONS = 100
_STEP_TOL = 1e-12  # stop when the Newton step is shorter than this (normalized units)
_RESIDUAL_TOL = 1e-9  # a point whose |distort(x) - x_d| stays above this has no inverse
_TRUST_RADIUS = 0.1  # a step is at most max(0.1 * |x|, 0.1), as in COLMAP

# Below these arguments atan(z)/z and tan(a)/a use their series (error < 1e-24).
_SERIES_EPS = 1e-4


def is_perspective(model: str) -> bool:
    """Whether ``model`` (a COLMAP model name) is one of :data:`PERSPECTIVE_MODELS`."""
    return model in PERSPECTIVE_MODELS


def check_supported(camera: Camera, source: str | None = None) -> None:
    """Raise :class:`UnsupportedCameraError` unless ``camera`` has a perspective model.

    Also checks that ``camera.params`` has the model's number of finite values.

    Args:
        camera: the camera to check.
        source: optional file the camera comes from; it prefixes the message.
    """
    prefix = f"{source}: " if source else ""
    if not is_perspective(camera.model):
        raise UnsupportedCameraError(
            f"{prefix}camera {camera.id} uses the {camera.model} camera model, which ibmvs does not "
            f"support (supported: {', '.join(PERSPECTIVE_MODELS)}); undistort the images with "
            f"`colmap image_undistorter` first and use its output"
        )
    _check_params(camera.model, camera.params, f"{prefix}camera {camera.id}")


def _check_params(model: str, params, what: str) -> np.ndarray:
    """``params`` as a float64 vector of the model's length; raises InputError otherwise."""
    if not is_perspective(model):
        raise UnsupportedCameraError(f"{what}: unsupported camera model {model}")
    p = np.asarray(params, dtype=np.float64).reshape(-1)
    expected = len(CAMERA_MODELS[model][1])
    if p.size != expected:
        raise InputError(f"{what}: model {model} takes {expected} parameters, got {p.size}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{what}: non-finite camera parameters {p.tolist()}")
    return p


def split_params(model: str, params) -> tuple[float, float, float, float, np.ndarray]:
    """Split a parameter vector into ``(fx, fy, cx, cy, extra)``.

    Single-focal models (``f, cx, cy, ...``) give ``fx = fy = f``. ``extra`` are the distortion
    parameters in the model's order (``[E]`` float64, possibly empty).
    """
    p = _check_params(model, params, f"model {model}")
    names = CAMERA_MODELS[model][1]
    if names[0] == "f":
        return float(p[0]), float(p[0]), float(p[1]), float(p[2]), p[3:].copy()
    return float(p[0]), float(p[1]), float(p[2]), float(p[3]), p[4:].copy()


def distortion_params(camera: Camera) -> np.ndarray:
    """The distortion ("extra") parameters of a perspective camera, ``[E]`` float64."""
    check_supported(camera)
    return split_params(camera.model, camera.params)[4]


def has_distortion(camera: Camera, tol: float = 1e-8) -> bool:
    """Whether the camera differs from a pinhole camera.

    Like ``colmap image_undistorter`` (``Camera::IsUndistorted``), a perspective camera whose
    distortion parameters are all at most ``tol`` in magnitude counts as undistorted. Fisheye and
    equirectangular models always count as distorted (their projection is not a pinhole one, even
    with zero distortion parameters).
    """
    if not is_perspective(camera.model):
        return True
    return bool(np.any(np.abs(distortion_params(camera)) > tol))


def _as_points(xy, name: str) -> np.ndarray:
    a = np.asarray(xy, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape [N, 2], got {a.shape}")
    return a


# ----------------------------------------------------------------------------------------------
# Radial / tangential family


def _radtan_coeffs(model: str, extra: np.ndarray) -> tuple[float, ...]:
    """``(k1, k2, k3, k4, k5, k6, p1, p2)`` of a model of the radial/tangential family."""
    c = dict(zip(_RADTAN_TERMS[model], (float(e) for e in extra)))
    return tuple(c.get(n, 0.0) for n in ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2"))


def _radtan(x: np.ndarray, y: np.ndarray, c: tuple[float, ...], jacobian: bool):
    """Distorted ``(x_d, y_d)`` and, if asked, the Jacobian entries ``(j00, j01, j10, j11)``."""
    k1, k2, k3, k4, k5, k6, p1, p2 = c
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
    if not jacobian:
        return xd, yd, None
    # dR/d(r2) by the quotient rule.
    dnum = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    dden = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
    dradial = (dnum * den - num * dden) / (den * den)
    j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    j10 = 2.0 * x * y * dradial + 2.0 * p2 * y + 2.0 * p1 * x
    j11 = radial + 2.0 * y * y * dradial + 2.0 * p2 * x + 6.0 * p1 * y
    return xd, yd, (j00, j01, j10, j11)


def _radtan_inverse(xyd: np.ndarray, c: tuple[float, ...]) -> np.ndarray:
    """Newton inversion of :func:`_radtan`, vectorised over points; NaN where it has no inverse."""
    target = xyd
    x = xyd.copy()
    active = np.all(np.isfinite(x), axis=1)
    for _ in range(_MAX_ITERATIONS):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        xi, yi = x[idx, 0], x[idx, 1]
        xd, yd, (j00, j01, j10, j11) = _radtan(xi, yi, c, jacobian=True)
        rx, ry = xd - target[idx, 0], yd - target[idx, 1]
        det = j00 * j11 - j01 * j10
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (j11 * rx - j01 * ry) / det
            sy = (j00 * ry - j10 * rx) / det
        # Trust region: |step| <= max(0.1 |x|, 0.1).
        radius = np.maximum(_TRUST_RADIUS * np.hypot(xi, yi), _TRUST_RADIUS)
        norm = np.hypot(sx, sy)
        shrink = np.where(norm > radius, radius / np.where(norm > 0, norm, 1.0), 1.0)
        sx, sy = sx * shrink, sy * shrink
        bad = ~(np.isfinite(sx) & np.isfinite(sy))
        x[idx, 0] = xi - np.where(bad, 0.0, sx)
        x[idx, 1] = yi - np.where(bad, 0.0, sy)
        done = bad | (np.hypot(sx, sy) < _STEP_TOL)
        active[idx[done]] = False
    xd, yd, _ = _radtan(x[:, 0], x[:, 1], c, jacobian=False)
    residual = np.hypot(xd - target[:, 0], yd - target[:, 1])
    ok = residual <= _RESIDUAL_TOL * np.maximum(1.0, np.hypot(target[:, 0], target[:, 1]))
    x[~ok] = np.nan
    return x


# ----------------------------------------------------------------------------------------------
# FOV and division models


def _atan_ratio(z: np.ndarray) -> np.ndarray:
    """``atan(z) / z``, 1 at 0."""
    small = np.abs(z) < _SERIES_EPS
    zs = np.where(small, 1.0, z)
    z2 = z * z
    return np.where(small, 1.0 - z2 / 3.0 + z2 * z2 / 5.0, np.arctan(zs) / zs)


def _tan_ratio(a: np.ndarray | float) -> np.ndarray:
    """``tan(a) / a``, 1 at 0."""
    a = np.asarray(a, dtype=np.float64)
    small = np.abs(a) < _SERIES_EPS
    as_ = np.where(small, 1.0, a)
    a2 = a * a
    return np.where(small, 1.0 + a2 / 3.0 + 2.0 * a2 * a2 / 15.0, np.tan(as_) / as_)


def _fov_distort(xy: np.ndarray, omega: float) -> np.ndarray:
    # factor = atan(2 r tan(w/2)) / (r w) = atan_ratio(2 r tan(w/2)) * tan_ratio(w/2)
    r = np.hypot(xy[:, 0], xy[:, 1])
    factor = _atan_ratio(2.0 * r * np.tan(omega / 2.0)) * _tan_ratio(omega / 2.0)
    return xy * factor[:, None]


def _fov_undistort(xyd: np.ndarray, omega: float) -> np.ndarray:
    # factor = tan(r_d w) / (2 r_d tan(w/2)) = tan_ratio(r_d w) / tan_ratio(w/2), for r_d |w| < pi/2
    rd = np.hypot(xyd[:, 0], xyd[:, 1])
    factor = _tan_ratio(rd * omega) / _tan_ratio(omega / 2.0)
    out = xyd * factor[:, None]
    out[~(rd * abs(omega) < np.pi / 2)] = np.nan
    return out


def _division_distort(xy: np.ndarray, k: float) -> np.ndarray:
    # x_d = x * 2 / (1 + sqrt(1 - 4 k r^2)): the root of k r^2 s^2 - s + 1 = 0 that is 1 at k = 0.
    disc = 1.0 - 4.0 * k * (xy[:, 0] ** 2 + xy[:, 1] ** 2)
    with np.errstate(invalid="ignore"):
        scale = 2.0 / (1.0 + np.sqrt(disc))
    scale[~(disc >= 0)] = np.nan
    return xy * scale[:, None]


def _division_undistort(xyd: np.ndarray, k: float) -> np.ndarray:
    # x = x_d / (1 + k r_d^2), invertible (and the inverse of the projection) while |k| r_d^2 < 1.
    kr2 = k * (xyd[:, 0] ** 2 + xyd[:, 1] ** 2)
    out = xyd / (1.0 + kr2)[:, None]
    out[~(np.abs(kr2) < 1.0)] = np.nan
    return out


# ----------------------------------------------------------------------------------------------
# Public maps


def distort_normalized(model: str, params, xy) -> np.ndarray:
    """Apply the lens distortion: undistorted normalized coordinates -> distorted ones.

    Args:
        model: a COLMAP model name of :data:`PERSPECTIVE_MODELS`.
        params: the camera's full parameter vector in COLMAP's order, ``[P]``.
        xy: ``[N, 2]`` undistorted normalized coordinates ``(X/Z, Y/Z)``.
    Returns:
        ``[N, 2]`` float64 distorted normalized coordinates; NaN where the model cannot project.
    """
    xy = _as_points(xy, "xy")
    extra = split_params(model, params)[4]
    if model in _RADTAN_TERMS:
        if extra.size == 0 or not np.any(extra):
            return xy.copy()
        xd, yd, _ = _radtan(xy[:, 0], xy[:, 1], _radtan_coeffs(model, extra), jacobian=False)
        return np.stack([xd, yd], axis=1)
    if model == "FOV":
        return _fov_distort(xy, float(extra[0]))
    return _division_distort(xy, float(extra[0]))  # SIMPLE_DIVISION, DIVISION


def undistort_normalized(model: str, params, xy_distorted) -> np.ndarray:
    """Exact inverse of :func:`distort_normalized` (iterative for the radial/tangential family).

    Args:
        model: a COLMAP model name of :data:`PERSPECTIVE_MODELS`.
        params: the camera's full parameter vector in COLMAP's order, ``[P]``.
        xy_distorted: ``[N, 2]`` distorted normalized coordinates.
    Returns:
        ``[N, 2]`` float64 undistorted normalized coordinates, with
        ``|distort_normalized(result) - xy_distorted| <= 1e-9``; NaN where there is no inverse.
    """
    xyd = _as_points(xy_distorted, "xy_distorted")
    extra = split_params(model, params)[4]
    if model in _RADTAN_TERMS:
        if extra.size == 0 or not np.any(extra):
            return xyd.copy()
        return _radtan_inverse(xyd, _radtan_coeffs(model, extra))
    if model == "FOV":
        return _fov_undistort(xyd, float(extra[0]))
    return _division_undistort(xyd, float(extra[0]))


def img_from_cam(camera: Camera, xy) -> np.ndarray:
    """Project undistorted normalized coordinates to pixels (COLMAP's ``ImgFromCam``).

    Args:
        camera: a perspective camera.
        xy: ``[N, 2]`` normalized coordinates ``(X/Z, Y/Z)`` of points in front of the camera.
    Returns:
        ``[N, 2]`` pixel coordinates ``(u, v)``, corner convention; NaN where projection fails.
    """
    check_supported(camera)
    fx, fy, cx, cy, _ = split_params(camera.model, camera.params)
    xyd = distort_normalized(camera.model, camera.params, xy)
    return np.stack([fx * xyd[:, 0] + cx, fy * xyd[:, 1] + cy], axis=1)


def cam_from_img(camera: Camera, uv) -> np.ndarray:
    """Lift pixels to undistorted normalized coordinates (COLMAP's ``CamFromImg``).

    Args:
        camera: a perspective camera.
        uv: ``[N, 2]`` pixel coordinates, corner convention (pixel centres at ``j + 0.5``).
    Returns:
        ``[N, 2]`` normalized coordinates ``(X/Z, Y/Z)`` of the pixels' rays; NaN where the
        distortion cannot be inverted.
    """
    check_supported(camera)
    uv = _as_points(uv, "uv")
    fx, fy, cx, cy, _ = split_params(camera.model, camera.params)
    xyd = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], axis=1)
    return undistort_normalized(camera.model, camera.params, xyd)


# COLMAP's older names for the same maps ("world" there means the normalized image plane).
world_to_image = img_from_cam
image_to_world = cam_from_img
