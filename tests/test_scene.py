"""Scene building and validation on sparse models constructed in memory."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ibmvs.errors import InputError
from ibmvs.geometry import rotation_to_quaternion
from ibmvs.io.colmap import Camera, Image, Point3D, SparseModel
from ibmvs.scene import Problem, Scene, pinhole_matrix, validate
from ibmvs.view_selection import ViewSelectionConfig, observed_depths, plan_views

RING_ANGLES = (0.0, 5.0, 9.0, 30.0, 60.0, 100.0)


def look_at(center, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """cam_from_world ``(R, t)`` of a camera at ``center`` looking at ``target`` (y down)."""
    c = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


def make_model(
    angles=RING_ANGLES,
    radius=10.0,
    num_points=40,
    width=64,
    height=48,
    distorted=False,
    names=None,
    seed=0,
) -> SparseModel:
    """Cameras on a ring (z = 0) around a cloud of points near the origin; every view sees every point.

    Camera 1 is PINHOLE; with ``distorted`` camera 2 is SIMPLE_RADIAL and used by odd images.
    Image ids have gaps (10, 20, ...) and point ids start at 100.
    """
    rng = np.random.default_rng(seed)
    cameras = {1: Camera(1, "PINHOLE", width, height, np.array([50.0, 52.0, width / 2, height / 2]))}
    if distorted:
        cameras[2] = Camera(2, "SIMPLE_RADIAL", width, height, np.array([50.0, width / 2, height / 2, -0.05]))
    xyz = rng.uniform(-1.0, 1.0, size=(num_points, 3))
    point_ids = [100 + k for k in range(num_points)]
    images = {}
    tracks = {pid: ([], []) for pid in point_ids}
    for k, a in enumerate(angles):
        image_id = 10 * (k + 1)
        center = radius * np.array([math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0])
        R, t = look_at(center)
        q = rotation_to_quaternion(torch.from_numpy(R)).numpy()
        name = names[k] if names else f"img_{k:02d}.png"
        xys = rng.uniform(0, min(width, height), size=(num_points + 2, 2))
        p3d = np.array(point_ids + [-1, -1], np.int64)  # two keypoints without a 3D point
        cam_id = 2 if distorted and k % 2 else 1
        images[image_id] = Image(image_id, q, t, cam_id, name, xys, p3d)
        for idx, pid in enumerate(point_ids):
            tracks[pid][0].append(image_id)
            tracks[pid][1].append(idx)
    points = {
        pid: Point3D(pid, xyz[k], np.array([128, 128, 128], np.uint8), 0.5, np.array(tracks[pid][0]), np.array(tracks[pid][1]))
        for k, pid in enumerate(point_ids)
    }
    return SparseModel(cameras, images, points)


def test_views_follow_model_order_with_pose_and_intrinsics():
    model = make_model(distorted=True)
    scene = Scene.from_model(model, check_images=False)
    assert [v.image_id for v in scene.views] == list(model.images)
    assert scene.points.shape == (40, 3) and scene.point_ids.tolist() == list(model.points3D)
    for v, img in zip(scene.views, model.images.values()):
        cam = model.cameras[img.camera_id]
        R_ref, t_ref = look_at(img.center())
        np.testing.assert_allclose(v.R, R_ref, atol=1e-12)
        np.testing.assert_allclose(v.t, img.tvec, atol=0)
        np.testing.assert_allclose(v.center, img.center(), atol=1e-12)
        assert (v.width, v.height) == (64, 48)
        assert v.point_indices.tolist() == list(range(40))
        assert v.num_points2D == 42
        if cam.model == "PINHOLE":
            np.testing.assert_array_equal(v.K, [[50.0, 0, 32.0], [0, 52.0, 24.0], [0, 0, 1]])
            assert not v.needs_undistortion
        else:  # distortion is kept and flagged, K is the pinhole part
            np.testing.assert_array_equal(v.K, [[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])
            assert v.needs_undistortion and v.camera.params[3] == -0.05
    assert scene.needs_undistortion
    assert not Scene.from_model(make_model(), check_images=False).needs_undistortion


def test_zero_distortion_is_not_flagged():
    model = make_model(distorted=True)
    model.cameras[2].params[3] = 1e-9  # below COLMAP's 1e-8 threshold
    scene = Scene.from_model(model, check_images=False)
    assert not scene.needs_undistortion


def test_pinhole_matrix_simple_pinhole():
    K = pinhole_matrix(Camera(3, "SIMPLE_PINHOLE", 10, 8, np.array([7.0, 5.0, 4.0])))
    np.testing.assert_array_equal(K, [[7.0, 0, 5.0], [0, 7.0, 4.0], [0, 0, 1]])


def test_observed_depths_and_plan_on_ring():
    model = make_model()
    scene = Scene.from_model(model, check_images=False)
    depths = observed_depths(scene)
    xyz = np.array([p.xyz for p in model.points3D.values()])
    for d, img in zip(depths, model.images.values()):
        R = img.rotation()
        np.testing.assert_allclose(d, (xyz @ R.T + img.tvec)[:, 2], rtol=1e-12)
        # the camera is 10 from the origin, points within sqrt(3)
        assert np.all((d > 10 - math.sqrt(3)) & (d < 10 + math.sqrt(3)))
    plan = plan_views(scene, ViewSelectionConfig(num_src=3))
    for i, d in enumerate(depths):
        np.testing.assert_allclose(plan.depth.ranges[i], [0.75 * np.percentile(d, 1), 1.25 * np.percentile(d, 99)])
    assert plan.depth.origins == ["points"] * len(RING_ANGLES)
    # Near the origin the angle between two views is about their separation on the ring:
    # from view 0 (0°): 5° (score ~1), 9° (4° off, σ2), 30°; view 5 (100°) prefers 60° then 30°.
    assert plan.sources[0] == [1, 2, 3]
    assert plan.sources[5][:2] == [4, 3]
    assert np.allclose(plan.scores, plan.scores.T)


def test_depth_range_fallback_for_view_with_few_points():
    model = make_model()
    # the last image keeps only 3 of its observations (in images and in the tracks)
    last = list(model.images.values())[-1]
    keep = set(list(model.points3D)[:3])
    last.point3D_ids = np.array([p if p in keep else -1 for p in last.point3D_ids.tolist()])
    for pid, p in model.points3D.items():
        if pid not in keep:
            sel = p.image_ids != last.id
            p.image_ids, p.point2D_idxs = p.image_ids[sel], p.point2D_idxs[sel]
    scene = Scene.from_model(model, check_images=False)
    assert len(scene.views[-1].point_indices) == 3
    plan = plan_views(scene)
    assert plan.depth.origins[-1] == "neighbours"
    src = plan.sources[-1]
    assert src and len(src) <= 4
    np.testing.assert_allclose(
        plan.depth.ranges[-1], [plan.depth.ranges[src, 0].min(), plan.depth.ranges[src, 1].max()]
    )
    assert any(last.name in w for w in plan.depth.warnings)


def test_view_without_any_observation_is_reported():
    model = make_model()
    last = list(model.images.values())[-1]
    last.point3D_ids = np.full(len(last.point3D_ids), -1)
    for p in model.points3D.values():
        sel = p.image_ids != last.id
        p.image_ids, p.point2D_idxs = p.image_ids[sel], p.point2D_idxs[sel]
    problems = validate(model)
    assert [(p.severity, p.image) for p in problems] == [("warning", last.name)]
    scene = Scene.from_model(model, check_images=False)
    with pytest.raises(InputError, match=last.name):
        plan_views(scene)
    plan = plan_views(scene, strict=False)
    assert plan.depth.origins[-1] == "none" and last.name in plan.depth.errors[0]
    plan = plan_views(scene, depth_range=(1.0, 20.0))
    np.testing.assert_array_equal(plan.depth.ranges[-1], [1.0, 20.0])


def test_clean_model_has_no_problems():
    assert validate(make_model(distorted=True)) == []


def corrupt(model: SparseModel) -> SparseModel:
    """Seven independent problems in one model."""
    imgs = list(model.images.values())
    model.cameras[1].params[0] = float("nan")  # 1. NaN focal length
    imgs[0].qvec = imgs[0].qvec * 1.001  # 2. non-unit quaternion
    imgs[1].tvec = np.array([0.0, np.inf, 0.0])  # 3. inf translation
    imgs[2].name = "../outside.png"  # 4. escapes the image folder
    imgs[3].camera_id = 77  # 5. unknown camera
    model.cameras[5] = Camera(5, "OPENCV_FISHEYE", 64, 48, np.array([50.0, 50, 32, 24, 0, 0, 0, 0]))  # 6.
    next(iter(model.points3D.values())).xyz = np.array([np.nan, 0.0, 0.0])  # 7. NaN point
    return model


def test_validate_reports_every_problem():
    problems = validate(corrupt(make_model()))
    errors = [p for p in problems if p.severity == "error"]
    text = [str(p) for p in errors]
    assert len(errors) == 7, text
    joined = "\n".join(text)
    assert "camera 1 (PINHOLE): non-finite parameters fx=nan" in joined
    assert "quaternion norm 1.001" in joined
    assert "non-finite pose" in joined
    assert "escapes the image folder" in joined and "../outside.png" in joined
    assert "camera 77" in joined
    assert "OPENCV_FISHEYE" in joined
    assert "1 points with non-finite coordinates (ids 100)" in joined
    assert all("\n" not in t and t.startswith("error: ") for t in text)


def test_validate_names_model_files(tmp_path):
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (tmp_path / f).write_text("")
    problems = validate(corrupt(make_model()), sparse_dir=tmp_path)
    files = {p.file for p in problems}
    assert str(tmp_path / "cameras.txt") in files and str(tmp_path / "images.txt") in files
    assert str(tmp_path / "points3D.txt") in files


@pytest.mark.parametrize("name", ["/abs/x.png", "a/../../x.png", "..\\x.png", "C:\\x.png"])
def test_escaping_names_are_errors(name):
    model = make_model()
    next(iter(model.images.values())).name = name
    problems = validate(model)
    assert len(problems) == 1 and problems[0].severity == "error" and problems[0].image == name


def test_strict_scene_raises_first_error_one_line():
    with pytest.raises(InputError) as info:
        Scene.from_model(corrupt(make_model()), check_images=False)
    msg = str(info.value)
    assert "\n" not in msg and "non-finite parameters" in msg and "6 more errors" in msg
    scene = Scene.from_model(corrupt(make_model()), check_images=False, strict=False)
    assert len(scene.errors) == 7
    assert len(scene.views) == len(RING_ANGLES) - 1  # the view with the unknown camera is left out
    plan = plan_views(scene, strict=False)  # NaN poses/points contribute nothing, no exception
    assert np.isfinite(plan.scores).all()


def test_problem_str():
    assert str(Problem("error", "bad", "m/images.txt", "a.png")) == "error: m/images.txt: image 'a.png': bad"
    assert str(Problem("warning", "hmm")) == "warning: hmm"
