"""Middlebury loaders: the multi-view ring cameras, their COLMAP conversion, the stereo motorcycle."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ibmvs.data.middlebury import (
    MIDDLEBURY_PIXEL_OFFSET,
    bbox_depth_range,
    box_corners,
    load_stereo_motorcycle,
    middlebury_to_colmap,
    read_middlebury_bbox,
    read_middlebury_par,
)
from ibmvs.errors import FormatError, InputError
from ibmvs.geometry import backproject, pixel_centers, project, to_grid_coords, transform
from ibmvs.io import read_model

RINGS = [("templeSparseRing", "templeSR"), ("dinoSparseRing", "dinoSR")]


def ring(shared_data, folder):
    path = shared_data / "middlebury" / folder
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    return path


# -------------------------------------------------------------------------------------- rings
@pytest.mark.parametrize("folder,stem", RINGS)
def test_par_reader_on_real_files(shared_data, folder, stem):
    path = ring(shared_data, folder)
    cams = read_middlebury_par(path / f"{stem}_par.txt")
    assert len(cams) == 16
    lo, hi = read_middlebury_bbox(path / "README.txt")
    corners = box_corners(lo, hi)
    all_inside = 0
    for name, K, R, t in cams:
        assert (path / name).is_file()
        assert K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0 and np.allclose(K[2], [0, 0, 1])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)  # as printed: ~1e-6
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        x = (corners @ R.T + t) @ K.T
        assert (x[:, 2] > 0).all()
        u = x[:, :2] / x[:, 2:]
        all_inside += bool(((u >= 0) & (u <= [640, 480])).all())
        c = ((lo + hi) / 2 @ R.T + t) @ K.T  # the box centre is always in view
        assert 0 < c[0] / c[2] < 640 and 0 < c[1] / c[2] < 480
    if folder.startswith("temple"):
        assert all_inside == 16  # the temple's box is in every view
    else:
        assert all_inside >= 1  # the dino sticks out of some views (its README says so)


def test_bounding_box_values_from_readme(shared_data):
    lo, hi = read_middlebury_bbox(ring(shared_data, "templeSparseRing") / "README.txt")
    np.testing.assert_array_equal(lo, [-0.073568, 0.021728, -0.012445])
    np.testing.assert_array_equal(hi, [0.028855, 0.181892, 0.062736])


@pytest.mark.parametrize("folder,stem", RINGS)
def test_bbox_depth_range_contains_every_corner(shared_data, folder, stem):
    path = ring(shared_data, folder)
    lo, hi = read_middlebury_bbox(path / "README.txt")
    rng = np.random.default_rng(0)
    inner = lo + rng.uniform(size=(200, 3)) * (hi - lo)
    for _, _, R, t in read_middlebury_par(path / f"{stem}_par.txt"):
        d_min, d_max = bbox_depth_range(R, t, lo, hi, margin=0.05)
        assert 0 < d_min < d_max
        for pts in (box_corners(lo, hi), inner):
            z = (pts @ R.T + t)[:, 2]
            assert (z > d_min).all() and (z < d_max).all()
        z = (box_corners(lo, hi) @ R.T + t)[:, 2]
        assert d_min == pytest.approx(z.min() / 1.05) and d_max == pytest.approx(z.max() * 1.05)
        assert bbox_depth_range(R, t, lo, hi, margin=0.0) == pytest.approx((z.min(), z.max()))


def test_bbox_behind_camera_is_refused():
    with pytest.raises(InputError, match="behind"):
        bbox_depth_range(np.eye(3), np.zeros(3), [-1, -1, -1], [1, 1, 1])


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_converter_writes_a_readable_colmap_scene(shared_data, tmp_path, ext):
    path = ring(shared_data, "templeSparseRing")
    out = tmp_path / "temple"
    summary = middlebury_to_colmap(path, out, ext=ext)
    model = read_model(out / "sparse" / "0")
    cams = read_middlebury_par(path / "templeSR_par.txt")
    assert len(model.images) == 16 and len(model.points3D) == 0
    by_name = {im.name: im for im in model.images.values()}
    for name, K, R, t in cams:
        im = by_name[name]
        np.testing.assert_allclose(im.rotation(), R, atol=1e-9)
        np.testing.assert_allclose(im.tvec, t, atol=1e-12)
        cam = model.cameras[im.camera_id]
        assert cam.model == "PINHOLE" and (cam.width, cam.height) == (640, 480)
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + MIDDLEBURY_PIXEL_OFFSET,
                                                K[1, 2] + MIDDLEBURY_PIXEL_OFFSET])
        assert (out / "images" / name).is_file()
    assert len(model.cameras) == 1  # the temple's 16 views share one set of intrinsics
    saved = json.loads((out / "depth_ranges.json").read_text())
    assert saved["depth_range"] == summary["depth_range"]
    lo, hi = saved["depth_range"]
    assert 0 < lo < hi and all(lo <= a < b <= hi for a, b in saved["views"].values())


def test_converter_output_readable_by_pycolmap(shared_data, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    path = ring(shared_data, "dinoSparseRing")
    middlebury_to_colmap(path, tmp_path / "dino", copy_images=False)
    rec = pycolmap.Reconstruction(str(tmp_path / "dino" / "sparse" / "0"))
    assert rec.num_images() == 16 and rec.num_points3D() == 0
    cams = {n: (K, R, t) for n, K, R, t in read_middlebury_par(path / "dinoSR_par.txt")}
    for image in rec.images.values():
        K, R, t = cams[image.name]
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), R, atol=1e-5)  # R is orthonormal to ~1e-6 only
        np.testing.assert_allclose(np.asarray(image.cam_from_world().translation), t, atol=1e-12)


def test_bad_par_files_raise_one_line_errors(tmp_path):
    good = "templeSR0001.png " + " ".join(["1520.4", "0", "302.3", "0", "1525.9", "246.9", "0", "0", "1"]
                                          + ["1", "0", "0", "0", "1", "0", "0", "0", "1"] + ["0", "0", "0.6"])
    cases = {
        "count.txt": f"2\n{good}\n",
        "fields.txt": "1\ntempleSR0001.png 1 2 3\n",
        "nan.txt": "1\n" + good.replace("0.6", "nan") + "\n",
        "rot.txt": "1\n" + good.replace(" 1 0 0 0 1 0", " 2 0 0 0 1 0") + "\n",
        "text.txt": "1\n" + good.replace("0.6", "abc") + "\n",
        "empty.txt": "",
        "binary.txt": b"\xff\xfe\x00\x01",
    }
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
        with pytest.raises(FormatError) as exc:
            read_middlebury_par(p)
        assert str(p) in str(exc.value) and "\n" not in str(exc.value)
    (tmp_path / "ok.txt").write_text(f"1\n{good}\n")
    ((name, K, R, t),) = read_middlebury_par(tmp_path / "ok.txt")
    assert name == "templeSR0001.png" and K[0, 2] == 302.3 and t[2] == 0.6
    with pytest.raises(InputError, match="not found"):
        read_middlebury_par(tmp_path / "missing.txt")
    (tmp_path / "README.txt").write_text("no box here\n")
    with pytest.raises(FormatError, match="bounding box"):
        read_middlebury_bbox(tmp_path / "README.txt")


# --------------------------------------------------------------------------------- motorcycle
@pytest.fixture(scope="module")
def motorcycle():
    pytest.importorskip("skimage")
    return load_stereo_motorcycle()


def test_motorcycle_depth_is_plausible(motorcycle):
    s = motorcycle
    assert s["ref_image"].shape == (3, 500, 741) and s["src_images"].shape == (1, 3, 500, 741)
    depth, disp = s["ref_depth"], s["disparity"]
    valid = depth > 0
    assert torch.equal(valid, torch.isfinite(disp))
    assert 0.85 < valid.float().mean().item() < 0.99  # GT covers most of the image
    d = depth[valid]
    # the scene: a motorcycle ~2-3 m in front of a wall, everything within about 2-5.5 m
    assert 1.9 < d.min().item() and d.max().item() < 5.5 and 2.0 < d.median().item() < 3.5
    # Z = f B / (d + doffs), from the stated calibration, in metres (float64 reference)
    i, j = torch.nonzero(valid)[1234].tolist()
    expect = 994.978 * 0.193001 / (float(disp[i, j]) + 31.086)
    assert depth[i, j].item() == pytest.approx(expect, rel=1e-6)
    assert s["depth_min"].item() < d.min().item() and s["depth_max"].item() > d.max().item()


def warp_error(s, K_src, t, shift=0.0):
    """Median |left - right warped to left by the GT depth| over valid pixels seen by the right image."""
    H, W = s["ref_depth"].shape
    uv = pixel_centers(H, W, dtype=torch.float64).reshape(1, -1, 2)
    depth = s["ref_depth"].double().reshape(1, -1)
    X = backproject(uv, depth, torch.linalg.inv(s["ref_K"].double())[None])
    K = K_src.double().clone()
    K[0, 2] += shift
    p, z = project(transform(X, torch.eye(3, dtype=torch.float64)[None], t.double()[None]), K[None])
    grid = to_grid_coords(p, H, W).reshape(1, H, W, 2).float()
    warped = F.grid_sample(s["src_images"], grid, align_corners=False)[0]
    ok = (depth[0] > 0) & (z[0] > 0) & (p[0, :, 0] > 1) & (p[0, :, 0] < W - 1)
    return (warped - s["ref_image"]).abs().mean(0).reshape(-1)[ok].median().item()


def test_motorcycle_gt_depth_warps_left_to_right_consistently(motorcycle):
    s = motorcycle
    K_right, t = s["src_K"][0], s["rel_t"][0]
    assert t[0].item() == pytest.approx(-0.193001) and K_right[0, 2] - s["ref_K"][0, 2] == pytest.approx(31.086)
    good = warp_error(s, K_right, t)
    assert good < 0.02  # about 3 grey levels of 255: the pair agrees where the GT says it should
    # every other sign convention is far worse
    K_wrong = K_right.clone()
    K_wrong[0, 2] -= 2 * 31.086  # principal point shifted the other way
    for bad in (warp_error(s, K_wrong, t), warp_error(s, K_right, -t), warp_error(s, s["ref_K"], t)):
        assert bad > 4 * good
    # and the alignment is sub-pixel: shifting the right image by half a pixel either way is worse
    assert warp_error(s, K_right, t, -0.5) > good and warp_error(s, K_right, t, 0.5) > good
