"""Fusion by geometric consistency, against an analytic scene rendered here in float64.

The scene: a finite square plane ``z = 0`` (``|x|, |y| <= 2``) and a sphere floating above it,
seen by four cameras 3.2 units away. Depth maps are exact z-depths by ray intersection computed
in this file (independent of ``ibmvs``); the library gets them in float32.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ibmvs.errors import IbmvsError
from ibmvs.fusion import (
    DEFAULT_PRESET,
    FusionConfig,
    Visibility,
    check_geometric_consistency,
    fuse_point_cloud,
    normals_from_depth,
    sample_depth,
)

H, W = 48, 64
K = np.array([[58.0, 0.0, 31.7], [0.0, 57.0, 24.3], [0.0, 0.0, 1.0]])
PLANE_HALF = 2.0
SPHERE_C = np.array([0.2, -0.1, 0.65])
SPHERE_R = 0.4
PLANE, SPHERE = 1, 2  # surface labels (0: nothing hit)


# ----------------------------------------------------------------------------- the analytic scene
def look_at(C, target, up=(0.0, 0.0, 1.0)):
    """cam_from_world (R, t) of a camera at C looking at target (image y down)."""
    z = target - C
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ C


def pixel_grid():
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    return np.stack([u, v], -1)


def cast(R, t, uv):
    """Exact z-depth and surface label through pixel positions ``uv [..., 2]`` (0 depth: miss)."""
    C = -R.T @ t
    rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T  # z = 1
    dirs = rays @ R  # R^T ray: world direction, scaled so that the parameter is the z-depth
    with np.errstate(divide="ignore", invalid="ignore"):
        s_plane = -C[2] / dirs[..., 2]
    X = C + s_plane[..., None] * dirs
    on_plane = (s_plane > 0) & (np.abs(X[..., 0]) <= PLANE_HALF) & (np.abs(X[..., 1]) <= PLANE_HALF)
    depth = np.where(on_plane, s_plane, np.inf)
    label = np.where(on_plane, PLANE, 0)
    oc = C - SPHERE_C
    a = (dirs**2).sum(-1)
    b = 2 * (dirs * oc).sum(-1)
    c = oc @ oc - SPHERE_R**2
    disc = b * b - 4 * a * c
    s_sphere = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit = (disc >= 0) & (s_sphere > 0) & (s_sphere < depth)
    depth = np.where(hit, s_sphere, depth)
    label = np.where(hit, SPHERE, label)
    return np.where(np.isfinite(depth), depth, 0.0), label


def world_points(R, t, depth):
    """``[H, W, 3]`` world points of a depth map (float64)."""
    rays = np.concatenate([pixel_grid(), np.ones((H, W, 1))], -1) @ np.linalg.inv(K).T
    return (rays * depth[..., None] - t) @ R


def interior(label):
    """Pixels whose 3x3 neighbourhood lies on the same surface (no edge within a pixel)."""
    p = np.pad(label, 1, constant_values=0)
    ok = label > 0
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ok &= p[1 + di : 1 + di + H, 1 + dj : 1 + dj + W] == label
    return ok


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


@pytest.fixture(scope="module")
def scene():
    cams = []
    for az in (-50.0, -20.0, 10.0, 40.0):
        a, el = np.radians(az), np.radians(55.0)
        C = 3.2 * np.array([np.cos(el) * np.sin(a), -np.cos(el) * np.cos(a), np.sin(el)])
        cams.append(look_at(C, np.array([0.0, 0.0, 0.3])))
    rendered = [cast(R, t, pixel_grid()) for R, t in cams]
    depth64 = np.stack([d for d, _ in rendered])
    labels = np.stack([lab for _, lab in rendered])
    neighbours = [[s for s in range(4) if s != r] for r in range(4)]
    return {
        "cams": cams,
        "depth64": depth64,
        "labels": labels,
        "depths": torch.tensor(depth64, dtype=torch.float32),
        "Ks": torch.tensor(np.stack([K] * 4)),
        "Rs": torch.tensor(np.stack([R for R, _ in cams])),
        "ts": torch.tensor(np.stack([t for _, t in cams])),
        "neighbours": neighbours,
    }


def truly_visible(scene, r, clean_only=False):
    """Per pixel of view r, how many neighbours see its true point (exact ray casting).

    With ``clean_only``, only views where the point falls in an interior pixel count.
    """
    R, t = scene["cams"][r]
    depth = scene["depth64"][r]
    X = world_points(R, t, depth)
    count = np.zeros((H, W), dtype=int)
    for s in scene["neighbours"][r]:
        R_s, t_s = scene["cams"][s]
        p = (X @ R_s.T + t_s) @ K.T
        z = p[..., 2]
        uv = p[..., :2] / z[..., None]
        inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
        d_s, _ = cast(R_s, t_s, uv)
        seen = inside & (depth > 0) & (np.abs(d_s - z) < 1e-6 * z)
        if clean_only:
            i = np.clip(np.floor(uv[..., 1]).astype(int), 0, H - 1)
            j = np.clip(np.floor(uv[..., 0]).astype(int), 0, W - 1)
            seen &= interior(scene["labels"][s])[i, j]
        count += seen
    return count


def run_check(scene, depths=None, **cfg):
    return check_geometric_consistency(
        scene["depths"] if depths is None else depths, scene["Ks"], scene["Rs"], scene["ts"],
        scene["neighbours"], FusionConfig(**cfg),
    )


def fuse(scene, cfg, depths=None, images=None, confidences=None):
    if images is None:
        images = torch.rand(4, 3, H, W, generator=torch.Generator().manual_seed(0))
    return fuse_point_cloud(scene["depths"] if depths is None else depths, scene["Ks"], scene["Rs"], scene["ts"],
                            images, scene["neighbours"], cfg, confidences=confidences)


def noisy_block(scene, view=1, rows=slice(10, 34), cols=slice(18, 46), low=0.05, high=0.3, seed=0):
    """Depths with view ``view``'s block multiplied by 1 +- U(low, high)."""
    g = np.random.default_rng(seed)
    d = scene["depth64"].copy()
    block = d[view, rows, cols]
    noise = g.uniform(low, high, block.shape) * g.choice([-1.0, 1.0], block.shape)
    d[view, rows, cols] = block * (1 + noise)
    return torch.tensor(d, dtype=torch.float32)


def surface_distance(X):
    """Distance of world points ``[N, 3]`` to the analytic surface."""
    in_square = (np.abs(X[:, 0]) <= PLANE_HALF) & (np.abs(X[:, 1]) <= PLANE_HALF)
    to_plane = np.where(in_square, np.abs(X[:, 2]), np.inf)
    return np.minimum(to_plane, np.abs(np.linalg.norm(X - SPHERE_C, axis=1) - SPHERE_R))


def angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


# ----------------------------------------------------------------------------- config
def test_presets_are_the_papers_values():
    expected = {"eth3d_high": (1, 1.0), "eth3d_low": (3, 0.1), "dtu": (3, 0.25),
                "tnt_intermediate": (4, 0.5), "tnt_advanced": (3, 0.5)}
    for name, (s_g, g) in expected.items():
        cfg = FusionConfig.preset(name)
        assert (cfg.min_consistent_views, cfg.reproj_error, cfg.rel_depth_error) == (s_g, g, 0.01)
        assert cfg.confidence_threshold is None
    default = FusionConfig.preset("default")
    assert default == FusionConfig() == FusionConfig.preset(DEFAULT_PRESET)
    assert (default.min_consistent_views, default.reproj_error) == expected[DEFAULT_PRESET]
    over = FusionConfig.preset("dtu", reproj_error=0.7, min_consistent_views=None, confidence_threshold=0.2)
    assert (over.min_consistent_views, over.reproj_error, over.confidence_threshold) == (3, 0.7, 0.2)


@pytest.mark.parametrize("bad", [
    {"min_consistent_views": 0}, {"min_consistent_views": 2.5}, {"min_consistent_views": True},
    {"reproj_error": 0.0}, {"reproj_error": float("nan")}, {"rel_depth_error": -0.01},
    {"confidence_threshold": float("inf")}, {"interpolation": "cubic"}, {"edge_angle_deg": 90.0},
])
def test_validate_rejects_bad_settings(bad):
    with pytest.raises(IbmvsError) as err:
        FusionConfig(**bad).validate()
    assert "\n" not in str(err.value) and "fusion" in str(err.value)


def test_unknown_preset_or_setting_is_a_one_line_error():
    with pytest.raises(IbmvsError, match="unknown fusion preset 'eth3d'.*dtu"):
        FusionConfig.preset("eth3d")
    with pytest.raises(IbmvsError, match="unknown fusion setting"):
        FusionConfig.preset("dtu", g=1.0)


# ----------------------------------------------------------------------------- sampling
def test_sample_depth_is_exact_for_planes_and_respects_validity():
    # a plane's inverse depth is affine in (u, v): H = a u + b v + c
    v, u = np.meshgrid(np.arange(6) + 0.5, np.arange(7) + 0.5, indexing="ij")
    inv = 0.3 + 0.01 * u - 0.02 * v
    depth = torch.tensor(1.0 / inv)
    g = np.random.default_rng(1)
    uv = np.stack([g.uniform(0, 7, 200), g.uniform(0, 6, 200)], -1)  # includes the outer half pixel
    d, ok = sample_depth(depth, torch.tensor(uv), "inverse_depth")
    assert ok.all()
    np.testing.assert_allclose(d.numpy(), 1.0 / (0.3 + 0.01 * uv[:, 0] - 0.02 * uv[:, 1]), rtol=1e-12)
    # nearest: the pixel the position lies in
    d, ok = sample_depth(depth, torch.tensor(uv), "nearest")
    rows, cols = np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)
    np.testing.assert_array_equal(d.numpy(), (1.0 / inv)[rows, cols])
    # outside the image, NaN positions and invalid taps are not ok
    probe = torch.tensor([[-0.01, 3.0], [7.0, 3.0], [3.0, 6.0], [float("nan"), 1.0], [1.9, 1.9], [2.6, 2.6]])
    holed = depth.clone()
    holed[2, 2] = 0.0  # pixel centre (2.5, 2.5): a tap of the last two probes; nearest of the last one
    for mode in ("inverse_depth", "depth"):
        d, ok = sample_depth(holed, probe, mode)
        assert ok.tolist() == [False] * 6 and (d == 0).all()
    _, ok = sample_depth(holed, probe, "nearest")
    assert ok.tolist() == [False, False, False, False, True, False]


# ----------------------------------------------------------------------------- (a) perfect depths
@pytest.mark.parametrize("s_g", [1, 2, 3])
def test_perfect_depths_keep_visible_pixels_on_the_surface(scene, s_g):
    mask, fused, n_cons, diag = run_check(scene, min_consistent_views=s_g, reproj_error=0.5)
    depth, labels = scene["depth64"], scene["labels"]
    for r in range(4):
        m = mask[r].numpy()
        n_clean, n_seen = truly_visible(scene, r, clean_only=True), truly_visible(scene, r)
        clean = (n_clean >= s_g) & interior(labels[r])
        assert clean.sum() > 500
        assert m[clean].all(), f"view {r}: {(~m[clean]).sum()} cleanly visible pixels rejected"
        assert (m & (n_seen < s_g)).sum() <= 0.005 * (depth[r] > 0).sum()
        assert (n_cons[r].numpy()[m] >= s_g).all()
    m = mask.numpy()
    assert not m[depth <= 0].any()
    # fused depth: on the plane exact to float precision (inverse depth is affine there and no
    # reading mixes surfaces across an edge); everywhere within the depth threshold
    rel = np.abs(fused.numpy().astype(np.float64) - depth) / np.where(depth > 0, depth, 1.0)
    assert rel[m & (labels == PLANE)].max() < 1e-5
    assert rel[m].max() < 0.01
    assert np.median(rel[m & (labels == SPHERE)]) < 1e-3
    assert (fused.numpy()[~m] == 0).all()
    # diagnostics partition the pixels
    d = diag.to_dict()
    parts = ("invalid_depth", "low_confidence", "not_visible", "reproj_error", "depth_error",
             "reproj_and_depth_error", "kept")
    assert sum(d[k] for k in parts) == d["total_pixels"] == 4 * H * W
    assert d["invalid_depth"] == (depth <= 0).sum() and d["kept"] == m.sum()
    assert sum(v.kept for v in diag.per_view) == d["kept"]
    assert d["pairs_tested"] == 3 * (depth > 0).sum()


def test_fused_points_lie_on_the_analytic_surface(scene):
    cloud = fuse(scene, FusionConfig(min_consistent_views=2, reproj_error=0.5))
    X = cloud.xyz.astype(np.float64)
    lab = np.concatenate([scene["labels"][r][cloud.per_view_masks[r]] for r in range(4)])
    depth = np.concatenate([scene["depth64"][r][cloud.per_view_masks[r]] for r in range(4)])
    plane_dist = np.abs(X[lab == PLANE, 2]) / depth[lab == PLANE]
    sphere_dist = np.abs(np.linalg.norm(X[lab == SPHERE] - SPHERE_C, axis=1) - SPHERE_R) / depth[lab == SPHERE]
    assert len(plane_dist) > 4000 and len(sphere_dist) > 400
    assert plane_dist.max() < 1e-4
    assert np.median(sphere_dist) < 1e-3
    assert max(plane_dist.max(), sphere_dist.max()) < 0.01  # at most the depth threshold along the ray


# ----------------------------------------------------------------------------- (b) bad depths rejected
def test_noisy_region_is_rejected_and_attributed(scene):
    rows, cols = slice(10, 34), slice(18, 46)
    noisy = noisy_block(scene, rows=rows, cols=cols)
    clean_mask, _, _, clean_diag = run_check(scene, min_consistent_views=1, reproj_error=1.0)
    mask, _, _, diag = run_check(scene, depths=noisy, min_consistent_views=1, reproj_error=1.0)
    was_kept = clean_mask[1, rows, cols].sum().item()
    assert was_kept > 300
    # a few noisy points may have landed on another true surface (a sphere pixel pushed back onto
    # the plane behind it): those are consistent, and rightly kept; none float between surfaces
    still = mask[1].numpy() & (noisy[1].numpy() != scene["depth64"][1].astype(np.float32))
    assert still.sum() <= 0.03 * was_kept
    R, t = scene["cams"][1]
    X = world_points(R, t, noisy[1].numpy().astype(np.float64))[still]
    assert (surface_distance(X) < 0.01 * noisy[1].numpy()[still]).all()
    before, after = clean_diag.per_view[1], diag.per_view[1]
    assert after.invalid_depth == before.invalid_depth and after.low_confidence == 0
    errors = lambda d: d.reproj_error + d.depth_error + d.reproj_and_depth_error  # noqa: E731
    assert errors(after) - errors(before) >= 0.8 * was_kept
    assert after.not_visible - before.not_visible < 0.2 * was_kept
    assert after.pairs_depth_fail - before.pairs_depth_fail >= was_kept
    # other views lose at most the pixels that only view 1 confirmed
    assert diag.kept >= clean_diag.kept - was_kept - 2 * (rows.stop - rows.start) * (cols.stop - cols.start)


def test_diagnostics_name_the_binding_threshold(scene):
    noisy = noisy_block(scene, view=1, rows=slice(0, H), cols=slice(0, W))
    # reprojection test disabled in effect: the depth test rejects them
    _, _, _, diag = run_check(scene, depths=noisy, min_consistent_views=1, reproj_error=1e6)
    v = diag.per_view[1]
    assert v.depth_error > 0.8 * v.valid_pixels and v.reproj_error == 0 and v.reproj_and_depth_error == 0
    # depth test disabled in effect: the reprojection test rejects them
    _, _, _, diag = run_check(scene, depths=noisy, min_consistent_views=1, reproj_error=0.5, rel_depth_error=1e6)
    v = diag.per_view[1]
    assert v.reproj_error > 0.8 * v.valid_pixels and v.depth_error == 0 and v.reproj_and_depth_error == 0
    assert v.main_rejection() == "reproj_error"
    assert "reprojection" in v.explain(FusionConfig(reproj_error=0.5)) and "\n" not in v.explain()


def test_too_few_source_views_is_reported(scene):
    nb = [[1], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    mask, _, _, diag = check_geometric_consistency(scene["depths"], scene["Ks"], scene["Rs"], scene["ts"], nb,
                                                   FusionConfig(min_consistent_views=2))
    assert not mask[0].any() and mask[1:].any()
    assert diag.views_with_too_few_sources == 1 and diag.per_view[0].not_visible == diag.per_view[0].valid_pixels
    cfg = FusionConfig(min_consistent_views=2)
    assert "fewer source views than S_g=2" in diag.per_view[0].explain(cfg)


# ----------------------------------------------------------------------------- (c) normals
def test_normals_match_the_plane_and_the_sphere(scene):
    n = normals_from_depth(scene["depths"], scene["Ks"]).numpy().astype(np.float64)  # batched [V, H, W, 3]
    for r in range(4):
        R, t = scene["cams"][r]
        lab, inner = scene["labels"][r], interior(scene["labels"][r])
        X_cam = world_points(R, t, scene["depth64"][r]) @ R.T + t
        nr = n[r]
        valid = np.abs(nr).sum(-1) > 0
        assert valid[lab == PLANE].mean() > 0.99 and valid[lab == 0].sum() == 0
        np.testing.assert_allclose(np.linalg.norm(nr[valid], axis=-1), 1.0, atol=1e-5)
        assert ((nr * X_cam).sum(-1)[valid] < 0).all()  # facing the camera
        plane_n = R @ np.array([0.0, 0.0, 1.0])  # cameras are above the plane: +z faces them
        assert angle_deg(nr[(lab == PLANE) & valid], plane_n).max() < 1.0
        radial = X_cam - (R @ SPHERE_C + t)
        sel = (lab == SPHERE) & inner
        assert sel.sum() > 100
        assert np.median(angle_deg(nr[sel], radial[sel])) < 1.0 and angle_deg(nr[sel], radial[sel]).max() < 5.0
        single = normals_from_depth(scene["depths"][r], scene["Ks"][r]).numpy()
        np.testing.assert_allclose(single, n[r], atol=1e-6)


def test_normals_use_one_sided_differences_at_edges_and_drop_isolated_pixels():
    Kt = torch.tensor([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    step = torch.full((24, 32), 2.0)
    step[:, 16:] = 3.0  # a depth edge: both sides are fronto-parallel planes
    n = normals_from_depth(step, Kt)
    np.testing.assert_allclose(n.numpy().reshape(-1, 3), np.tile([0.0, 0.0, -1.0], (24 * 32, 1)), atol=1e-6)
    checker = 2.0 + (torch.arange(24)[:, None] + torch.arange(32)[None, :]) % 2  # every neighbour across an edge
    assert (normals_from_depth(checker.float(), Kt) == 0).all()
    holes = torch.full((24, 32), 2.0)
    holes[5, 5] = 0.0
    holes[10, :] = float("nan")
    n = normals_from_depth(holes, Kt)
    assert (n[5, 5] == 0).all() and (n[10] == 0).all() and (n[4, 5] != 0).any() and (n[11, 7] != 0).any()
    with pytest.raises(ValueError):
        normals_from_depth(torch.ones(2, 3, 4, 5), Kt)


def test_cloud_normals_are_world_frame(scene):
    cloud = fuse(scene, FusionConfig(min_consistent_views=2))
    lab = np.concatenate([scene["labels"][r][cloud.per_view_masks[r]] for r in range(4)])
    n = cloud.normals.astype(np.float64)
    valid = np.abs(n).sum(-1) > 0
    assert valid.mean() > 0.99
    assert np.percentile(angle_deg(n[(lab == PLANE) & valid], np.array([0.0, 0.0, 1.0])), 99) < 1.0
    sph = (lab == SPHERE) & valid
    assert np.median(angle_deg(n[sph], cloud.xyz[sph] - SPHERE_C)) < 2.0


# ----------------------------------------------------------------------------- (d) monotonic thresholds
def test_thresholds_act_monotonically(scene):
    g = np.random.default_rng(3)
    noise = 0.003 * g.standard_normal(scene["depth64"].shape)
    noisy = torch.tensor(scene["depth64"] * (1 + noise), dtype=torch.float32)
    masks = [run_check(scene, depths=noisy, min_consistent_views=s, reproj_error=0.5)[0] for s in (1, 2, 3)]
    for loose, strict in zip(masks, masks[1:]):
        assert not (strict & ~loose).any() and strict.sum() < loose.sum()
    masks = [run_check(scene, depths=noisy, min_consistent_views=2, reproj_error=e)[0] for e in (0.1, 0.25, 0.5, 1.0)]
    for strict, loose in zip(masks, masks[1:]):
        assert not (strict & ~loose).any() and strict.sum() < loose.sum()
    masks = [run_check(scene, depths=noisy, min_consistent_views=2, reproj_error=1.0, rel_depth_error=e)[0]
             for e in (0.002, 0.005, 0.01)]
    for strict, loose in zip(masks, masks[1:]):
        assert not (strict & ~loose).any() and strict.sum() < loose.sum()


# ----------------------------------------------------------------------------- (e) visibility
def test_visibility_lists_reference_and_agreeing_views(scene):
    _, _, n_cons, _ = run_check(scene, min_consistent_views=1, reproj_error=0.5)
    cloud = fuse(scene, FusionConfig(min_consistent_views=1, reproj_error=0.5))
    assert len(cloud.visibility) == len(cloud) == cloud.per_view_masks.sum()
    start = 0
    for r in range(4):
        counts = n_cons[r].numpy()[cloud.per_view_masks[r]]
        for k in range(cloud.points_per_view[r]):
            vis = cloud.visibility[start + k]
            assert vis.dtype == np.uint32 and vis[0] == r and len(vis) == 1 + counts[k]
            assert len(set(vis.tolist())) == len(vis) and set(vis[1:].tolist()) <= set(scene["neighbours"][r])
        start += cloud.points_per_view[r]
    # every agreeing view really sees the point: exact depth of that view there matches
    g = np.random.default_rng(0)
    for i in g.choice(len(cloud), 300, replace=False):
        X = cloud.xyz[i].astype(np.float64)
        for s in cloud.visibility[i][1:]:
            R_s, t_s = scene["cams"][s]
            p = K @ (R_s @ X + t_s)
            d_s, _ = cast(R_s, t_s, (p[:2] / p[2])[None])
            assert abs(d_s[0] - p[2]) < 0.01 * p[2]
    counts, flat = cloud.visibility_flat()
    assert counts.sum() == len(flat) and (flat[: counts[0]] == cloud.visibility[0]).all()
    as_list = list(cloud.visibility)
    assert len(as_list) == len(cloud) and (as_list[-1] == cloud.visibility[-1]).all()
    assert all((a == b).all() for a, b in zip(as_list[5:9], cloud.visibility[5:9]))
    with pytest.raises(IndexError):
        cloud.visibility[len(cloud)]
    with pytest.raises(ValueError):
        Visibility(np.array([2, 1]), np.array([0, 1], dtype=np.uint32))


# ----------------------------------------------------------------------------- (f) confidence
def test_confidence_threshold_drops_low_confidence_pixels(scene):
    conf = torch.rand(4, H, W, generator=torch.Generator().manual_seed(5))
    base, _, _, _ = run_check(scene, min_consistent_views=2)
    cfg = FusionConfig(min_consistent_views=2, confidence_threshold=0.4)
    mask, _, _, diag = check_geometric_consistency(scene["depths"], scene["Ks"], scene["Rs"], scene["ts"],
                                                   scene["neighbours"], cfg, confidences=conf)
    assert torch.equal(mask, base & (conf >= 0.4))
    valid = scene["depths"] > 0
    assert diag.low_confidence == (valid & (conf < 0.4)).sum().item() > 0
    cloud = fuse(scene, cfg, confidences=conf)
    assert (cloud.per_view_masks == mask.numpy()).all()
    with pytest.raises(ValueError, match="confidence"):
        run_check(scene, confidence_threshold=0.4)


# ----------------------------------------------------------------------------- (g) determinism, order
def test_output_is_deterministic_in_view_then_row_major_order(scene):
    images = torch.rand(4, 3, H, W, generator=torch.Generator().manual_seed(9))
    cfg = FusionConfig(min_consistent_views=2)
    a, b = fuse(scene, cfg, images=images), fuse(scene, cfg, images=images)
    for field in ("xyz", "normals", "rgb", "per_view_masks", "fused_depths", "points_per_view"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert all((x == y).all() for x, y in zip(a.visibility, b.visibility))
    # independent float64 back-projection of the fused depths, view by view, row-major
    start = 0
    for r in range(4):
        R, t = scene["cams"][r]
        m = a.per_view_masks[r]
        X = world_points(R, t, a.fused_depths[r].astype(np.float64))[m]
        n = a.points_per_view[r]
        assert n == m.sum()
        np.testing.assert_allclose(a.xyz[start : start + n], X, atol=1e-5)
        expected_rgb = np.round(images[r].permute(1, 2, 0).double().numpy()[m] * 255).astype(np.uint8)
        np.testing.assert_array_equal(a.rgb[start : start + n], expected_rgb)
        start += n
    assert a.xyz.dtype == np.float32 and a.normals.dtype == np.float32 and a.rgb.dtype == np.uint8


def test_uint8_images_give_their_colours(scene):
    images = torch.randint(0, 256, (4, 3, H, W), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    cloud = fuse(scene, FusionConfig(min_consistent_views=3), images=images)
    m = cloud.per_view_masks[0]
    np.testing.assert_array_equal(cloud.rgb[: cloud.points_per_view[0]], images[0].permute(1, 2, 0).numpy()[m])


# ----------------------------------------------------------------------------- inputs, devices
def test_bad_inputs_are_rejected(scene):
    d, Ks, Rs, ts, nb = scene["depths"], scene["Ks"], scene["Rs"], scene["ts"], scene["neighbours"]
    cfg = FusionConfig()
    bad_calls = [
        (d[0], Ks, Rs, ts, nb), (d, Ks[:3], Rs, ts, nb), (d, Ks, Rs, ts[:, :2], nb), (d, Ks, Rs, ts, nb[:3]),
        (d, Ks, Rs, ts, [[0, 1]] + nb[1:]), (d, Ks, Rs, ts, [[1, 1]] + nb[1:]), (d, Ks, Rs, ts, [[4]] + nb[1:]),
    ]
    for args in bad_calls:
        with pytest.raises(ValueError):
            check_geometric_consistency(*args, cfg)
    with pytest.raises(ValueError, match="images"):
        fuse_point_cloud(d, Ks, Rs, ts, torch.zeros(4, 3, H, W - 1), nb, cfg)
    with pytest.raises(IbmvsError):
        check_geometric_consistency(d, Ks, Rs, ts, nb, FusionConfig(min_consistent_views=0))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(scene):
    cfg = FusionConfig(min_consistent_views=2)
    cpu = fuse(scene, cfg)
    images = torch.rand(4, 3, H, W, generator=torch.Generator().manual_seed(0))
    gpu = fuse_point_cloud(scene["depths"].cuda(), scene["Ks"].cuda(), scene["Rs"].cuda(), scene["ts"].cuda(),
                           images.cuda(), scene["neighbours"], cfg)
    # float32 rounding may flip a pixel sitting exactly on a threshold
    assert abs(len(gpu) - len(cpu)) <= 0.001 * len(cpu)
    same = (cpu.per_view_masks == gpu.per_view_masks).all()
    if same:
        np.testing.assert_allclose(gpu.xyz, cpu.xyz, atol=1e-5)
        np.testing.assert_allclose(gpu.normals, cpu.normals, atol=1e-4)
        np.testing.assert_array_equal(gpu.rgb, cpu.rgb)
