"""The IB-MVS network and its depth inference (pure-PyTorch path)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ibmvs import ops
from ibmvs.geometry import epipolar_sample_points, relative_pose
from ibmvs.model import IBMVS, LevelOutput, ModelConfig, ViewCameras, estimate_depth, load_model, save_checkpoint
from ibmvs.model.network import Features
from ibmvs.ops import _torch_impl


def look_at(center, target, up=(0.0, -1.0, 0.0)):
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target`` (float64 numpy)."""
    center, target, up = (np.asarray(v, float) for v in (center, target, up))
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def small_rig(S=2, H=32, W=48, f=40.0, baseline=0.15):
    """A reference camera and S sources around it, all looking at a point ~2 units away."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    Rr, tr = look_at([0, 0, 0], [0, 0, 2])
    srcs = [look_at([baseline * math.cos(2 * math.pi * s / S), 0.5 * baseline * math.sin(2 * math.pi * s / S), 0], [0, 0, 2])
            for s in range(S)]
    return K, (Rr, tr), srcs


def rig_cameras(K, ref, srcs, dtype=torch.float32):
    Rr, tr = (torch.tensor(x, dtype=torch.float64) for x in ref)
    Rs = torch.tensor(np.stack([s[0] for s in srcs]))
    ts = torch.tensor(np.stack([s[1] for s in srcs]))
    R, t = relative_pose(Rr, tr, Rs, ts)
    Kt = torch.tensor(K)
    S = len(srcs)
    return ViewCameras(Kt[None].to(dtype), Kt.expand(1, S, 3, 3).to(dtype), R[None].to(dtype), t[None].to(dtype))


# ----------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("S", [1, 4])
def test_forward_shapes_and_range(S):
    torch.manual_seed(0)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(S, 32, 48)
    cams = rig_cameras(K, ref, srcs)
    out = estimate_depth(model, torch.rand(1, 3, 32, 48), torch.rand(1, S, 3, 32, 48), cams,
                         torch.tensor([1.0]), torch.tensor([4.0]), iterations=3, return_history=True)
    assert out.depth.shape == (1, 1, 32, 48) and out.depth.dtype == torch.float32
    assert torch.isfinite(out.depth).all()
    # the hypothesis never leaves the range [d_min, d_max]
    assert out.depth.min() >= 1.0 - 1e-5 and out.depth.max() <= 4.0 + 1e-5
    assert len(out.history) == 3
    for lvl, size in zip(out.history[0].levels, [(8, 12), (16, 24), (32, 48)]):
        assert lvl.masks.shape == (1, S, *size) and lvl.weights_logit.shape == (1, S, *size)
        assert (lvl.masks >= 0).all() and (lvl.masks <= 1).all()
    assert out.history[0].per_source.shape == (1, S, 32, 48)


def test_odd_image_size_is_padded_and_cropped():
    torch.manual_seed(0)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(2, 37, 53)
    out = estimate_depth(model, torch.rand(1, 3, 37, 53), torch.rand(1, 2, 3, 37, 53), rig_cameras(K, ref, srcs),
                         torch.tensor([1.0]), torch.tensor([4.0]), iterations=2)
    assert out.depth.shape == (1, 1, 37, 53)
    assert torch.isfinite(out.depth).all()


def test_encode_rejects_unpadded_sizes():
    with pytest.raises(ValueError, match="multiples of 16"):
        IBMVS().encode(torch.rand(1, 3, 30, 48))


def test_bfloat16_autocast_runs_and_stays_close():
    torch.manual_seed(0)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(2, 32, 48)
    cams = rig_cameras(K, ref, srcs)
    args = (torch.rand(1, 3, 32, 48), torch.rand(1, 2, 3, 32, 48), cams, torch.tensor([1.0]), torch.tensor([4.0]), 2)
    ref_out = estimate_depth(model, *args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf = estimate_depth(model, *args)
    assert bf.depth.dtype == torch.float32  # the hypothesis is kept in float32
    rel = ((bf.depth - ref_out.depth).abs() / ref_out.depth).max().item()
    assert rel < 0.05


def test_batch_of_references_matches_single():
    torch.manual_seed(1)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(2, 32, 32)
    cams = rig_cameras(K, ref, srcs)
    imgs = torch.rand(2, 3, 32, 32)
    src = torch.rand(2, 2, 3, 32, 32)
    cams2 = ViewCameras(*(torch.cat([x, x]) for x in (cams.K_ref, cams.K_src, cams.R, cams.t)))
    both = estimate_depth(model, imgs, src, cams2, torch.tensor([1.0, 2.0]), torch.tensor([4.0, 6.0]), 2)
    one = estimate_depth(model, imgs[1:], src[1:], cams, torch.tensor([2.0]), torch.tensor([6.0]), 2)
    torch.testing.assert_close(both.depth[1:], one.depth, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("B,chunk", [(1, 1), (1, 2), (2, 3), (2, 1), (2, 2)])  # S = 3: (., 2) has a shorter last chunk
def test_source_chunks_give_the_same_decisions(one_cpu_thread, B, chunk):
    """IBMVS.source_chunk only splits the sources into batches: masks, W-Net outputs and depth unchanged."""
    torch.manual_seed(2)
    model = IBMVS(ModelConfig(fusion="wnet")).eval()
    S = 3
    K, ref, srcs = small_rig(S, 32, 48)
    cams = rig_cameras(K, ref, srcs)
    cams = ViewCameras(*(x.expand(B, *x.shape[1:]).contiguous() for x in (cams.K_ref, cams.K_src, cams.R, cams.t)))
    imgs, src = torch.rand(B, 3, 32, 48), torch.rand(B, S, 3, 32, 48)
    d_lo, d_hi = torch.tensor([1.0, 1.5])[:B], torch.tensor([4.0, 5.0])[:B]
    outs = {}
    for c in (0, chunk):
        model.source_chunk = c
        outs[c] = estimate_depth(model, imgs, src, cams, d_lo, d_hi, 3, return_history=True)
    a, b = outs[0], outs[chunk]
    for it_a, it_b in zip(a.history, b.history):
        for la, lb in zip(it_a.levels, it_b.levels):
            assert lb.masks.shape == la.masks.shape == (B, S, *la.masks.shape[-2:])
            torch.testing.assert_close(lb.masks, la.masks, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(lb.weights_logit, la.weights_logit, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.depth, a.depth, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(b.confidence, a.confidence, rtol=1e-5, atol=1e-6)


def test_source_chunk_is_ignored_when_training():
    """A context prepared with gradients runs all sources in one batch; without, in chunks."""
    torch.manual_seed(3)
    model = IBMVS().train()
    model.source_chunk = 1
    K, ref, srcs = small_rig(2, 32, 32)
    from ibmvs.model import Features

    calls = []
    hook = model.dnets[2].register_forward_hook(lambda m, inp, out: calls.append(out[0].shape[0]))
    try:
        for grad in (True, False):
            with torch.set_grad_enabled(grad):
                feats = model.encode(torch.rand(3, 3, 32, 32))
                ctx = model.prepare(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]),
                                    rig_cameras(K, ref, srcs))
                model.decide(ctx, torch.full((1, 1, 32, 32), 0.5))
    finally:
        hook.remove()
    assert calls == [2, 1, 1]


def test_auto_source_chunk():
    from ibmvs.model import auto_source_chunk

    assert auto_source_chunk(1312, 1984, 4) == 1  # the paper's ETH3D high-res setting
    assert auto_source_chunk(864, 1152, 4) == 2
    assert auto_source_chunk(512, 928, 4) == 4
    assert auto_source_chunk(480, 640, 2) == 2  # never more than the sources
    assert auto_source_chunk(8192, 8192, 4) == 1  # never fewer than one


@pytest.mark.parametrize("chunk,channels_last", [(1, False), (2, False), (2, True)])
def test_image_chunks_give_the_same_features(one_cpu_thread, chunk, channels_last):
    """IBMVS.image_chunk only splits the FPN batch (instance norm is per image): float64 features
    equal the one-batch ones, in the input's memory format; with gradients there is one batch."""
    torch.manual_seed(4)
    model = IBMVS().double().eval()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    if channels_last:
        model.to(memory_format=fmt)
    images = torch.rand(5, 3, 32, 48, dtype=torch.float64).contiguous(memory_format=fmt)
    with torch.no_grad():
        whole = model.encode(images)
        model.image_chunk = chunk
        parts = model.encode(images)
    for a, b in zip(whole.levels, parts.levels):
        assert b.shape == a.shape and b.is_contiguous(memory_format=fmt)
        torch.testing.assert_close(b, a, rtol=0, atol=1e-12)
    calls = []
    hook = model.fpn.register_forward_hook(lambda m, inp, out: calls.append(inp[0].shape[0]))
    try:
        model.encode(images)  # gradients on: one batch
        with torch.no_grad():
            model.encode(images)
    finally:
        hook.remove()
    assert calls == [5] + [min(chunk, 5 - i) for i in range(0, 5, chunk)]


def test_image_chunk_lowers_the_encoding_peak(one_cpu_thread):
    """Encoding one image at a time needs the FPN's intermediate maps of one image only; the
    features of all images are the floor. Measured with :func:`ibmvs.memtrace.trace_peak`."""
    from ibmvs.memtrace import trace_peak

    model = IBMVS().eval()
    images = torch.rand(5, 3, 64, 96)
    feature_bytes = 5 * 64 * 96 * 4 * (8 + 16 / 4 + 32 / 16)
    peaks = {}
    for chunk in (0, 1):
        model.image_chunk = chunk
        with torch.no_grad():
            _, peaks[chunk] = trace_peak(model.encode, images)
    assert peaks[0].peak_region == peaks[1].peak_region == "ibmvs.fpn"
    assert feature_bytes <= peaks[1].peak_bytes < 0.5 * peaks[0].peak_bytes
    assert peaks[0].end_bytes == peaks[1].end_bytes == feature_bytes  # what stays is the features


def test_auto_image_chunk():
    from ibmvs.model import auto_image_chunk

    assert auto_image_chunk(1312, 1984, 5) == 1
    assert auto_image_chunk(480, 640, 5) == 5


# ------------------------------------------------------------------- update rule and its sign
def oracle_decide(gt_inv_depth):
    """A perfect D-Net (B = 1 where the true depth is in front of the hypothesis) and W = 1."""

    def decide(ctx, H):
        masks = (gt_inv_depth > H).float().expand(ctx.B, ctx.S, *H.shape[-2:])
        return [LevelOutput(masks, torch.zeros_like(masks))]

    return decide


@pytest.mark.parametrize("fusion", ["wnet", "mean"])
def test_oracle_update_converges_with_right_steps(fusion):
    torch.manual_seed(0)
    model = IBMVS(ModelConfig(fusion=fusion)).eval()
    H, W, T = 16, 16, 9
    d_min, d_max = 0.5, 10.0
    gt_depth = torch.empty(1, 1, H, W).uniform_(d_min, d_max)
    gt_inv = 1.0 / gt_depth
    model.decide = oracle_decide(gt_inv)
    K, ref, srcs = small_rig(3, H, W)
    feats = model.encode(torch.rand(4, 3, H, W))
    from ibmvs.model import Features

    out = model.infer(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]),
                      rig_cameras(K, ref, srcs), torch.tensor([d_min]), torch.tensor([d_max]), T, return_history=True)
    R = (1 / d_max - 1 / d_min) / 2
    assert R < 0  # the paper's R is negative
    err = (out.inv_depth - gt_inv).abs()
    assert err.max().item() <= abs(R) / 2**T + 1e-6
    # every step moves towards the truth: B = 1 (true depth in front) must increase H (step towards the camera)
    for it, nxt in zip(out.history, out.history[1:] + [None]):
        H_t = it.inv_depth
        H_next = nxt.inv_depth if nxt is not None else out.inv_depth
        step_sign = torch.sign(H_next - H_t)
        want = torch.where(gt_inv > H_t, 1.0, -1.0)
        assert torch.equal(step_sign, want)
        assert torch.allclose((H_next - H_t).abs(), torch.full_like(H_t, abs(R) / 2 ** (it.t + 1)), rtol=1e-4)


def test_hypothesis_update_float64_definition():
    torch.manual_seed(0)
    B, S, H, W = 2, 3, 5, 4
    h = torch.rand(B, 1, H, W, dtype=torch.float64) + 0.5
    masks = torch.rand(B, S, H, W, dtype=torch.float64)
    w = torch.randn(B, S, H, W, dtype=torch.float64)
    step = torch.tensor([-0.1, -0.3], dtype=torch.float64)
    fused, per_source = _torch_impl.hypothesis_update(h, masks, w, step, "wnet")
    for b in range(B):
        for i in range(H):
            for j in range(W):
                hs = [h[b, 0, i, j].item() - step[b].item() * (2 * masks[b, s, i, j].item() - 1) for s in range(S)]
                ws = [math.exp(-w[b, s, i, j].item()) for s in range(S)]
                expect = sum(a * c for a, c in zip(ws, hs)) / sum(ws)
                assert abs(fused[b, 0, i, j].item() - expect) < 1e-12
                assert all(abs(per_source[b, s, i, j].item() - hs[s]) < 1e-12 for s in range(S))
    mean, _ = _torch_impl.hypothesis_update(h, masks, w, step, "mean")
    torch.testing.assert_close(mean, per_source.mean(1, keepdim=True))


def test_entropy_float64_definition():
    b = torch.tensor([0.5, 0.1, 0.9, 0.25, 1e-3], dtype=torch.float64)
    expect = torch.tensor([-(x * math.log(x) + (1 - x) * math.log(1 - x)) for x in b.tolist()], dtype=torch.float64)
    torch.testing.assert_close(ops.entropy(b, backend="torch"), expect, rtol=1e-12, atol=1e-12)
    assert abs(ops.entropy(torch.tensor([0.5], dtype=torch.float64)).item() - math.log(2)) < 1e-12
    # saturated masks stay finite (clamped), value and gradient
    x = torch.tensor([0.0, 1.0], dtype=torch.float64, requires_grad=True)
    e = ops.entropy(x, backend="torch")
    e.sum().backward()
    assert torch.isfinite(e).all() and torch.isfinite(x.grad).all() and (e < 1e-4).all()


# ------------------------------------------------------------------------ epipolar sampling
def test_epipolar_samples_hit_true_correspondence_on_a_plane():
    """Analytic plane z_world = 3 + 0.2 x: the centre tap at the true depth is the true match."""
    H, W = 24, 32
    K, ref, srcs = small_rig(2, H, W, f=30.0, baseline=0.3)
    Rr, tr = ref
    # reference pixel rays and their exact intersection with the plane (float64, numpy)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays_cam = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T  # z = 1
    C = -Rr.T @ tr
    rays_w = rays_cam @ Rr  # R^T applied to each row
    n, c0 = np.array([-0.2, 0.0, 1.0]), 3.0  # plane n.X = c0
    lam = (c0 - C @ n) / (rays_w @ n)
    Xw = C + lam[..., None] * rays_w
    depth = (Xw @ Rr.T + tr)[..., 2]
    cams = rig_cameras(K, ref, srcs, torch.float64)
    for s, (Rs, ts) in enumerate(srcs):
        Xs = Xw @ Rs.T + ts
        true_uv = (Xs @ K.T)[..., :2] / (Xs @ K.T)[..., 2:]
        inv = torch.tensor(1.0 / depth)[None, None]
        pts, front = epipolar_sample_points(inv, torch.linalg.inv(cams.K_ref), cams.K_src[:, s], cams.R[:, s], cams.t[:, s])
        pts = pts[0].numpy()
        assert front.all()
        np.testing.assert_allclose(pts[:, :, 12], true_uv, atol=1e-8)
        steps = np.diff(pts, axis=2)
        np.testing.assert_allclose(np.linalg.norm(steps, axis=-1), 1.0, atol=1e-9)  # one pixel apart
        np.testing.assert_allclose(steps, steps[:, :, :1].repeat(24, 2), atol=1e-9)  # collinear, same direction
        # the direction is the epipolar line's: the projection at another depth lies on it
        X2 = (rays_cam * (depth * 1.7)[..., None]) @ Rr  # same ray, other depth, world frame
        X2 = X2 + C
        x2 = (X2 @ Rs.T + ts) @ K.T
        uv2 = x2[..., :2] / x2[..., 2:]
        d = uv2 - true_uv
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        np.testing.assert_allclose(d, steps[:, :, 0], atol=1e-6)  # farther depth = positive direction


def naive_deform_conv(src, inv_depth, K_ref, K_src, R, t, weight, bias):
    """Per-pixel float64 loop: back-project, project, 25 bilinear taps on the epipolar line."""
    N, C, Hs, Ws = src.shape
    _, _, H, W = inv_depth.shape
    out = np.zeros((N, weight.shape[0], H, W))
    for n in range(N):
        Ki = np.linalg.inv(K_ref[n])
        for i in range(H):
            for j in range(W):
                X = Ki @ np.array([j + 0.5, i + 0.5, 1.0]) / inv_depth[n, 0, i, j]
                Xs = R[n] @ X + t[n]
                if Xs[2] <= 0:
                    out[n, :, i, j] = bias
                    continue
                x = K_src[n] @ Xs
                p = x[:2] / x[2]
                X2 = R[n] @ (X * 2.0) + t[n]
                x2 = K_src[n] @ X2
                u = x2[:2] / x2[2] - p
                u /= np.linalg.norm(u)
                acc = bias.copy()
                for k in range(25):
                    q = p + (k - 12) * u - 0.5  # to array coordinates
                    x0, y0 = math.floor(q[0]), math.floor(q[1])
                    fx, fy = q[0] - x0, q[1] - y0
                    val = np.zeros(C)
                    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
                        yy, xx = y0 + dy, x0 + dx
                        if 0 <= yy < Hs and 0 <= xx < Ws:
                            val += wgt * src[n, :, yy, xx]
                    acc += weight[:, :, k] @ val
                out[n, :, i, j] = acc
    return out


def test_deform_conv_reference_matches_naive_loop_float64():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    H, W, C, Cout = 6, 7, 3, 2
    K, ref, srcs = small_rig(2, H, W, f=8.0, baseline=0.6)
    cams = rig_cameras(K, ref, srcs, torch.float64)
    src = torch.randn(2, C, H, W, dtype=torch.float64)
    inv = torch.tensor(rng.uniform(0.05, 1.5, (2, 1, H, W)))
    # one pixel whose hypothesis lies behind source 0: a huge depth along a ray that exits behind
    weight = torch.randn(Cout, C, 25, dtype=torch.float64)
    bias = torch.randn(Cout, dtype=torch.float64)
    Kr = cams.K_ref.expand(2, 3, 3)
    got = _torch_impl.epipolar_deform_conv(src, inv, torch.linalg.inv(Kr), cams.K_src[0], cams.R[0], cams.t[0], weight, bias)
    want = naive_deform_conv(src.numpy(), inv.numpy(), Kr.numpy(), cams.K_src[0].numpy(), cams.R[0].numpy(),
                             cams.t[0].numpy(), weight.numpy(), bias.numpy())
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-9, atol=1e-9)


def test_deform_conv_zero_behind_camera():
    """A source camera looking away: every sample is behind it, so only the bias remains."""
    H, W = 4, 4
    K = torch.tensor([[4.0, 0, 2], [0, 4.0, 2], [0, 0, 1]], dtype=torch.float64)
    R = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))  # rotated 180° about y
    t = torch.zeros(3, dtype=torch.float64)
    src = torch.randn(1, 2, H, W, dtype=torch.float64)
    weight = torch.randn(3, 2, 25, dtype=torch.float64)
    bias = torch.randn(3, dtype=torch.float64)
    out = _torch_impl.epipolar_deform_conv(src, torch.ones(1, 1, H, W, dtype=torch.float64), torch.linalg.inv(K)[None],
                                           K[None], R[None], t[None], weight, bias)
    torch.testing.assert_close(out, bias.view(1, 3, 1, 1).expand_as(out))


# --------------------------------------------------------------------- layer-table conformance
def conv_io(module):
    conv = module[0] if isinstance(module, torch.nn.Sequential) else module
    if hasattr(conv, "in_channels"):
        return conv.in_channels, conv.out_channels
    return conv.weight.shape[1], conv.weight.shape[0]  # deformable: [Cout, C, 25]


def test_dnet_layer_table():
    model = IBMVS()
    Fs = model.cfg.features
    for l, dnet in enumerate(model.dnets):
        f = Fs[l]
        table = {
            "conv1": (f, f), "dconv1": (f, f), "conv2": (2 * f, 2 * f), "sc1": (2 * f, 2 * f),
            "conv3": (f, f), "dconv2": (f, f), "conv4": (2 * f, 2 * f), "conv5": (4 * f, 4 * f),
            "sc2": (4 * f, 4 * f), "conv6": (f, f), "dconv3": (f, f), "conv7": (2 * f, 2 * f),
            "conv8": (6 * f, 6 * f), "conv9": (6 * f, 6 * f), "conv10": (6 * f, 6 * f), "uconv1": (6 * f, 6 * f),
            "conv11": (10 * f, 4 * f), "conv12": (4 * f, 4 * f), "uconv2": (4 * f, 4 * f), "fo": (6 * f, 4 * f),
            "mask": (4 * f, 1),
        }
        if l > 0:
            table["conv_pr"] = (4 * f + 4 * Fs[l - 1], 4 * f)
        else:
            assert dnet.conv_pr is None
        for name, io in table.items():
            assert conv_io(getattr(dnet, name)) == io, (l, name)
        assert dnet.dconv1.weight.shape[-1] == 25
        assert dnet.mask.bias is None and dnet.uconv1[0].bias is None and dnet.uconv2[0].bias is None
        assert dnet.uconv1[0].kernel_size == (4, 4) and dnet.uconv1[0].stride == (2, 2)
        assert dnet.sc1[0].stride == (2, 2) and dnet.sc2[0].stride == (2, 2)


def test_wnet_layer_table():
    model = IBMVS()
    Fs = model.cfg.features
    for l, wnet in enumerate(model.wnets):
        f = Fs[l]
        if l == 0:
            assert conv_io(wnet.conv1) == (1, 2 * f)
        else:
            assert conv_io(wnet.conv0) == (1, f)
            assert conv_io(wnet.conv_pr) == (Fs[l - 1] // 2, f)
            assert conv_io(wnet.conv1) == (2 * f, 2 * f)
        assert conv_io(wnet.conv2) == (2 * f, 2 * f)
        assert conv_io(wnet.conv3) == (2 * f, f)
        assert conv_io(wnet.fo) == (f, f // 2)
        assert conv_io(wnet.out) == (f // 2, 1) and wnet.out.bias is None


def test_fpn_channels():
    feats = IBMVS().encode(torch.rand(1, 3, 32, 32))
    assert [tuple(x.shape[1:]) for x in feats.levels] == [(32, 8, 8), (16, 16, 16), (8, 32, 32)]


# ----------------------------------------------------------------------------- gradients
def test_gradients_reach_dnet_and_wnet_but_not_the_hypothesis():
    torch.manual_seed(0)
    model = IBMVS().train()
    K, ref, srcs = small_rig(2, 32, 32)
    cams = rig_cameras(K, ref, srcs)
    feats = model.encode(torch.rand(3, 3, 32, 32))
    from ibmvs.model import Features

    ctx = model.prepare(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]), cams)
    H = torch.full((1, 1, 32, 32), 0.5, requires_grad=True)
    levels = model.decide(ctx, H)
    loss = sum(lv.masks.mean() + ops.fuse_masks(lv.masks, lv.weights_logit).mean() for lv in levels)
    loss.backward()
    assert H.grad is None
    for name, p in model.named_parameters():
        if name.startswith(("dnets", "wnets", "fpn.stage")):
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.dnets[2].dconv1.weight.grad.abs().sum() > 0
    assert model.wnets[2].out.weight.grad.abs().sum() > 0
    assert model.wnets[1].conv_pr[0].weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(tmp_path):
    model = IBMVS(ModelConfig(fusion="mean", iterations=7))
    save_checkpoint(tmp_path / "m.pt", model, step=3)
    loaded = load_model(tmp_path / "m.pt")
    assert loaded.cfg == model.cfg
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    assert payload["version"] == 1 and payload["step"] == 3


def test_checkpoint_rejects_garbage(tmp_path):
    from ibmvs.errors import InputError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(InputError, match="bad.pt"):
        load_model(bad)
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "missing.pt")


def test_average_checkpoints_is_the_float64_mean(tmp_path):
    from ibmvs.errors import InputError
    from ibmvs.model import average_checkpoints

    cfg = ModelConfig(features=(8, 4, 2), fpn_base_channels=4, fusion="wnet")
    models = []
    for seed in range(3):
        torch.manual_seed(seed)
        models.append(IBMVS(cfg))
        save_checkpoint(tmp_path / f"m{seed}.pt", models[-1])
    avg = average_checkpoints([tmp_path / f"m{s}.pt" for s in range(3)])
    assert avg["config"] == cfg.to_dict() and len(avg["averaged_from"]) == 3
    states = [m.state_dict() for m in models]
    for k, v in avg["state_dict"].items():
        want = sum(s[k].double() for s in states) / 3 if v.is_floating_point() else states[0][k]
        assert v.dtype == states[0][k].dtype
        torch.testing.assert_close(v.double(), want.double(), rtol=1e-6, atol=1e-7, msg=k)
    loaded = IBMVS(cfg)
    loaded.load_state_dict(avg["state_dict"])  # a loadable network

    save_checkpoint(tmp_path / "other.pt", IBMVS(ModelConfig(features=(8, 4, 2), fpn_base_channels=4, fusion="mean")))
    with pytest.raises(InputError, match="not the same network"):
        average_checkpoints([tmp_path / "m0.pt", tmp_path / "other.pt"])
    with pytest.raises(InputError, match="not found"):
        average_checkpoints([tmp_path / "m0.pt", tmp_path / "missing.pt"])


def test_weighted_average_is_the_float64_interpolation(tmp_path):
    from ibmvs.errors import InputError
    from ibmvs.model import average_checkpoints

    cfg = ModelConfig(features=(8, 4, 2), fpn_base_channels=4, fusion="wnet")
    states = []
    for seed in range(2):
        torch.manual_seed(seed)
        model = IBMVS(cfg).half()  # as the shipped weights: one rounding of the float64 mix to float16
        states.append(model.state_dict())
        save_checkpoint(tmp_path / f"m{seed}.pt", model)
    paths = [tmp_path / "m0.pt", tmp_path / "m1.pt"]
    mix = average_checkpoints(paths, weights=(0.25, 0.75))
    assert mix["average_weights"] == [0.25, 0.75]
    for k, v in mix["state_dict"].items():
        a, b = states[0][k], states[1][k]
        want = (0.25 * a.double() + 0.75 * b.double()).to(a.dtype) if a.is_floating_point() else a
        assert v.dtype == a.dtype and torch.equal(v, want), k
    halves = average_checkpoints(paths, weights=(0.5, 0.5))["state_dict"]
    plain = average_checkpoints(paths)["state_dict"]
    assert all(torch.equal(halves[k], plain[k]) for k in plain)
    for bad in [(0.5,), (0.3, 0.3), (1.5, -0.5)]:
        with pytest.raises(InputError, match="positive weights summing to 1"):
            average_checkpoints(paths, weights=bad)


def test_average_weights_script_writes_a_loadable_mean_and_fails_in_one_line(tmp_path):
    from click.testing import CliRunner

    from tests.benchmark_script import load_benchmark

    script = load_benchmark("average_weights")
    cfg = ModelConfig(features=(8, 4, 2), fpn_base_channels=4)
    for seed in range(2):
        torch.manual_seed(seed)
        save_checkpoint(tmp_path / f"m{seed}.pt", IBMVS(cfg))
    res = CliRunner().invoke(script.main, [str(tmp_path / "avg.pt"), str(tmp_path / "m0.pt"), str(tmp_path / "m1.pt")])
    assert res.exit_code == 0, res.output
    a, b, got = (load_model(tmp_path / n).state_dict() for n in ("m0.pt", "m1.pt", "avg.pt"))
    for k in got:
        torch.testing.assert_close(got[k], (a[k] + b[k]) / 2, msg=k)
    res = CliRunner().invoke(script.main, [str(tmp_path / "bad.pt"), str(tmp_path / "m0.pt"), str(tmp_path / "nope.pt")])
    assert res.exit_code == 2 and "nope.pt: checkpoint not found" in res.output and not (tmp_path / "bad.pt").exists()
    res = CliRunner().invoke(script.main, [str(tmp_path / "mix.pt"), str(tmp_path / "m0.pt"), str(tmp_path / "m1.pt"),
                                           "--weights", "0.25,0.75"])
    assert res.exit_code == 0, res.output
    got = load_model(tmp_path / "mix.pt").state_dict()
    for k in got:
        torch.testing.assert_close(got[k], (0.25 * a[k].double() + 0.75 * b[k].double()).to(got[k].dtype), msg=k)
    res = CliRunner().invoke(script.main, [str(tmp_path / "bad.pt"), str(tmp_path / "m0.pt"), str(tmp_path / "m1.pt"),
                                           "--weights", "0.3,0.3"])
    assert res.exit_code == 2 and "summing to 1" in res.output and not (tmp_path / "bad.pt").exists()


# ----------------------------------------------------------------------------------- spans of iterations
def _encoded_rig(seed=3, S=2, H=32, W=48):
    torch.manual_seed(seed)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(S, H, W)
    cams = rig_cameras(K, ref, srcs)
    feats = model.encode(torch.cat([torch.rand(1, 3, H, W), torch.rand(S, 3, H, W)], 0))
    ref_f, src_f = Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels])
    return model, ref_f, src_f, cams, torch.tensor([1.0]), torch.tensor([4.0])


@pytest.mark.parametrize("k", [1, 3, 4])  # 3 and 4 put the split before / inside the last two iterations
@torch.inference_mode()
def test_iteration_spans_reproduce_the_whole_run(one_cpu_thread, k):
    model, ref, src, cams, d_min, d_max = _encoded_rig()
    T = 5
    whole = model.infer(ref, src, cams, d_min, d_max, T, return_history=True)
    first = model.infer(ref, src, cams, d_min, d_max, T, return_history=True, stop=k)
    rest = model.infer(ref, src, cams, d_min, d_max, T, return_history=True, start=k, init=first.inv_depth)
    assert len(first.history) == k and len(rest.history) == T - k
    torch.testing.assert_close(rest.inv_depth, whole.inv_depth, rtol=0, atol=0)
    torch.testing.assert_close(rest.depth, whole.depth, rtol=0, atol=0)
    torch.testing.assert_close(first.confidence + rest.confidence, whole.confidence, rtol=1e-6, atol=1e-6)
    # the hypothesis after k iterations of the whole run is where the second span started from
    assert not torch.equal(first.inv_depth, whole.inv_depth)


@torch.inference_mode()
def test_a_span_moves_from_its_own_start_hypothesis():
    model, ref, src, cams, d_min, d_max = _encoded_rig()
    T, k = 5, 2
    first = model.infer(ref, src, cams, d_min, d_max, T, stop=k)
    other = torch.full_like(first.inv_depth, 0.26)  # inside [1/4, 1], far from H^0 = 0.625
    rest = model.infer(ref, src, cams, d_min, d_max, T, start=k, init=other)
    # the steps |R| / 2^(t+1) of t = k .. T-1 add up to 0.164: from H^0 no pixel could come that near 0.26
    reach = 0.75 * sum(2.0 ** -(t + 1) for t in range(k, T))
    assert (rest.inv_depth - other).abs().max() <= reach + 1e-6 < 0.625 - reach - 0.26


def test_graph_path_passes_the_span_through(monkeypatch):
    """With CUDA graphs on, the span and the start hypothesis reach the recorded function and its key."""
    from ibmvs.model import network

    model, ref, src, cams, d_min, d_max = _encoded_rig()
    calls = []

    class Recorder:
        def run(self, fn, inputs, extra=(), slot=None):
            calls.append((extra, slot))
            return fn(*inputs)

    monkeypatch.setattr(network, "graphs_supported", lambda x: True)
    model.cuda_graphs, model._graphs = True, Recorder()
    with torch.inference_mode():
        first = model.infer(ref, src, cams, d_min, d_max, 5, stop=2)
        rest = model.infer(ref, src, cams, d_min, d_max, 5, start=2, init=first.inv_depth)
        model.cuda_graphs = False
        eager = model.infer(ref, src, cams, d_min, d_max, 5, start=2, init=first.inv_depth)
    assert [(extra[:4], slot) for extra, slot in calls] == [((5, 0, 2, True), (0, 2)), ((5, 2, 5, False), (2, 5))]
    torch.testing.assert_close(rest.inv_depth, eager.inv_depth, rtol=0, atol=0)
    torch.testing.assert_close(rest.confidence, eager.confidence, rtol=0, atol=0)
