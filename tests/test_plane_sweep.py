"""The classical plane-sweep baseline: NCC and depth of an analytically rendered plane."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ibmvs.baselines import plane_depths, plane_sweep_depth, windowed_ncc
from ibmvs.baselines.plane_sweep import to_grey

H, W, F_PX = 48, 64, 60.0
K = np.array([[F_PX, 0, W / 2], [0, F_PX, H / 2], [0, 0, 1.0]])


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * x + (1 - math.cos(angle)) * x @ x


def texture(X, Y, seed=0):
    """A smooth random texture on the plane: a sum of sinusoids of the plane coordinates."""
    rng = np.random.default_rng(seed)
    out = np.zeros_like(X)
    for _ in range(12):
        w = rng.normal(size=2) * 40.0  # ~ a few pixels per period at the test's scale
        out += rng.uniform(0.2, 1.0) * np.sin(w[0] * X + w[1] * Y + rng.uniform(0, 2 * math.pi))
    return out


def render_plane(R, t, d0, seed=0):
    """Greyscale image [H, W] of the plane z_ref = d0 seen by the camera ``X_cam = R X_ref + t``.

    Each pixel centre's ray is intersected with the plane exactly (float64) and the texture is
    evaluated at the hit: the reference image warped by the plane's homography, without resampling.
    """
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T  # camera frame
    C = -R.T @ t  # camera centre in the reference frame
    dirs = rays @ R  # R^T applied to every ray
    lam = (d0 - C[2]) / dirs[..., 2]
    P = C + lam[..., None] * dirs
    return texture(P[..., 0], P[..., 1], seed)


def rgb(grey):
    return torch.tensor(np.repeat(grey[None], 3, 0), dtype=torch.float32)


def make_rig(d0=2.0, S=2):
    srcs = []
    for s in range(S):
        angle = 2 * math.pi * s / S
        C = np.array([0.4 * math.cos(angle), 0.25 * math.sin(angle), 0.05])
        R = rotation([math.sin(angle), -math.cos(angle), 0.0], -0.1)  # turned a little towards the plane
        srcs.append((R, -R @ C))
    ref = rgb(render_plane(np.eye(3), np.zeros(3), d0))
    src = torch.stack([rgb(0.7 * render_plane(R, t, d0) + 0.2 * (s + 1)) for s, (R, t) in enumerate(srcs)])
    Rs = torch.tensor(np.stack([r for r, _ in srcs]), dtype=torch.float32)
    ts = torch.tensor(np.stack([t for _, t in srcs]), dtype=torch.float32)
    Kt = torch.tensor(K, dtype=torch.float32)
    return ref, src, Kt, Kt.expand(S, 3, 3).clone(), Rs, ts, srcs


@pytest.mark.parametrize("refine", [False, True])
def test_recovers_textured_fronto_parallel_plane(refine):
    d0, d_min, d_max, N = 2.0, 1.0, 5.0, 48
    ref, src, Kr, Ks, Rs, ts, srcs = make_rig(d0)
    depth = plane_sweep_depth(ref, src, Kr, Ks, Rs, ts, d_min, d_max, num_planes=N, window=7, refine=refine)
    assert depth.shape == (H, W) and depth.dtype == torch.float32
    step = (1 / d_min - 1 / d_max) / (N - 1)  # plane spacing in inverse depth
    err = (1.0 / depth - 1.0 / d0).abs() / step  # error in plane spacings
    # evaluate where every source sees the plane (the reference pixels' projections are inside)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    X = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T * d0
    seen = np.ones((H, W), bool)
    for R, t in srcs:
        x = (X @ R.T + t) @ K.T
        u, v = x[..., 0] / x[..., 2], x[..., 1] / x[..., 2]
        seen &= (u > 4) & (u < W - 4) & (v > 4) & (v < H - 4)
    seen[:3], seen[-3:], seen[:, :3], seen[:, -3:] = False, False, False, False
    assert seen.sum() > 0.4 * H * W
    e = err[torch.tensor(seen)]
    assert (e <= 1.0).float().mean().item() >= 0.97  # within the plane spacing
    if refine:  # the parabola fit goes well below the plane spacing on a true plane
        assert e.median().item() < 0.15
        assert (e <= 0.5).float().mean().item() >= 0.97
    else:  # winner-take-all: 1/d0 lies 0.375 spacings from the nearest plane (29.375 planes in)
        nearest = abs((1 / d_min - 1 / d0) / step - round((1 / d_min - 1 / d0) / step))
        assert nearest == pytest.approx(0.375)
        assert ((e - nearest).abs() < 1e-3).float().mean().item() >= 0.9


def test_wrong_range_does_not_find_the_plane_and_uses_the_range():
    """Swept range excluding the true depth: the estimate stays inside the range (a real failure mode)."""
    ref, src, Kr, Ks, Rs, ts, _ = make_rig(2.0)
    depth = plane_sweep_depth(ref, src, Kr, Ks, Rs, ts, 3.0, 6.0, num_planes=16)
    valid = depth > 0
    assert valid.any()
    assert depth[valid].min() >= 3.0 - 1e-4 and depth[valid].max() <= 6.0 + 1e-4


def test_no_source_sees_the_reference_gives_no_estimate():
    ref, src, Kr, Ks, _, _, _ = make_rig(2.0, S=1)
    R = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))[None]  # looking backwards: everything behind it
    depth = plane_sweep_depth(ref, src, Kr, Ks, R, torch.zeros(1, 3), 1.0, 5.0, num_planes=8)
    assert torch.equal(depth, torch.zeros(H, W))


def test_plane_depths_uniform_in_inverse_depth():
    d = plane_depths(0.5, 8.0, 5, dtype=torch.float64)
    inv = 1 / d
    torch.testing.assert_close(inv[1:] - inv[:-1], torch.full((4,), (1 / 8 - 1 / 0.5) / 4, dtype=torch.float64))
    assert d[0].item() == pytest.approx(0.5) and d[-1].item() == pytest.approx(8.0)


# ----------------------------------------------------------------------------------- NCC
def ncc_reference(a, b, i, j, r):
    """float64 NCC of the (2r+1)^2 patch at (i, j), away from the borders."""
    pa = a[i - r:i + r + 1, j - r:j + r + 1].ravel()
    pb = b[i - r:i + r + 1, j - r:j + r + 1].ravel()
    pa, pb = pa - pa.mean(), pb - pb.mean()
    return (pa * pb).mean() / math.sqrt(pa.var() * pb.var())


def test_ncc_matches_float64_definition_and_is_gain_offset_invariant():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 1, 20, 24, generator=g, dtype=torch.float64)
    b = 0.5 * a + 0.5 * torch.rand(1, 1, 20, 24, generator=g, dtype=torch.float64)
    ncc = windowed_ncc(a, b, window=5, eps=0.0)
    an, bn = a[0, 0].numpy(), b[0, 0].numpy()
    for i, j in [(2, 2), (7, 11), (17, 21), (10, 3)]:
        assert ncc[0, 0, i, j].item() == pytest.approx(ncc_reference(an, bn, i, j, 2), abs=1e-9)
    # gain and offset on either image change nothing, anywhere (reflect padding keeps borders affine too)
    torch.testing.assert_close(windowed_ncc(3.0 * a + 0.7, b, 5, eps=0.0), ncc, rtol=0, atol=1e-9)
    torch.testing.assert_close(windowed_ncc(a, 0.2 * b - 4.0, 5, eps=0.0), ncc, rtol=0, atol=1e-9)
    torch.testing.assert_close(windowed_ncc(a, 2.0 * a + 1.0, 5, eps=0.0), torch.ones_like(ncc), rtol=0, atol=1e-9)
    torch.testing.assert_close(windowed_ncc(a, -a, 5, eps=0.0), -torch.ones_like(ncc), rtol=0, atol=1e-9)


def test_plane_sweep_is_invariant_to_source_exposure():
    ref, src, Kr, Ks, Rs, ts, _ = make_rig(2.0)
    d1 = plane_sweep_depth(ref, src, Kr, Ks, Rs, ts, 1.0, 5.0, num_planes=24)
    d2 = plane_sweep_depth(ref, 1.8 * src + 0.3, Kr, Ks, Rs, ts, 1.0, 5.0, num_planes=24)
    assert ((d1 - d2).abs() < 1e-3).float().mean().item() > 0.99


def test_grey_and_shape_checks():
    x = torch.rand(2, 3, 4, 5)
    torch.testing.assert_close(to_grey(x)[:, 0], 0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])
    ref, src, Kr, Ks, Rs, ts, _ = make_rig(2.0)
    with pytest.raises(ValueError, match="src_images"):
        plane_sweep_depth(ref, src[0], Kr, Ks, Rs, ts, 1.0, 5.0)
    with pytest.raises(ValueError, match="depth_min"):
        plane_sweep_depth(ref, src, Kr, Ks, Rs, ts, 5.0, 1.0)
    with pytest.raises(ValueError, match="window"):
        windowed_ncc(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8), window=4)
