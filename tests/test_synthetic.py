"""Tests of the synthetic multi-view generator (ibmvs.data.synthetic) and of ``ibmvs synth``.

References are independent float64 computations: warping GT depth between views with
ibmvs.geometry, implicit equations of the primitives, the project's COLMAP reader and pycolmap.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from ibmvs.data.synthetic import SynthConfig, generate_scene, sample_training_batch, write_colmap_scene
from ibmvs.data.synthetic import sampling as rs
from ibmvs.data.synthetic import textures
from ibmvs.data.synthetic.layouts import SceneBuilder
from ibmvs.data.synthetic.render import depth_at_pixels
from ibmvs.data.synthetic.scene import cast
from ibmvs.errors import InputError
from ibmvs.geometry import backproject, camera_center, pixel_centers, project, relative_pose, to_grid_coords, transform
from ibmvs.io.colmap import read_model, validate_model
from ibmvs.io.pfm import read_pfm
from ibmvs.io.ply import read_point_cloud

KINDS = ("object", "room")
W, H = 128, 96  # large enough for bilinear depth interpolation to be meaningful on curved surfaces


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The shared 2-core machine makes torch's 2-thread pool stall; one thread is 10x steadier."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def scenes():
    return {k: generate_scene(SynthConfig(kind=k, num_views=4, width=W, height=H, seed=1)) for k in KINDS}


def _warp(scene, i, j):
    """Pixels of view i with valid GT depth, moved into view j (float64).

    Returns ``(mask_i [H*W] bool, uv_j [N, 2], z_j [N])`` for the N valid pixels of view i.
    """
    D, K, R, t = (x.double() for x in (scene.depths, scene.K, scene.R, scene.t))
    h, w = D.shape[-2:]
    uv = pixel_centers(h, w, dtype=torch.float64).reshape(1, -1, 2)
    d = D[i].reshape(1, -1)
    m = d[0] > 0
    X = backproject(uv[:, m], d[:, m], torch.linalg.inv(K[i])[None])
    rel_R, rel_t = relative_pose(R[i], t[i], R[j], t[j])
    uv_j, z = project(transform(X, rel_R[None], rel_t[None]), K[j][None])
    return m, uv_j[0], z[0]


def _inside(uv, z, w, h, border=0.0):
    return (z > 0) & (uv[:, 0] > border) & (uv[:, 0] < w - border) & (uv[:, 1] > border) & (uv[:, 1] < h - border)


def _bilinear_depth(depth, uv):
    """Bilinear interpolation of inverse depth at ``uv``; also whether the 4 neighbours are valid
    and lie on one surface (within 2 %)."""
    h, w = depth.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0 = x.floor().long().clamp(0, w - 2)
    y0 = y.floor().long().clamp(0, h - 2)
    nb = torch.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1)
    ok = (nb > 0).all(1) & (nb.max(1).values < 1.02 * nb.min(1).values)
    inv = 1.0 / nb.clamp_min(1e-12)
    wx, wy = (x - x0).unsqueeze(1), (y - y0).unsqueeze(1)
    ib = (1 - wy[:, 0]) * ((1 - wx[:, 0]) * inv[:, 0] + wx[:, 0] * inv[:, 1]) + wy[:, 0] * ((1 - wx[:, 0]) * inv[:, 2] + wx[:, 0] * inv[:, 3])
    return 1.0 / ib, ok


# ---------------------------------------------------------------- ground-truth geometry
@pytest.mark.parametrize("kind", KINDS)
def test_gt_depth_warped_into_other_views_agrees(scenes, kind):
    sc = scenes[kind]
    for i, j in ((0, 1), (1, 2), (0, 3)):
        _, uv, z = _warp(sc, i, j)
        inside = _inside(uv, z, W, H, border=0.5)
        d_j, ok = _bilinear_depth(sc.depths[j].double(), uv)
        visible = inside & ok & (z < 1.01 * d_j)  # not occluded in view j
        rel = ((z - d_j).abs() / d_j)[visible]
        assert visible.sum() > 300
        assert (rel < 1e-3).double().mean() >= 0.95, (i, j)


@pytest.mark.parametrize("kind", KINDS)
def test_gt_depth_exact_along_rays_of_other_views(scenes, kind):
    """Casting view j's ray through the warped position finds the same point (or a nearer occluder)."""
    sc = scenes[kind]
    occluded = 0
    for i, j in ((0, 1), (0, 3)):
        _, uv, z = _warp(sc, i, j)
        inside = _inside(uv, z, W, H)
        d = depth_at_pixels(sc.geometry, sc.K[j], sc.R[j], sc.t[j], uv[inside].float()).double()
        z = z[inside]
        rel = (z - d) / z
        same = rel.abs() < 1e-4
        nearer = (d > 0) & (rel > 1e-4)  # an occluder in front: fine
        missed = ~same & ~nearer  # view j's ray passed the point without hitting it
        assert same.double().mean() > 0.3
        assert missed.double().mean() < 0.01, (i, j, int(missed.sum()))
        occluded += int(nearer.sum())
    assert occluded > 0  # both kinds have occlusions


def _residual_and_inside(sb_scene, x):
    """Independent float64 implicit functions of the single primitive in a test scene:
    ``(residual at x, inside(x) bool or sign)``."""
    s = sb_scene
    if len(s.spheres):
        r = (x - s.spheres.center[0]).norm(dim=-1) - s.spheres.radius[0]
        return r.abs(), r < 0
    if len(s.boxes):
        xl = (x - s.boxes.center[0]) @ s.boxes.frame[0]
        q = (xl.abs() - s.boxes.half[0]).max(dim=-1).values
        return q.abs(), q < 0
    if len(s.cylinders):
        c = s.cylinders
        xl = (x - c.center[0]) @ c.frame[0]
        q = torch.maximum(xl[..., :2].norm(dim=-1) - c.radius[0], xl[..., 2].abs() - c.half_height[0])
        return q.abs(), q < 0
    if len(s.blobs):
        b = s.blobs
        p = x - b.center[0]
        rho = p.norm(dim=-1)
        n = p / rho[..., None]
        r = 1 + sum(b.amp[0, k] * torch.sin((n * b.wave[0, k]).sum(-1) + b.phase[0, k]) for k in range(b.amp.shape[1]))
        q = rho - b.radius[0] * r
        return q.abs(), q < 0
    hf = s.heightfields
    xl = (x - hf.center[0]) @ hf.frame[0]
    f = sum(hf.amp[0, k] * torch.sin(hf.wave[0, k, 0] * xl[..., 0] + hf.wave[0, k, 1] * xl[..., 1] + hf.phase[0, k]) for k in range(hf.amp.shape[1]))
    q = xl[..., 2] - f
    return q.abs(), q > 0


@pytest.mark.parametrize("prim", ["sphere", "box", "cylinder", "blob", "heightfield"])
def test_primitive_intersections_are_exact_and_first(prim):
    """float64: the hit satisfies the primitive's equation, and no point of the ray before it is
    inside the solid (or on the other side of the sheet)."""
    g = torch.Generator().manual_seed(7)
    sb = SceneBuilder(g, 1.0)
    m = sb.material(0.1)
    c = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    if prim == "sphere":
        sb.sphere(c, 0.5, m)
    elif prim == "box":
        sb.box(c, rs.random_rotation(g), torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64), m)
    elif prim == "cylinder":
        sb.cylinder(c, rs.random_rotation(g), 0.3, 0.4, m)
    elif prim == "blob":
        sb.blob(c, 0.5, m)
    else:
        sb.heightfield(c, rs.random_rotation(g), torch.tensor([0.6, 0.5], dtype=torch.float64), 0.1, m)
    scene = sb.build(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 0.3, torch.zeros(3, dtype=torch.float64))
    n = 3000
    dirs = torch.randn(n, 3, generator=g, dtype=torch.float64)
    o = c + 3.0 * dirs / dirs.norm(dim=1, keepdim=True)
    target = c + 0.6 * (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5)
    d = (target - o) * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64))  # any length
    hit = cast(scene, o, d, t_min=1e-9)
    valid = hit.valid
    assert valid.double().mean() > 0.3
    x = o + hit.t.where(valid, torch.zeros_like(hit.t))[:, None] * d
    residual, _ = _residual_and_inside(scene, x[valid])
    assert residual.max() < 1e-7
    # normals: unit length, facing the ray origin
    nrm = hit.normal[valid]
    assert torch.allclose(nrm.norm(dim=1), torch.ones_like(nrm[:, 0]), atol=1e-9)
    assert ((nrm * d[valid]).sum(1) <= 0).all()
    # nothing in front of the hit: dense samples on [0, t) all lie outside (one side of the sheet)
    t_end = torch.where(valid, hit.t, torch.full_like(hit.t, 10.0))
    s = torch.linspace(0.0, 1.0, 400, dtype=torch.float64)[None, :-1] * t_end[:, None] * (1 - 1e-6)
    pts = o[:, None, :] + s[..., None] * d[:, None, :]
    _, side = _residual_and_inside(scene, pts)
    if prim == "heightfield":
        xl = (pts - scene.heightfields.center[0]) @ scene.heightfields.frame[0]
        over = (xl[..., 0].abs() <= scene.heightfields.half[0, 0]) & (xl[..., 1].abs() <= scene.heightfields.half[0, 1])
        # the sheet is crossed where consecutive samples over the rectangle lie on opposite sides
        crossed = (over[:, 1:] & over[:, :-1] & (side[:, 1:] != side[:, :-1])).any(1)
    else:
        crossed = side.any(1)
    assert crossed.double().mean() < 0.003, int(crossed.sum())


# ---------------------------------------------------------------- appearance
@pytest.mark.parametrize("kind", KINDS)
def test_colours_of_a_surface_point_agree_between_views(scenes, kind):
    sc = scenes[kind]
    i, j = 0, 1
    m, uv, z = _warp(sc, i, j)
    inside = _inside(uv, z, W, H, border=1.0)
    d = depth_at_pixels(sc.geometry, sc.K[j], sc.R[j], sc.t[j], uv.float()).double()
    seen = inside & ((z - d).abs() < 1e-4 * z)
    c_i = sc.images[i].reshape(3, -1)[:, m][:, seen].double()
    grid = to_grid_coords(uv[seen].float(), H, W)
    c_j = F.grid_sample(sc.images[j][None], grid[None, None], align_corners=False)[0, :, 0].double()
    for ch in range(3):
        r = torch.corrcoef(torch.stack([c_i[ch], c_j[ch]]))[0, 1]
        assert r > 0.7, (ch, float(r))
    ratio = c_j.mean(1) / c_i.mean(1)  # per-view exposure changes stay moderate
    assert ((ratio > 0.5) & (ratio < 2.0)).all()


def test_per_view_exposure_and_noise_can_be_switched_off():
    base = dict(kind="object", num_views=2, width=48, height=32, seed=3)
    vary = generate_scene(SynthConfig(**base))
    flat = generate_scene(SynthConfig(**base, photometric_variation=False))
    assert torch.equal(vary.depths, flat.depths)
    assert (vary.images - flat.images).abs().mean() > 1e-3
    # background (constant radiance) is exactly constant without noise
    bg = flat.depths[0] == 0
    assert bg.any() and flat.images[0][:, bg].std(dim=1).max() < 1e-6


def test_texture_bank_works_without_scikit_image(monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    monkeypatch.setattr(textures, "_ATLAS_CACHE", {})
    assert textures.num_textures() == textures.DEAD_LEAVES_COUNT
    sc = generate_scene(SynthConfig(kind="room", num_views=2, width=32, height=24, seed=4))
    assert torch.isfinite(sc.images).all() and (sc.depths > 0).any()


# ---------------------------------------------------------------- determinism, config
def test_same_seed_same_scene_other_seed_other_scene():
    cfg = SynthConfig(kind="room", num_views=2, width=32, height=24, seed=11)
    a, b = generate_scene(cfg), generate_scene(cfg)
    for name in ("images", "depths", "K", "R", "t"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.sparse.track_uv, b.sparse.track_uv)
    c = generate_scene(SynthConfig(kind="room", num_views=2, width=32, height=24, seed=12))
    assert not torch.equal(a.depths, c.depths)
    s1 = sample_training_batch("object", 2, 32, 24, torch.Generator().manual_seed(5))
    s2 = sample_training_batch("object", 2, 32, 24, torch.Generator().manual_seed(5))
    assert all(torch.equal(s1[k], s2[k]) for k in s1)


@pytest.mark.parametrize(
    "changes, option",
    [(dict(kind="forest"), "kind"), (dict(num_views=0), "views"), (dict(width=4), "width"),
     (dict(height=10**6), "height"), (dict(seed=-1), "seed"), (dict(supersample=0), "supersample")],
)
def test_bad_config_is_one_line_input_error(changes, option):
    with pytest.raises(InputError) as e:
        SynthConfig(**changes).validate()
    assert option in str(e.value) and "\n" not in str(e.value)


# ---------------------------------------------------------------- training samples
@pytest.mark.parametrize("kind", KINDS)
def test_training_batch_layout_depth_range_and_relative_pose(kind):
    g = torch.Generator().manual_seed(21)
    S, w, h = 3, 64, 48
    for _ in range(2):
        b = sample_training_batch(kind, S, w, h, g)
        shapes = dict(ref_image=(3, h, w), src_images=(S, 3, h, w), ref_K=(3, 3), src_K=(S, 3, 3), rel_R=(S, 3, 3),
                      rel_t=(S, 3), ref_depth=(h, w), src_depths=(S, h, w), depth_min=(), depth_max=())
        for key, shape in shapes.items():
            assert tuple(b[key].shape) == shape and b[key].dtype == torch.float32, key
        d = b["ref_depth"][b["ref_depth"] > 0]
        assert d.numel() >= 0.1 * h * w
        assert 0 < b["depth_min"] < b["depth_max"]
        assert ((d >= b["depth_min"]) & (d <= b["depth_max"])).double().mean() >= 0.99
        assert b["depth_max"] / b["depth_min"] < 1e3
        # rel_R, rel_t map the reference depth onto the sources' depth maps
        uv = pixel_centers(h, w, dtype=torch.float64).reshape(1, -1, 2)
        ref_d = b["ref_depth"].double().reshape(1, -1)
        m = ref_d[0] > 0
        X = backproject(uv[:, m], ref_d[:, m], torch.linalg.inv(b["ref_K"].double())[None])
        agree = total = 0
        for s in range(S):
            R = b["rel_R"][s].double()
            assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
            uv_s, z = project(transform(X, R[None], b["rel_t"][s].double()[None]), b["src_K"][s].double()[None])
            inside = _inside(uv_s[0], z[0], w, h, border=0.5)
            d_s, ok = _bilinear_depth(b["src_depths"][s].double(), uv_s[0])
            vis = inside & ok & (z[0] < 1.01 * d_s)
            agree += int((((z[0] - d_s).abs() / d_s) < 1e-3)[vis].sum())
            total += int(vis.sum())
        assert total > 100 and agree / total > 0.9


def test_scene_depth_ranges_contain_gt(scenes):
    for sc in scenes.values():
        for v in range(sc.num_views):
            d = sc.depths[v][sc.depths[v] > 0]
            lo, hi = sc.depth_ranges[v]
            assert ((d >= lo) & (d <= hi)).all()


def test_object_has_background_and_room_has_large_depth_range(scenes):
    obj, room = scenes["object"], scenes["room"]
    assert ((obj.depths == 0).double().mean(dim=(1, 2)) > 0.05).all()  # empty background, invalid GT
    assert ((obj.depths > 0).double().mean(dim=(1, 2)) > 0.05).all()
    d = room.depths[room.depths > 0].double()
    assert torch.quantile(d, 0.99) / torch.quantile(d, 0.01) > 3.0
    # the object ring: depths within a band around the camera distance, small baselines
    C = camera_center(obj.R.double(), obj.t.double())
    dist = C.norm(dim=1)
    d = obj.depths[obj.depths > 0].double()
    assert d.min() > 0.3 * dist.min() and d.max() < 2.0 * dist.max()
    cosang = (C[0] @ C[1]) / (C[0].norm() * C[1].norm())
    assert 5.0 < math.degrees(math.acos(float(cosang))) < 30.0


# ---------------------------------------------------------------- sparse points and COLMAP files
def test_sparse_points_reproject_within_noise(scenes):
    for sc in scenes.values():
        sp = sc.sparse
        assert sp.xyz.shape[0] > 100
        counts = torch.bincount(sp.track_point, minlength=sp.xyz.shape[0])
        assert (counts >= 2).all()
        X = sp.xyz.double()[sp.track_point]
        v = sp.track_view
        Xc = (sc.R.double()[v] @ X[:, :, None])[:, :, 0] + sc.t.double()[v]
        uv, z = project(Xc[:, None, :], sc.K.double()[v])
        err = (uv[:, 0] - sp.track_uv.double()).norm(dim=1)
        assert (z > 0).all()
        assert 0.15 < err.median() < 1.0  # sigma 0.3 px: median 0.35 px
        # visible where observed: GT depth at the observation matches the point's depth
        col = sp.track_uv[:, 0].long().clamp(0, W - 1)
        row = sp.track_uv[:, 1].long().clamp(0, H - 1)
        d = sc.depths[v, row, col].double()
        assert (((z[:, 0] - d).abs() / z[:, 0]) < 0.05).double().mean() > 0.9


def test_colmap_scene_files(tmp_path, scenes):
    sc = scenes["object"]
    out = write_colmap_scene(sc, tmp_path / "scene", max_gt_points=5000)
    model = read_model(out / "sparse" / "0")
    assert validate_model(model) == []
    assert len(model.images) == sc.num_views and len(model.points3D) == sc.sparse.xyz.shape[0]
    for v, name in enumerate(sc.names):
        im = next(i for i in model.images.values() if i.name == name)
        cam = model.cameras[im.camera_id]
        K = sc.K[v].double().numpy()
        assert cam.model == "PINHOLE" and (cam.width, cam.height) == (W, H)
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-12)
        np.testing.assert_allclose(im.rotation(), sc.R[v].double().numpy(), atol=1e-6)
        np.testing.assert_allclose(im.tvec, sc.t[v].double().numpy(), rtol=1e-6, atol=1e-6 * sc.scale)
        assert (out / "images" / name).is_file()
        stem = name.rsplit(".", 1)[0]
        pfm = read_pfm(out / "gt" / "depth" / f"{stem}.pfm")
        np.testing.assert_array_equal(pfm, np.load(out / "gt" / "depth" / f"{stem}.npy"))
        np.testing.assert_array_equal(pfm, sc.depths[v].numpy())
    for pid, p in model.points3D.items():  # tracks and 2D observations refer to each other
        for iid, idx in zip(p.image_ids, p.point2D_idxs):
            assert model.images[int(iid)].point3D_ids[int(idx)] == pid
    cloud = read_point_cloud(out / "gt" / "points.ply")
    xyz = np.asarray(cloud["xyz"])
    assert 1000 < xyz.shape[0] <= 5000
    nrm = np.asarray(cloud["normals"])
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-4)
    info = json.loads((out / "gt" / "scene.json").read_text())
    assert info["config"]["seed"] == 1 and info["config"]["kind"] == "object"


def test_colmap_scene_readable_by_pycolmap(tmp_path, scenes):
    pycolmap = pytest.importorskip("pycolmap")
    sc = scenes["room"]
    out = write_colmap_scene(sc, tmp_path / "scene", max_gt_points=1000)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == sc.num_views and rec.num_points3D() == sc.sparse.xyz.shape[0]
    for image in rec.images.values():
        v = sc.names.index(image.name)
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        np.testing.assert_allclose(pose.rotation.matrix(), sc.R[v].double().numpy(), atol=1e-6)
        np.testing.assert_allclose(np.asarray(pose.translation), sc.t[v].double().numpy(), atol=1e-5 * sc.scale)
        cam = rec.cameras[image.camera_id]
        assert cam.model.name == "PINHOLE" and cam.width == W and cam.height == H
    assert rec.compute_mean_reprojection_error() < 1.0


# ---------------------------------------------------------------- command line
def test_synth_command_writes_the_layout(tmp_path):
    from ibmvs_cli.main import cli

    out = tmp_path / "synth"
    res = CliRunner().invoke(cli, ["synth", "--out", str(out), "--kind", "room", "--views", "3", "--size", "48x32", "--seed", "2", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    names = [f"{i:04d}" for i in range(3)]
    for n in names:
        assert (out / "images" / f"{n}.png").is_file()
        assert (out / "gt" / "depth" / f"{n}.pfm").is_file() and (out / "gt" / "depth" / f"{n}.npy").is_file()
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (out / "sparse" / "0" / f).is_file()
    assert (out / "gt" / "points.ply").is_file()
    info = json.loads((out / "gt" / "scene.json").read_text())
    assert info["config"]["width"] == 48 and info["config"]["num_views"] == 3
    from PIL import Image as PILImage

    assert PILImage.open(out / "images" / "0000.png").size == (48, 32)
    model = read_model(out / "sparse" / "0")
    assert [im.name for im in model.images.values()] == [f"{n}.png" for n in names]


@pytest.mark.parametrize("args", [["--size", "64"], ["--kind", "forest"], ["--views", "0"]])
def test_synth_command_bad_arguments_one_line_exit_2(tmp_path, args):
    res = subprocess.run(
        [sys.executable, "-m", "ibmvs_cli", "synth", "--out", str(tmp_path / "x"), "--device", "cpu", *args],
        capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr


# ---------------------------------------------------------------- GPU
@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_renders_the_same_scene_as_cpu():
    cfg = SynthConfig(kind="room", num_views=2, width=96, height=72, seed=9, photometric_variation=False)
    a, b = generate_scene(cfg, "cpu"), generate_scene(cfg, "cuda")
    da, db = a.depths, b.depths.cpu()
    both = (da > 0) & (db > 0)
    assert ((da > 0) == (db > 0)).double().mean() > 0.995
    assert (((da - db).abs() / da.clamp_min(1e-12))[both] < 1e-4).double().mean() > 0.995
    assert (a.images - b.images.cpu()).abs().mean() < 2e-3
