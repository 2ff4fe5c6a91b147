"""Camera models and undistortion to PINHOLE, checked against analytic formulas, projections and pycolmap."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image as PILImage

from ibmvs.errors import InputError, UnsupportedCameraError
from ibmvs.io import camera_models as cm
from ibmvs.io.colmap import CAMERA_MODELS, Camera, Image, SparseModel, read_model
from ibmvs.io.images import load_image
from ibmvs.io.undistort import (
    UndistortOptions,
    undistort_image,
    undistort_points,
    undistort_sparse_model,
    undistorted_camera,
    undistort_scene_images,
)

W, H = 64, 48
UNSUPPORTED = [m for m in CAMERA_MODELS if m not in cm.PERSPECTIVE_MODELS]


def _random_params(model: str, seed: int, width: int = W, height: int = H) -> np.ndarray:
    """Realistic intrinsics (f ~ 0.8 width) and distortion for ``model``."""
    rng = np.random.default_rng(seed)
    fx, fy = rng.uniform(0.7, 0.86, 2) * width
    cx, cy = width / 2 + rng.uniform(-2, 2), height / 2 + rng.uniform(-2, 2)
    k1, k2 = rng.uniform(-0.15, 0.1), rng.uniform(-0.03, 0.03)
    p1, p2 = rng.uniform(-2e-3, 2e-3, 2)
    small = rng.uniform(-0.01, 0.01, 4)
    table = {
        "SIMPLE_PINHOLE": [fx, cx, cy],
        "PINHOLE": [fx, fy, cx, cy],
        "SIMPLE_RADIAL": [fx, cx, cy, k1],
        "RADIAL": [fx, cx, cy, k1, k2],
        "OPENCV": [fx, fy, cx, cy, k1, k2, p1, p2],
        "FULL_OPENCV": [fx, fy, cx, cy, k1, k2, p1, p2, *small],
        "FOV": [fx, fy, cx, cy, rng.uniform(0.2, 0.8)],
        "SIMPLE_DIVISION": [fx, cx, cy, rng.uniform(-0.15, 0.15)],
        "DIVISION": [fx, fy, cx, cy, rng.uniform(-0.15, 0.15)],
    }
    return np.array(table[model], dtype=np.float64)


def _camera(model: str, seed: int = 0, width: int = W, height: int = H) -> Camera:
    return Camera(7, model, width, height, _random_params(model, seed, width, height))


def _grid(n: int = 21, extent: float = 0.6) -> np.ndarray:
    g = np.linspace(-extent, extent, n)
    return np.stack(np.meshgrid(g, g * 0.75), axis=-1).reshape(-1, 2)


# ----------------------------------------------------------------------------------------------
# Camera models


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("model", cm.PERSPECTIVE_MODELS)
def test_distort_undistort_round_trip(model, seed):
    params = _random_params(model, seed)
    xy = _grid()
    xyd = cm.distort_normalized(model, params, xy)
    assert np.all(np.isfinite(xyd))
    assert np.abs(cm.undistort_normalized(model, params, xyd) - xy).max() < 1e-9
    assert np.abs(cm.distort_normalized(model, params, cm.undistort_normalized(model, params, xy)) - xy).max() < 1e-9


def test_distortion_formulas_by_hand():
    """Each model family against its formula written out independently (float64, per point)."""
    x, y = 0.31, -0.22
    r2 = x * x + y * y
    got = lambda model, params: cm.distort_normalized(model, params, [[x, y]])[0]  # noqa: E731

    expect = [x * (1 - 0.1 * r2), y * (1 - 0.1 * r2)]
    np.testing.assert_allclose(got("SIMPLE_RADIAL", [1, 0, 0, -0.1]), expect, atol=1e-15)
    k1, k2, p1, p2 = -0.1, 0.02, 1e-3, -2e-3
    radial = 1 + k1 * r2 + k2 * r2**2
    expect = [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)]
    np.testing.assert_allclose(got("OPENCV", [1, 1, 0, 0, k1, k2, p1, p2]), expect, atol=1e-15)
    k3, k4, k5, k6 = 0.003, 0.01, 0.002, 0.001
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    expect = [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)]
    np.testing.assert_allclose(got("FULL_OPENCV", [1, 1, 0, 0, k1, k2, p1, p2, k3, k4, k5, k6]), expect, atol=1e-15)
    for omega in (0.5, 1e-3):  # also below COLMAP's small-omega branch (omega < 0.01)
        r = np.sqrt(r2)
        factor = np.arctan(2 * r * np.tan(omega / 2)) / (r * omega)
        np.testing.assert_allclose(got("FOV", [1, 1, 0, 0, omega]), [x * factor, y * factor], atol=1e-14)
    # Division: the distorted point x_d satisfies x = x_d / (1 + k |x_d|^2).
    k = 0.12
    xd = got("DIVISION", [1, 1, 0, 0, k])
    np.testing.assert_allclose(xd / (1 + k * (xd @ xd)), [x, y], atol=1e-15)


def test_newton_jacobian_matches_finite_differences():
    coeffs = (-0.1, 0.02, 0.003, 0.01, 0.002, 0.001, 1e-3, -2e-3)  # k1..k6, p1, p2
    x, y, eps = np.array([0.31, -0.4]), np.array([-0.22, 0.5]), 1e-6
    _, _, jac = cm._radtan(x, y, coeffs, jacobian=True)
    def f(a, b):
        return np.stack(cm._radtan(a, b, coeffs, jacobian=False)[:2])

    dx = (f(x + eps, y) - f(x - eps, y)) / (2 * eps)  # [2 outputs, N]
    dy = (f(x, y + eps) - f(x, y - eps)) / (2 * eps)
    np.testing.assert_allclose(np.stack(jac), np.stack([dx[0], dy[0], dx[1], dy[1]]), atol=1e-8)


def test_pixel_maps_use_focal_and_principal_point():
    cam = Camera(1, "SIMPLE_RADIAL", 100, 80, np.array([200.0, 51.0, 39.0, 0.05]))
    xy = np.array([[0.1, -0.2], [0.0, 0.0]])
    r2 = 0.05
    np.testing.assert_allclose(
        cm.img_from_cam(cam, xy), [[200 * 0.1 * (1 + 0.05 * r2) + 51, 200 * -0.2 * (1 + 0.05 * r2) + 39], [51, 39]]
    )
    np.testing.assert_allclose(cm.cam_from_img(cam, cm.img_from_cam(cam, xy)), xy, atol=1e-12)
    assert cm.world_to_image is cm.img_from_cam and cm.image_to_world is cm.cam_from_img


def test_inverse_beyond_the_fold_is_nan():
    # r_d = r (1 - 0.5 r^2) peaks at r_d = 0.544: larger distorted radii have no inverse.
    out = cm.undistort_normalized("SIMPLE_RADIAL", [1, 0, 0, -0.5], [[0.3, 0.0], [0.7, 0.0]])
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()


def test_has_distortion_threshold():
    assert not cm.has_distortion(Camera(1, "OPENCV", W, H, np.array([50, 50, 32, 24, 1e-9, -1e-9, 0, 0.0])))
    assert cm.has_distortion(Camera(1, "OPENCV", W, H, np.array([50, 50, 32, 24, 0, 0, 0, 1e-7])))
    assert not cm.has_distortion(Camera(1, "PINHOLE", W, H, np.array([50, 50, 32, 24.0])))
    assert cm.has_distortion(Camera(1, "SIMPLE_FISHEYE", W, H, np.array([50, 32, 24.0])))


def test_wrong_parameter_count_is_input_error():
    with pytest.raises(InputError, match="SIMPLE_RADIAL takes 4 parameters, got 3"):
        cm.check_supported(Camera(3, "SIMPLE_RADIAL", W, H, np.array([50, 32, 24.0])))


# ----------------------------------------------------------------------------------------------
# Undistorted camera, points and images


@pytest.mark.parametrize("model", cm.PERSPECTIVE_MODELS)
def test_points_land_where_the_pinhole_camera_projects_them(model):
    """A 3D point projected with the distorted camera and undistorted lands on its PINHOLE projection."""
    cam = _camera(model, seed=3, width=640, height=480)
    new = undistorted_camera(cam)
    assert new.model == "PINHOLE" and new.id == cam.id
    rng = np.random.default_rng(0)
    xy = rng.uniform([-0.6, -0.45], [0.6, 0.45], (500, 2))
    X = np.concatenate([xy, np.ones((500, 1))], axis=1) * rng.uniform(1, 20, (500, 1))  # camera frame
    uv_distorted = cm.img_from_cam(cam, X[:, :2] / X[:, 2:])
    fx, fy, cx, cy = new.params
    uv_pinhole = np.stack([fx * X[:, 0] / X[:, 2] + cx, fy * X[:, 1] / X[:, 2] + cy], axis=1)
    assert np.abs(undistort_points(uv_distorted, cam, new) - uv_pinhole).max() < 0.05


def _pattern(xy: np.ndarray) -> np.ndarray:
    """A smooth RGB function of the ray direction ``(X/Z, Y/Z)``: ``[N, 3]``."""
    x, y = xy[:, 0], xy[:, 1]
    red = 0.5 + 0.4 * np.sin(6 * x) * np.cos(5 * y)
    return np.stack([red, 0.5 + 0.3 * np.cos(4 * x + 3 * y), 0.2 + 0.5 * x * x], axis=1)


def _render(camera: Camera) -> np.ndarray:
    """The pattern as seen by ``camera``: one exact sample per pixel centre, ``[H, W, 3]``."""
    jj, ii = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    rays = cm.cam_from_img(camera, np.stack([jj.ravel(), ii.ravel()], axis=1))
    return _pattern(rays).reshape(camera.height, camera.width, 3).astype(np.float32)


@pytest.mark.parametrize("model", cm.PERSPECTIVE_MODELS)
def test_undistorted_image_matches_pinhole_rendering(model):
    cam = _camera(model, seed=4)
    new = undistorted_camera(cam)
    out = undistort_image(_render(cam), cam, new)
    assert out.shape == (new.height, new.width, 3) and out.dtype == np.float32
    reference = _render(new)
    interior = (slice(2, -2), slice(2, -2))
    # Bilinear resampling error of this pattern at ~1/50 normalized units per pixel: ~1e-3.
    assert np.abs(out[interior] - reference[interior]).max() < 5e-3
    # blank_pixels = 0 crops to the valid region: no black pixel anywhere.
    assert (out.max(axis=2) > 0).all()


def test_blank_pixels_one_keeps_the_whole_source():
    cam = Camera(1, "SIMPLE_RADIAL", W, H, np.array([50.0, 32.0, 24.0, -0.15]))
    tight, loose = undistorted_camera(cam, blank_pixels=0.0), undistorted_camera(cam, blank_pixels=1.0)
    assert loose.width > tight.width and loose.height > tight.height
    # The source's corner pixel centre lands inside the loose image, outside the tight one.
    corner = undistort_points(np.array([[0.5, 0.5]]), cam, loose)[0]
    assert 0 <= corner[0] <= loose.width and 0 <= corner[1] <= loose.height
    corner = undistort_points(np.array([[0.5, 0.5]]), cam, tight)[0]
    assert corner[0] < 0 and corner[1] < 0


def test_max_image_size_rescales():
    cam = Camera(1, "SIMPLE_RADIAL", 1296, 1936, np.array([2435.38, 648.0, 968.0, -0.0336422]))
    full, small = undistorted_camera(cam), undistorted_camera(cam, max_image_size=800)
    assert max(small.width, small.height) == 800
    s = small.height / full.height
    np.testing.assert_allclose(small.params[[1, 3]], full.params[[1, 3]] * s)


@pytest.mark.parametrize(
    "options", [dict(blank_pixels=1.5), dict(min_scale=0.0), dict(min_scale=3.0), dict(max_image_size=0)]
)
def test_bad_options_are_input_errors(options):
    with pytest.raises(InputError, match="undistortion option"):
        undistorted_camera(_camera("SIMPLE_RADIAL"), **options)


@pytest.mark.parametrize("model", cm.PERSPECTIVE_MODELS)
def test_zero_distortion_is_identity(model):
    params = _random_params(model, 5)
    n_extra = len(cm.split_params(model, params)[4])
    if n_extra:
        params[-n_extra:] = 0.0
    cam = Camera(2, model, W, H, params)
    assert not cm.has_distortion(cam)
    new = undistorted_camera(cam)
    fx, fy, cx, cy, _ = cm.split_params(model, params)
    assert new.model == "PINHOLE" and (new.width, new.height) == (W, H)
    np.testing.assert_array_equal(new.params, [fx, fy, cx, cy])
    image = np.random.default_rng(0).random((H, W, 3), dtype=np.float32)
    np.testing.assert_array_equal(undistort_image(image, cam, new), image)
    uv = np.random.default_rng(1).uniform(0, [W, H], (50, 2))
    np.testing.assert_allclose(undistort_points(uv, cam, new), uv, atol=1e-9)


@pytest.mark.parametrize("model", UNSUPPORTED)
def test_fisheye_and_equirectangular_are_refused(model):
    cam = Camera(5, model, W, H, np.zeros(len(CAMERA_MODELS[model][1])))
    pattern = rf"camera 5 uses the {model} camera model.*colmap image_undistorter"
    with pytest.raises(UnsupportedCameraError, match=pattern):
        cm.check_supported(cam)
    with pytest.raises(UnsupportedCameraError, match=pattern):
        undistorted_camera(cam)
    with pytest.raises(UnsupportedCameraError, match=model):
        cm.distort_normalized(model, cam.params, np.zeros((1, 2)))
    with pytest.raises(UnsupportedCameraError, match=model):
        cm.cam_from_img(cam, np.zeros((1, 2)))


def test_image_size_mismatch_is_input_error():
    cam = _camera("SIMPLE_RADIAL")
    with pytest.raises(InputError, match="does not match camera 7"):
        undistort_image(np.zeros((H + 1, W, 3), np.float32), cam, undistorted_camera(cam))


def test_lund_door_camera():
    cam = Camera(1, "SIMPLE_RADIAL", 1296, 1936, np.array([2435.38, 648.0, 968.0, -0.0336422]))
    assert cm.has_distortion(cam)
    new = undistorted_camera(cam)
    assert new.model == "PINHOLE"
    np.testing.assert_array_equal(new.params[:2], [2435.38, 2435.38])  # focal lengths kept
    # Barrel distortion (k < 0): the undistorted valid region is slightly larger than the image.
    assert 1296 <= new.width <= 1310 and 1936 <= new.height <= 1960
    np.testing.assert_allclose(new.params[2:], [new.width / 2, new.height / 2], atol=1.0)
    # The corner pixel centre moves away from the principal point by rho - r_d, where the
    # undistorted normalized radius rho solves rho (1 + k rho^2) = r_d: about 9 px here.
    corner = undistort_points(np.array([[0.5, 0.5]]), cam, new)[0]
    r_d = np.hypot(647.5, 967.5) / 2435.38
    roots = np.roots([-0.0336422, 0.0, 1.0, -r_d])
    rho = roots.real[np.argmin(np.abs(roots - r_d))]
    moved = np.hypot(*(corner - new.params[2:])) - np.hypot(647.5, 967.5)
    assert moved == pytest.approx((rho - r_d) * 2435.38, abs=1e-6) and moved > 8


def test_undistort_sparse_model_maps_observations():
    cam = _camera("OPENCV")
    new = undistorted_camera(cam)
    xys = np.array([[10.5, 20.25], [40.0, 3.0]])
    image = Image(1, np.array([1.0, 0, 0, 0]), np.zeros(3), 7, "a.png", xys, np.array([-1, -1]))
    model = SparseModel({7: cam}, {1: image}, {})
    out = undistort_sparse_model(model, {7: new})
    assert out.cameras[7] is new and model.cameras[7] is cam
    np.testing.assert_allclose(out.images[1].xys, undistort_points(xys, cam, new))
    np.testing.assert_array_equal(model.images[1].xys, xys)  # the input is not modified


# ----------------------------------------------------------------------------------------------
# Cross-checks against pycolmap (COLMAP's own implementation)


@pytest.mark.parametrize("model", cm.PERSPECTIVE_MODELS)
def test_projection_matches_pycolmap(model):
    pycolmap = pytest.importorskip("pycolmap")
    cam = _camera(model, seed=6)
    ref = pycolmap.Camera(model=model, width=W, height=H, params=cam.params.tolist())
    xy = _grid(15, 0.55)
    np.testing.assert_allclose(cm.img_from_cam(cam, xy), ref.img_from_cam(np.c_[xy, np.ones(len(xy))]), atol=1e-8)
    uv = np.random.default_rng(0).uniform(0, [W, H], (200, 2))
    np.testing.assert_allclose(cm.cam_from_img(cam, uv), ref.cam_from_img(uv), atol=1e-8)


@pytest.mark.parametrize("options", [{}, {"blank_pixels": 1.0}, {"blank_pixels": 0.3, "max_image_size": 40}])
@pytest.mark.parametrize("model", [*cm.PERSPECTIVE_MODELS, "LUND_DOOR"])
def test_undistorted_camera_matches_pycolmap(model, options):
    pycolmap = pytest.importorskip("pycolmap")
    if model == "LUND_DOOR":
        cam = Camera(1, "SIMPLE_RADIAL", 1296, 1936, np.array([2435.38, 648.0, 968.0, -0.0336422]))
    else:
        cam = _camera(model, seed=7)
    ref_cam = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params.tolist())
    ref = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(**options), ref_cam)
    new = undistorted_camera(cam, **options)
    assert ref.model.name == new.model == "PINHOLE"
    assert (new.width, new.height) == (ref.width, ref.height)
    np.testing.assert_allclose(new.params, ref.params, rtol=1e-12)


@pytest.mark.parametrize("model", ["OPENCV", "FOV", "DIVISION"])
def test_undistorted_image_matches_pycolmap(model):
    pycolmap = pytest.importorskip("pycolmap")
    cam = _camera(model, seed=8)
    ref_cam = pycolmap.Camera(model=model, width=W, height=H, params=cam.params.tolist())
    image = np.clip(np.rint(_render(cam) * 255), 0, 255).astype(np.uint8)
    options = pycolmap.UndistortCameraOptions()
    bitmap, _ = pycolmap.undistort_image(options, pycolmap.Bitmap.from_array(image), ref_cam)
    ref = bitmap.to_array().astype(np.float64)
    out = undistort_image(image.astype(np.float32), cam, undistorted_camera(cam))
    assert out.shape == ref.shape
    assert np.abs(out - ref).max() <= 0.5 + 1e-3  # pycolmap stores 8-bit values


# ----------------------------------------------------------------------------------------------
# Workspace step with its cache


def _write_png(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    PILImage.fromarray(np.clip(np.rint(array * 255), 0, 255).astype(np.uint8)).save(path)


def _scene(tmp_path, k=-0.1):
    distorted = Camera(1, "SIMPLE_RADIAL", W, H, np.array([50.0, 32.0, 24.0, k]))
    pinhole = Camera(2, "PINHOLE", W, H, np.array([50.0, 51.0, 32.0, 24.0]))
    image_dir = tmp_path / "src"
    _write_png(image_dir / "a.png", _render(distorted))
    _write_png(image_dir / "sub" / "b.png", _render(distorted)[::-1])
    _write_png(image_dir / "c.png", _render(pinhole))
    q, t = np.array([1.0, 0, 0, 0]), np.zeros(3)
    images = {
        1: Image(1, q, t, 1, "a.png"),
        3: Image(3, q, t, 1, "sub/b.png"),
        4: Image(4, q, t, 2, "c.png"),
    }
    return SparseModel({1: distorted, 2: pinhole}, images, {}), image_dir


def _stamps(folder):
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*.png"))}


def test_scene_images_undistorted_and_cached(tmp_path):
    model, image_dir = _scene(tmp_path)
    workspace = tmp_path / "ws"
    cameras, out_dir = undistort_scene_images(model, image_dir, workspace)
    assert out_dir == workspace / "images"
    assert set(cameras) == {1, 2} and all(c.model == "PINHOLE" for c in cameras.values())

    src = load_image(image_dir / "a.png")
    expect = undistort_image(src, model.cameras[1], cameras[1])
    got = np.asarray(PILImage.open(out_dir / "a.png"), dtype=np.float32) / 255
    assert got.shape == expect.shape and np.abs(got - expect).max() <= 0.5 / 255 + 1e-6  # 8-bit PNG
    assert (out_dir / "sub" / "b.png").is_file()
    # The undistorted camera's image is copied byte for byte.
    assert (out_dir / "c.png").read_bytes() == (image_dir / "c.png").read_bytes()
    record = json.loads((workspace / "cache" / "undistort" / "a.png.json").read_text())
    assert record["key"]["new_camera"]["params"] == cameras[1].params.tolist()

    # Second call: nothing is rewritten.
    before = _stamps(out_dir)
    again, _ = undistort_scene_images(model, image_dir, workspace)
    assert _stamps(out_dir) == before
    np.testing.assert_array_equal(again[1].params, cameras[1].params)

    # Changing the distortion invalidates the views of that camera only.
    model.cameras[1].params[3] = 0.05
    changed, _ = undistort_scene_images(model, image_dir, workspace)
    after = _stamps(out_dir)
    assert after["a.png"] != before["a.png"] and after["b.png"] != before["b.png"]
    assert after["c.png"] == before["c.png"]
    expect = undistort_image(src, model.cameras[1], changed[1])
    got = np.asarray(PILImage.open(out_dir / "a.png"), dtype=np.float32) / 255
    assert got.shape == expect.shape and np.abs(got - expect).max() <= 0.5 / 255 + 1e-6

    # A touched source file invalidates its view.
    st = (image_dir / "c.png").stat()
    os.utime(image_dir / "c.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    undistort_scene_images(model, image_dir, workspace)
    assert _stamps(out_dir)["c.png"] != after["c.png"]


def test_scene_refuses_fisheye_and_wrong_size(tmp_path):
    model, image_dir = _scene(tmp_path)
    model.cameras[1] = Camera(1, "OPENCV_FISHEYE", W, H, np.array([50.0, 50, 32, 24, 0.1, 0, 0, 0]))
    with pytest.raises(UnsupportedCameraError, match="camera 1 uses the OPENCV_FISHEYE"):
        undistort_scene_images(model, image_dir, tmp_path / "ws")
    model, image_dir = _scene(tmp_path)
    _write_png(image_dir / "a.png", np.zeros((H, W + 2, 3)))
    with pytest.raises(InputError, match="a.png: image is 66x48 but camera 1 is 64x48"):
        undistort_scene_images(model, image_dir, tmp_path / "ws2")
    model, image_dir = _scene(tmp_path)  # the copied (undistorted-camera) image is checked too
    _write_png(image_dir / "c.png", np.zeros((H + 1, W, 3)))
    with pytest.raises(InputError, match="c.png: image is 64x49 but camera 2 is 64x48"):
        undistort_scene_images(model, image_dir, tmp_path / "ws3")


def test_lund_door_observations_after_undistortion(shared_data):
    """Real data: undistorted observations match the PINHOLE reprojection of the triangulated points."""
    model = read_model(shared_data / "lund_door" / "colmap_ground_truth")
    cam = model.cameras[1]
    new = undistorted_camera(cam)
    undistorted = undistort_sparse_model(model, {1: new})
    fx, fy, cx, cy = new.params
    errors, errors_ignoring_k = [], []
    for image in undistorted.images.values():
        keep = image.point3D_ids >= 0
        X = np.stack([model.points3D[int(i)].xyz for i in image.point3D_ids[keep]])
        Xc = X @ image.rotation().T + image.tvec
        uv = np.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], axis=1)
        errors.append(np.linalg.norm(image.xys[keep] - uv, axis=1))
        f, c0, c1, _ = cam.params  # the same points with k dropped, for contrast
        raw = np.stack([f * Xc[:, 0] / Xc[:, 2] + c0, f * Xc[:, 1] / Xc[:, 2] + c1], axis=1)
        errors_ignoring_k.append(np.linalg.norm(model.images[image.id].xys[keep] - raw, axis=1))
    median = np.median(np.concatenate(errors))
    assert median < 0.5  # the model's own median reprojection error is about 0.22 px
    assert np.median(np.concatenate(errors_ignoring_k)) > 2 * median


def test_options_dataclass_validates():
    UndistortOptions().validate()
    with pytest.raises(InputError, match="max_scale"):
        UndistortOptions(min_scale=1.0, max_scale=0.5).validate()


def test_lund_door_image_matches_pycolmap(shared_data, tmp_path):
    """Real image through the workspace step, against COLMAP's own undistortion of the same pixels."""
    pycolmap = pytest.importorskip("pycolmap")
    model = read_model(shared_data / "lund_door" / "colmap_ground_truth")
    first = next(iter(model.images.values()))
    one_view = SparseModel(model.cameras, {first.id: first}, {})
    image_dir = shared_data / "lund_door" / "images"
    cameras, out_dir = undistort_scene_images(one_view, image_dir, tmp_path / "ws")
    ours = np.asarray(PILImage.open(out_dir / first.name), dtype=np.float64)

    cam = model.cameras[first.camera_id]
    pixels = np.asarray(PILImage.open(image_dir / first.name).convert("RGB"))  # same decoder for both
    ref_cam = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params.tolist())
    options = pycolmap.UndistortCameraOptions()
    bitmap, ref_new = pycolmap.undistort_image(options, pycolmap.Bitmap.from_array(pixels), ref_cam)
    assert (cameras[cam.id].width, cameras[cam.id].height) == (ref_new.width, ref_new.height)
    np.testing.assert_allclose(cameras[cam.id].params, ref_new.params, rtol=1e-12)
    diff = np.abs(ours - bitmap.to_array().astype(np.float64))
    assert ours.shape == diff.shape and diff.max() <= 1.0  # both round to 8 bits
