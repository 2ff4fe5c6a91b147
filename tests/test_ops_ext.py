"""The compiled ops (csrc/, ibmvs.ops._ext) against the pure-PyTorch reference (ibmvs.ops._torch_impl).

The extension is JIT-compiled on first use (cached under ~/.cache/ibmvs); every test here skips
when it cannot be built. CUDA tests skip without a GPU or without CUDA kernels in the build.
"""
from __future__ import annotations

import math
import re

import pytest
import torch

from ibmvs import ops
from ibmvs.geometry import epipolar_sample_points, intrinsic_matrix, quaternion_to_rotation, relative_pose
from ibmvs.ops import _ext, _loader
from ibmvs.ops import _torch_impl as ref


@pytest.fixture(scope="module")
def ext():
    try:
        _ext.available(required=True)
    except ImportError as exc:
        pytest.skip(f"the compiled ibmvs extension cannot be built here: {exc}")
    return _ext


def _cuda_ok() -> bool:
    return torch.cuda.is_available() and _ext.has_cuda()


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


# ----------------------------------------------------------------------------------- test cases
def make_case(N=2, C=3, Hs=20, Ws=24, H=10, W=12, Cout=4, taps=25, dtype=torch.float64, seed=0, bias=True):
    """Random features and weights, and camera pairs that exercise every branch of the sampling.

    Pair 0: small rotation and a lateral baseline, so that many taps leave the source image.
    Pair 1: the source sits 2 units in front of the reference (t_z = -2) while the hypothesised
    depths span 1 ... 5, so that a part of the points lies behind the source camera.
    Further pairs: random small poses.
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    K_src = torch.stack([intrinsic_matrix(0.9 * Ws, 0.9 * Ws, Ws / 2 + 0.3, Hs / 2 - 0.2, f64)] * N)
    K_ref = torch.stack([intrinsic_matrix(0.8 * W, 0.8 * W, W / 2, H / 2, f64)] * N)
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=f64) + 0.05 * torch.randn(N, 4, generator=g, dtype=f64)
    R = quaternion_to_rotation(q)
    t = 0.2 * torch.randn(N, 3, generator=g, dtype=f64)
    t[0] = torch.tensor([0.8, 0.1, 0.05], dtype=f64)
    if N > 1:
        R[1] = torch.eye(3, dtype=f64)
        t[1] = torch.tensor([0.1, 0.0, -2.0], dtype=f64)
    inv_depth = 0.2 + 0.8 * torch.rand(N, 1, H, W, generator=g, dtype=f64)
    src = torch.randn(N, C, Hs, Ws, generator=g, dtype=f64)
    weight = torch.randn(Cout, C, taps, generator=g, dtype=f64) / math.sqrt(C * taps)
    b = torch.randn(Cout, generator=g, dtype=f64) if bias else None
    cast = lambda x: None if x is None else x.to(dtype)  # noqa: E731
    return dict(src_feat=cast(src), inv_depth=cast(inv_depth), K_ref_inv=cast(torch.linalg.inv(K_ref)),
                K_src=cast(K_src), R=cast(R), t=cast(t), weight=cast(weight), bias=cast(b))


def sampling_coverage(case):
    """(behind, outside, inside) counts of the taps of ``case`` (float64 geometry)."""
    c = {k: (v.double() if v is not None else None) for k, v in case.items()}
    Hs, Ws = c["src_feat"].shape[-2:]
    pts, in_front = epipolar_sample_points(c["inv_depth"], c["K_ref_inv"], c["K_src"], c["R"], c["t"])
    x, y = pts[..., 0], pts[..., 1]
    inside = (x > 0) & (x < Ws) & (y > 0) & (y < Hs) & in_front[..., None]
    outside = ~inside & in_front[..., None]
    return int((~in_front).sum()), int(outside.sum()), int(inside.sum())


def run_conv(fn, case, cotangent=None):
    """Output and the gradients (src, weight, bias) for one shared cotangent."""
    leaves = {k: case[k].detach().clone().requires_grad_(True) for k in ("src_feat", "weight")}
    if case["bias"] is not None:
        leaves["bias"] = case["bias"].detach().clone().requires_grad_(True)
    args = dict(case, **leaves)
    if "bias" not in leaves:
        args["bias"] = None
    out = fn(**args)
    if cotangent is None:
        cotangent = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    grads = torch.autograd.grad(out, list(leaves.values()), cotangent.to(out.dtype).to(out.device))
    return out, dict(zip(leaves, grads)), cotangent


def assert_close_scaled(actual, expected, tol, what):
    """max |actual - expected| <= tol * max(1, max |expected|)."""
    actual, expected = actual.double().cpu(), expected.double().cpu()
    scale = max(1.0, expected.abs().max().item())
    err = (actual - expected).abs().max().item()
    assert err <= tol * scale, f"{what}: max error {err:.3g} > {tol:.1g} * {scale:.3g}"


# ----------------------------------------------------------------------------------- CPU deform conv
def test_cases_cover_behind_outside_and_inside():
    behind, outside, inside = sampling_coverage(make_case())
    assert behind > 0 and outside > 0 and inside > 0, (behind, outside, inside)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-4)])
@pytest.mark.parametrize("bias", [True, False])
def test_cpu_deform_conv_matches_reference(ext, dtype, tol, bias):
    case = make_case(dtype=dtype, bias=bias)
    out_ref, g_ref, cot = run_conv(ref.epipolar_deform_conv, case)
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, case, cot)
    assert out_ext.dtype == dtype and out_ext.shape == out_ref.shape
    assert_close_scaled(out_ext, out_ref, tol, "forward")
    for name in g_ref:
        assert g_ext[name].dtype == dtype
        assert_close_scaled(g_ext[name], g_ref[name], tol, f"grad {name}")


def test_cpu_deform_conv_odd_sizes_taps_and_noncontiguous(ext):
    case = make_case(N=3, C=5, Hs=13, Ws=17, H=7, W=9, Cout=3, taps=9, seed=3)
    # non-contiguous views of the same values
    case["src_feat"] = case["src_feat"].permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)
    case["weight"] = case["weight"].transpose(0, 2).contiguous().transpose(0, 2)
    case["inv_depth"] = case["inv_depth"].expand(3, 1, 7, 9)[:, :, :, :]
    assert not case["src_feat"].is_contiguous() and not case["weight"].is_contiguous()
    out_ref, g_ref, cot = run_conv(ref.epipolar_deform_conv, case)
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, case, cot)
    assert_close_scaled(out_ext, out_ref, 1e-10, "forward")
    for name in g_ref:
        assert_close_scaled(g_ext[name], g_ref[name], 1e-10, f"grad {name}")


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-4), (torch.bfloat16, 3e-2)])
@pytest.mark.parametrize("threads", [1, 5])
def test_cpu_deform_conv_over_several_pixel_blocks(ext, dtype, tol, threads):
    # 23 x 29 = 667 output pixels per image: the CPU kernels' blocks of 256 pixels, the last one
    # partial, in both images; C = 8 takes the compile-time channel count; bfloat16 goes through
    # float32 buffers. With 5 threads the backward splits each image's 8 channels into blocks of
    # 3, 3 and 2 (the run-time channel loops).
    case = make_case(N=2, C=8, Hs=26, Ws=30, H=23, W=29, Cout=6, seed=5, dtype=dtype)
    exact = {k: (None if v is None else v.double()) for k, v in case.items()}
    cot = torch.randn(2, 6, 23, 29, dtype=torch.float64).to(dtype).double()  # representable in dtype
    out_ref, g_ref, _ = run_conv(ref.epipolar_deform_conv, exact, cot)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out, g_ext, _ = run_conv(ext.epipolar_deform_conv, case, cot)
    finally:
        torch.set_num_threads(before)
    assert out.dtype == dtype and out.shape == (2, 6, 23, 29)
    assert_close_scaled(out, out_ref, tol, f"forward {dtype}")
    for name in g_ref:
        assert g_ext[name].dtype == dtype
        assert_close_scaled(g_ext[name], g_ref[name], tol, f"grad {name} {dtype}")


def test_sampling_layout_is_what_each_backend_reads_without_a_copy(ext):
    x = torch.randn(2, 8, 5, 7).contiguous(memory_format=torch.channels_last)
    assert ops.sampling_layout(x, backend="torch") is x  # grid_sample takes either layout
    assert ops.sampling_layout(x, backend="ext") is x  # the CPU kernel reads NHWC as it is
    odd = x.permute(0, 1, 3, 2)  # neither layout
    assert ops.sampling_layout(odd, backend="ext").is_contiguous()


@pytest.mark.parametrize("name,enabled", [("IBMVS_NHWC_KERNEL", _ext.nhwc_kernel_enabled),
                                          ("IBMVS_VEC_UPDATE", _ext.vectorized_update_enabled)])
def test_cuda_kernel_switches_are_on_unless_turned_off(name, enabled, monkeypatch):
    monkeypatch.delenv(name, raising=False)
    assert enabled()
    for value, expected in [("", True), ("0", False), (" off ", False), ("False", False), ("no", False),
                            ("1", True), ("YES", True), ("on", True)]:
        monkeypatch.setenv(name, value)
        assert enabled() is expected, (name, value)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.bfloat16, 3e-2)])
def test_cpu_deform_conv_channels_last_in_and_out(ext, dtype, tol):
    # channels-last features give a channels-last output with the values of the NCHW path, and the
    # same gradients; 23 x 29 pixels: several blocks of the forward, the last one partial
    case = make_case(N=2, C=8, Hs=26, Ws=30, H=23, W=29, Cout=6, seed=7, dtype=dtype)
    exact = {k: (None if v is None else v.double()) for k, v in case.items()}
    cot = torch.randn(2, 6, 23, 29, dtype=torch.float64).to(dtype).double()
    out_ref, g_ref, _ = run_conv(ref.epipolar_deform_conv, exact, cot)
    nhwc = dict(case, src_feat=case["src_feat"].contiguous(memory_format=torch.channels_last))
    out, g_ext, _ = run_conv(ext.epipolar_deform_conv, nhwc, cot)
    assert out.is_contiguous(memory_format=torch.channels_last) and not out.is_contiguous()
    assert_close_scaled(out, ext.epipolar_deform_conv(**case), tol, "against the NCHW path")
    assert_close_scaled(out, out_ref, tol, f"forward {dtype}")
    for name in g_ref:
        assert_close_scaled(g_ext[name], g_ref[name], tol, f"grad {name} {dtype}")


def test_cpu_deform_conv_gradcheck(ext):
    case = make_case(N=1, C=2, Hs=6, Ws=5, H=4, W=4, Cout=2, seed=5)
    src = case["src_feat"].clone().requires_grad_(True)
    w = case["weight"].clone().requires_grad_(True)
    b = case["bias"].clone().requires_grad_(True)
    geo = [case[k] for k in ("inv_depth", "K_ref_inv", "K_src", "R", "t")]
    assert torch.autograd.gradcheck(lambda s, ww, bb: ext.epipolar_deform_conv(s, *geo, ww, bb), (src, w, b))


@pytest.mark.parametrize("dtype,tol", [(torch.float16, 4e-3), (torch.bfloat16, 3e-2)])
def test_cpu_deform_conv_low_precision(ext, dtype, tol):
    # computed in float32 from the rounded values; compared with float64 on the same values
    case = make_case(dtype=dtype)
    exact = {k: (None if v is None else v.double()) for k, v in case.items()}
    cot = torch.randn(2, 4, 10, 12, dtype=torch.float64).to(dtype).double()  # representable in dtype
    out_ref, g_ref, _ = run_conv(ref.epipolar_deform_conv, exact, cot)
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, case, cot)
    assert out_ext.dtype == dtype
    assert_close_scaled(out_ext, out_ref, tol, f"forward {dtype}")
    for name in g_ref:
        assert g_ext[name].dtype == dtype
        assert_close_scaled(g_ext[name], g_ref[name], tol, f"grad {name} {dtype}")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reference_deform_conv_samples_half_precision_features_at_float32_positions(dtype):
    # a source 640 pixels wide with features that change from pixel to pixel: sampling positions
    # rounded to bfloat16 would be off by up to 2.5 pixels there, and the output by O(1). The
    # reference (the CPU fallback and the ops' oracle) must match float64 on the rounded values
    # within the rounding of the samples and of the contraction.
    case = make_case(N=2, C=4, Hs=480, Ws=640, H=12, W=16, Cout=4, seed=11, dtype=dtype)
    exact = {k: (None if v is None else v.double()) for k, v in case.items()}
    out = ref.epipolar_deform_conv(**case)
    assert out.dtype == dtype
    assert sampling_coverage(case)[2] > 1000  # most taps inside the wide source
    assert_close_scaled(out, ref.epipolar_deform_conv(**exact), 3e-2, f"forward {dtype}")


def test_cpu_deform_conv_inside_autocast(ext):
    # autocast must not reach the kernel's own camera products (it would make them bfloat16)
    case = make_case(dtype=torch.float32)
    low = dict(case, src_feat=case["src_feat"].bfloat16(), weight=case["weight"].bfloat16(),
               bias=case["bias"].bfloat16())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ext.epipolar_deform_conv(**low)
    exact = {k: (None if v is None else v.double()) for k, v in low.items()}
    assert out.dtype == torch.bfloat16
    assert_close_scaled(out, ref.epipolar_deform_conv(**exact), 3e-2, "forward under autocast")


def test_cpu_deform_conv_float64_cameras_with_float32_features(ext):
    # float32 features with float64 cameras and a float64 hypothesis: geometry runs in float32
    case = make_case(dtype=torch.float32)
    case64 = make_case(dtype=torch.float64)
    for k in ("inv_depth", "K_ref_inv", "K_src", "R", "t"):
        case[k] = case64[k]
    out = ext.epipolar_deform_conv(**case)
    expected = ref.epipolar_deform_conv(**case64)
    assert out.dtype == torch.float32
    assert_close_scaled(out, expected, 2e-4, "forward with float64 cameras")


# ----------------------------------------------------------------------------------- update, entropy
def make_update(B=2, S=3, H=5, W=7, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    inv = (0.2 + torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)).to(dtype)
    masks = torch.rand(B, S, H, W, generator=g, dtype=torch.float64).to(dtype)
    logits = (3 * torch.randn(B, S, H, W, generator=g, dtype=torch.float64)).to(dtype)
    step = -(0.1 + torch.rand(B, generator=g, dtype=torch.float64)).to(dtype)
    return inv, masks, logits, step


@pytest.mark.parametrize("fusion", ["wnet", "mean"])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-13)])
def test_cpu_hypothesis_update_matches_reference(ext, fusion, dtype, tol):
    inv, masks, logits, step = make_update(dtype=dtype)
    logits_arg = logits if fusion == "wnet" else None
    h_ref, hs_ref = ref.hypothesis_update(inv, masks, logits_arg, step, fusion)
    h_ext, hs_ext = ext.hypothesis_update(inv, masks, logits_arg, step, fusion)
    assert h_ext.dtype == h_ref.dtype and hs_ext.dtype == hs_ref.dtype
    assert h_ext.shape == h_ref.shape and hs_ext.shape == hs_ref.shape
    assert_close_scaled(h_ext, h_ref, tol, "H_next")
    assert_close_scaled(hs_ext, hs_ref, tol, "H_s")
    fused, none = ext.hypothesis_update_fused(inv, masks, logits_arg, step, fusion, write_per_source=False)
    assert none is None
    assert torch.equal(fused, h_ext)
    fused_vec, _ = ext.hypothesis_update_fused(inv, masks, logits_arg, step, fusion, vectorize=True)
    assert torch.equal(fused_vec, h_ext)  # a CUDA-only variant: the CPU kernel ignores it
    for backend in ("torch", "ext"):  # the dispatcher's per_source=False: the same H^{t+1}, no H_s
        h_only, no_hs = ops.hypothesis_update(inv, masks, logits_arg, step, fusion, per_source=False, backend=backend)
        assert no_hs is None
        assert torch.equal(h_only, h_ref if backend == "torch" else h_ext)


def test_cpu_hypothesis_update_mixed_dtypes_and_extreme_logits(ext):
    inv, masks, logits, step = make_update(dtype=torch.float32, seed=2)
    logits[0, 0] = 80.0  # exp(-80) underflows in a naive float32 normalisation
    logits[0, 1] = -80.0
    masks16 = masks.half()
    h_ref, hs_ref = ref.hypothesis_update(inv, masks16, logits, step)
    h_ext, hs_ext = ext.hypothesis_update(inv, masks16, logits, step)
    assert h_ext.dtype == torch.float32
    assert torch.isfinite(h_ext).all()
    assert_close_scaled(h_ext, h_ref, 1e-6, "H_next")
    assert_close_scaled(hs_ext, hs_ref, 1e-6, "H_s")


def test_hypothesis_update_uses_reference_when_a_gradient_is_needed(ext):
    inv, masks, logits, step = make_update()
    masks.requires_grad_(True)
    h, _ = ext.hypothesis_update(inv, masks, logits, step)
    assert h.grad_fn is not None
    (grad,) = torch.autograd.grad(h.sum(), masks)
    h_ref, _ = ref.hypothesis_update(inv, masks, logits, step)
    (grad_ref,) = torch.autograd.grad(h_ref.sum(), masks)
    assert torch.allclose(grad, grad_ref)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-6)])
def test_cpu_entropy_matches_reference(ext, dtype, tol):
    g = torch.Generator().manual_seed(0)
    m = torch.rand(3, 4, 5, 6, generator=g, dtype=torch.float64)
    m.view(-1)[:4] = torch.tensor([0.0, 1.0, 1e-9, 1.0 - 1e-9], dtype=torch.float64)
    m = m.to(dtype).requires_grad_(True)
    e_ref = ref.entropy(m)
    e_ext = ext.entropy(m)
    assert e_ext.dtype == dtype
    assert_close_scaled(e_ext, e_ref, tol, "entropy")
    cot = torch.randn(m.shape, generator=g, dtype=torch.float64).to(dtype)
    (g_ref,) = torch.autograd.grad(e_ref, m, cot)
    (g_ext,) = torch.autograd.grad(e_ext, m, cot)
    assert_close_scaled(g_ext, g_ref, tol * 10, "entropy gradient")
    assert (g_ext.view(-1)[:4] == 0).all()  # clamped entries get no gradient, as with torch.clamp


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reference_entropy_of_saturated_half_precision_masks_is_finite(dtype):
    # in half precision 1 - eps rounds to 1: a mask of exactly 1 (a half-precision sigmoid saturates
    # at logits of about 6 in bfloat16, 8 in float16) must still give the float64 entropy of the clamped value, not NaN
    saturated = torch.sigmoid(torch.tensor([10.0, 16.0], dtype=dtype))
    m = torch.cat([torch.tensor([0.0, 0.25, 0.5, 0.999], dtype=dtype), saturated])
    assert (saturated == 1.0).all()
    e = ref.entropy(m)
    assert e.dtype == dtype and torch.isfinite(e).all()
    b = m.double().clamp(ref.ENTROPY_EPS, 1 - ref.ENTROPY_EPS)
    exact = -(b * b.log() + (1 - b) * torch.log1p(-b))
    assert_close_scaled(e, exact, 1e-2, f"entropy {dtype}")


def test_cpu_sigmoid_entropy_matches_reference(ext):
    z = (4 * torch.randn(2, 3, 5, 7, dtype=torch.float64)).requires_grad_(True)
    z.data.view(-1)[:2] = torch.tensor([40.0, -40.0], dtype=torch.float64)  # saturated masks
    b_ext, e_ext = ext.sigmoid_entropy(z)
    b_ref = torch.sigmoid(z)
    e_ref = ref.entropy(b_ref)
    assert_close_scaled(b_ext, b_ref, 1e-14, "masks")
    assert_close_scaled(e_ext, e_ref, 1e-12, "entropy")
    gb, ge = torch.randn_like(b_ref), torch.randn_like(e_ref)
    (g_ref,) = torch.autograd.grad((b_ref * gb).sum() + (e_ref * ge).sum(), z)
    (g_ext,) = torch.autograd.grad((b_ext * gb).sum() + (e_ext * ge).sum(), z)
    assert_close_scaled(g_ext, g_ref, 1e-10, "gradient")


# ----------------------------------------------------------------------------------- errors, loading
def test_wrapper_rejects_bad_shapes_dtypes_and_devices(ext):
    case = make_case(dtype=torch.float32)

    def call(**over):
        return ext.epipolar_deform_conv(**dict(case, **over))

    with pytest.raises(ValueError, match=r"inv_depth must be \[N, 1, H, W\]"):
        call(inv_depth=case["inv_depth"][:1])
    with pytest.raises(ValueError, match=r"K_src must be \[N, 3, 3\]"):
        call(K_src=case["K_src"][:, :2])
    with pytest.raises(ValueError, match=r"t must be \[N, 3\]"):
        call(t=case["t"][:, None])
    with pytest.raises(ValueError, match=r"weight must be \[Cout, C, K\] with C = 3"):
        call(weight=case["weight"][:, :2])
    with pytest.raises(ValueError, match=r"1 <= K <= 25"):
        call(weight=torch.zeros(4, 3, 26))
    with pytest.raises(ValueError, match=r"bias must be \[Cout\]"):
        call(bias=torch.zeros(5))
    with pytest.raises(TypeError, match="src_feat must be a floating-point tensor"):
        call(src_feat=case["src_feat"].to(torch.int32))
    with pytest.raises(TypeError, match="R must be a torch.Tensor"):
        call(R=[[1, 0, 0]])
    with pytest.raises(ValueError, match="K_src is on meta but src/first input is on cpu"):
        call(K_src=case["K_src"].to("meta"))
    inv, masks, logits, step = make_update()
    with pytest.raises(ValueError, match=r"masks must be \[B, S, H, W\]"):
        ext.hypothesis_update(inv, masks[:, :, :2], logits, step)
    with pytest.raises(ValueError, match="weights_logit is required"):
        ext.hypothesis_update(inv, masks, None, step, "wnet")
    with pytest.raises(ValueError, match="step must have B = 2 entries"):
        ext.hypothesis_update(inv, masks, logits, torch.ones(3))
    with pytest.raises(ValueError, match="unknown fusion mode 'max'"):
        ext.hypothesis_update(inv, masks, logits, step, "max")
    with pytest.raises(TypeError, match="entropy: masks must be a floating-point tensor"):
        ext.entropy(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError) as info:
        call(R=case["R"][:1])
    assert "\n" not in str(info.value) and str(info.value).startswith("epipolar_deform_conv: R must be")


def test_available_reports_one_line_and_required_raises(ext, monkeypatch, capsys):
    saved = (_loader._module, _loader._error, _loader._tried, _loader._notified)
    monkeypatch.setattr(_loader, "_load_prebuilt", lambda: (None, "no usable prebuilt ibmvs._C (simulated)"))
    monkeypatch.setattr(_loader, "_load_jit", lambda: (None, "JIT build failed: simulated"))
    try:
        _loader.reset_for_tests()
        with pytest.raises(ImportError, match=r"^ibmvs: compiled extension unavailable \(JIT build failed: simulated"):
            _ext.available(required=True)
        with pytest.raises(ImportError, match="compiled extension unavailable"):
            ops.epipolar_deform_conv(**make_case(dtype=torch.float32), backend="ext")
        capsys.readouterr()
        assert _ext.available(required=False) is False
        assert _ext.available(required=False) is False
        assert ops.resolved_backend("auto") == "torch"
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1, err
        assert lines[0].startswith("ibmvs: compiled extension unavailable (") and "pure-PyTorch" in lines[0]
    finally:
        _loader._module, _loader._error, _loader._tried, _loader._notified = saved


def test_auto_prefers_reference_when_build_lacks_cuda_on_a_gpu_machine(monkeypatch, capsys):
    from types import SimpleNamespace

    saved = (_loader._module, _loader._error, _loader._tried, _loader._notified)
    cpu_only = SimpleNamespace(has_cuda=lambda: False)
    monkeypatch.setattr(_loader, "_load", lambda: (cpu_only, None))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    try:
        _loader._notified = False
        assert _ext.available(required=True) is True  # 'ext': usable for CPU tensors
        assert _ext.available(required=False) is False  # 'auto': the reference runs on the GPU
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "built without CUDA kernels" in err
        with pytest.raises(RuntimeError, match="built without CUDA kernels"):
            _loader.compiled_module(torch.device("cuda"))
    finally:
        _loader._module, _loader._error, _loader._tried, _loader._notified = saved


def test_prebuilt_module_is_checked_for_torch_version_and_staleness(monkeypatch):
    from types import SimpleNamespace

    current = SimpleNamespace(torch_version=_loader._torch_major_minor(), source_digest="x" + _loader._source_digest())
    modules = {"current": current,
               "stale": SimpleNamespace(torch_version=current.torch_version, source_digest="x0000000000000000"),
               "other_torch": SimpleNamespace(torch_version="1.0", source_digest=current.source_digest)}
    for name, mod in modules.items():
        monkeypatch.setattr(_loader.importlib, "import_module", lambda _name, mod=mod: mod)
        loaded, reason = _loader._load_prebuilt()
        if name == "current":
            assert loaded is mod and reason is None
        else:
            assert loaded is None
            assert ("older than the sources" if name == "stale" else "built for torch 1.0") in reason


def test_dispatcher_routes_to_the_extension(ext):
    assert ops.resolved_backend("ext") == "ext"
    case = make_case(dtype=torch.float64)
    a = ops.epipolar_deform_conv(**case, backend="ext")
    b = ops.epipolar_deform_conv(**case, backend="torch")
    assert_close_scaled(a, b, 1e-10, "dispatcher ext vs torch")


# ----------------------------------------------------------------------------------- CUDA
def _to(case, device, dtype=None):
    out = {}
    for k, v in case.items():
        if v is None:
            out[k] = None
        elif k in ("src_feat", "weight", "bias") and dtype is not None:
            out[k] = v.to(device=device, dtype=dtype)
        else:
            out[k] = v.to(device=device, dtype=torch.float32)
    return out


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-4), (torch.float16, 4e-3), (torch.bfloat16, 3e-2)])
@pytest.mark.parametrize("shape", [
    dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8),
    dict(N=3, C=5, Hs=41, Ws=29, H=37, W=53, Cout=7),  # odd sizes, padded output tile
    dict(N=2, C=32, Hs=19, Ws=23, H=17, W=21, Cout=40),  # two tiles, large shared memory
])
def test_cuda_deform_conv_matches_reference(ext, dtype, tol, shape):
    if not _cuda_ok():
        pytest.skip("the extension has no CUDA kernels")
    case64 = make_case(**shape, seed=7)
    case = _to(case64, "cuda", dtype)
    # the reference in float64 on the CPU, from the values rounded to `dtype`
    exact = {k: (None if v is None else v.detach().cpu().double()) for k, v in case.items()}
    cot_shape = (shape["N"], shape["Cout"], shape["H"], shape["W"])
    cot = torch.randn(cot_shape, dtype=torch.float64).to(dtype).double()  # representable in dtype
    out_ref, g_ref, _ = run_conv(ref.epipolar_deform_conv, exact, cot)
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, case, cot)
    assert out_ext.dtype == dtype and out_ext.device.type == "cuda"
    assert_close_scaled(out_ext, out_ref, tol, f"forward {dtype}")
    for name in g_ref:
        assert g_ext[name].dtype == dtype
        assert_close_scaled(g_ext[name], g_ref[name], tol * (4 if name != "src_feat" else 1), f"grad {name} {dtype}")


def in_nan_buffer(x: torch.Tensor, offset: int = 64, channels_last: bool = False) -> torch.Tensor:
    """A copy of ``x`` (contiguous or channels-last, on its device) ``offset`` elements into a
    NaN-filled buffer: a kernel's read past the tensor shows as NaN; an odd ``offset`` misaligns it."""
    buf = torch.full((x.numel() + offset + 64,), float("nan"), dtype=x.dtype, device=x.device)
    if channels_last:
        N, C, H, W = x.shape
        strides = (H * W * C, 1, W * C, C)
    else:
        strides = torch.empty(x.shape, device="meta").stride()
    y = buf.as_strided(x.shape, strides, storage_offset=offset)
    y.copy_(x)
    return y


def _channels_last(x: torch.Tensor, misalign: bool = False) -> torch.Tensor:
    """``x`` in channels-last memory; ``misalign`` puts it one element past an aligned address."""
    if not misalign:
        return x.contiguous(memory_format=torch.channels_last)
    y = in_nan_buffer(x, offset=65, channels_last=True)
    assert y.is_contiguous(memory_format=torch.channels_last) and y.data_ptr() % 16 != 0
    return y


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-4), (torch.bfloat16, 3e-2), (torch.float16, 4e-3),
                                       (torch.float64, 1e-10)])
@pytest.mark.parametrize("shape,misalign", [
    (dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8), False),  # 16-byte vector loads
    (dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8), True),  # misaligned: element loads
    (dict(N=3, C=5, Hs=41, Ws=29, H=37, W=53, Cout=7), False),  # C not a multiple of the vector
    (dict(N=2, C=32, Hs=19, Ws=23, H=17, W=21, Cout=40), False),  # two output tiles
])
def test_cuda_deform_conv_channels_last(ext, dtype, tol, shape, misalign, monkeypatch):
    """Channels-last features take the NHWC kernel (output channels-last too), same values and gradients."""
    if not _cuda_ok():
        pytest.skip("the extension has no CUDA kernels")
    monkeypatch.setenv("IBMVS_NHWC_KERNEL", "1")
    case64 = make_case(**shape, seed=11)
    case = _to(case64, "cuda", dtype)
    exact = {k: (None if v is None else v.detach().cpu().double()) for k, v in case.items()}
    cl = dict(case, src_feat=_channels_last(case["src_feat"], misalign))
    assert not cl["src_feat"].is_contiguous()
    cot = torch.randn((shape["N"], shape["Cout"], shape["H"], shape["W"]), dtype=torch.float64).to(dtype).double()
    out_ref, g_ref, _ = run_conv(ref.epipolar_deform_conv, exact, cot)
    out_direct = ext.epipolar_deform_conv(**cl)  # the (mis)aligned tensor itself: run_conv clones
    assert out_direct.is_contiguous(memory_format=torch.channels_last)
    assert_close_scaled(out_direct, out_ref, tol, f"forward channels-last {dtype}")
    assert_close_scaled(out_direct, ext.epipolar_deform_conv(**case), tol, f"channels-last vs NCHW kernel {dtype}")
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, cl, cot)
    assert_close_scaled(out_ext, out_ref, tol, f"forward channels-last (aligned copy) {dtype}")
    for name in g_ref:
        assert_close_scaled(g_ext[name], g_ref[name], tol * (4 if name != "src_feat" else 1),
                            f"grad {name} channels-last {dtype}")


@cuda
@pytest.mark.gpu
def test_cuda_deform_conv_noncontiguous_and_float64(ext):
    if not _cuda_ok():
        pytest.skip("the extension has no CUDA kernels")
    case = {k: (None if v is None else v.cuda()) for k, v in make_case(N=2, C=4, Hs=15, Ws=18, H=9, W=11, Cout=3).items()}
    nc = dict(case)
    nc["src_feat"] = case["src_feat"].transpose(2, 3).contiguous().transpose(2, 3)
    nc["weight"] = case["weight"].transpose(0, 1).contiguous().transpose(0, 1)
    assert not nc["src_feat"].is_contiguous()
    out_ref, g_ref, cot = run_conv(ref.epipolar_deform_conv, case)
    out_ext, g_ext, _ = run_conv(ext.epipolar_deform_conv, nc, cot)
    assert_close_scaled(out_ext, out_ref, 1e-10, "forward float64 CUDA")
    for name in g_ref:
        assert_close_scaled(g_ext[name], g_ref[name], 1e-10, f"grad {name} float64 CUDA")


@cuda
@pytest.mark.gpu
@pytest.mark.parametrize("fusion", ["wnet", "mean"])
@pytest.mark.parametrize("mask_dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("vectorize", [False, True])
def test_cuda_update_and_entropy_match_reference(ext, fusion, mask_dtype, vectorize):
    """37x53 pixels: the one-pixel kernel whatever ``vectorize`` says; 32x48 below: the 4-pixel one."""
    if not _cuda_ok():
        pytest.skip("the extension has no CUDA kernels")
    inv, masks, logits, step = make_update(B=2, S=4, H=37, W=53)
    masks, logits = masks.to(mask_dtype), logits.to(mask_dtype)
    lg = logits if fusion == "wnet" else None
    h_ref, hs_ref = ref.hypothesis_update(inv, masks, lg, step, fusion)
    h_ext, hs_ext = ext.hypothesis_update(inv.cuda(), masks.cuda(), None if lg is None else lg.cuda(), step.cuda(), fusion)
    assert_close_scaled(h_ext, h_ref, 1e-6, "H_next CUDA")
    assert_close_scaled(hs_ext, hs_ref, 1e-6, "H_s CUDA")
    args = (inv.cuda(), masks.cuda(), None if lg is None else lg.cuda(), step.cuda(), fusion)
    fused, none = ext.hypothesis_update_fused(*args, vectorize=vectorize)
    assert none is None and torch.equal(fused, h_ext)
    assert update_kernel_widths(lambda: ext.hypothesis_update_fused(*args, vectorize=vectorize)) == {1}  # 1961 pixels
    _check_cuda_update_4_pixels(ext, fusion, mask_dtype, vectorize)
    m = masks.float().clamp(0.01, 0.99).to(mask_dtype)  # away from the float16 clamp bound
    e_ext = ext.entropy(m.cuda())
    assert e_ext.dtype == mask_dtype
    assert_close_scaled(e_ext, ref.entropy(m.double()), {torch.float32: 1e-6}.get(mask_dtype, 1e-2), "entropy CUDA")


def update_kernel_widths(fn) -> set[int]:
    """Pixels per thread (the VEC template argument) of the update kernels that ``fn`` launches."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    names = [e.name for e in prof.events() if "update_kernel" in e.name]
    widths = set()
    for name in names:  # demangled "update_kernel<float, float, false, true, 4>(...)" or mangled "...Li4EE..."
        m = re.search(r"update_kernel<[^<>]*,\s*(\d+)>", name) or re.search(r"update_kernelI.*Li(\d+)EE", name)
        if m:
            widths.add(int(m.group(1)))
    if not widths:
        pytest.fail(f"no update kernel recognised among the profiled kernels: {names or [e.name for e in prof.events()][:8]}")
    return widths


def _check_cuda_update_4_pixels(ext, fusion, mask_dtype, vectorize):
    """The update on 32x48 views (a multiple of 4 pixels), with aligned tensors and with masks
    that start 2 elements into their storage (not aligned to a 4-element pack: the one-pixel kernel)."""
    inv, masks, logits, step = make_update(B=3, S=3, H=32, W=48)
    masks, logits = masks.to(mask_dtype), logits.to(mask_dtype)
    lg = logits if fusion == "wnet" else None
    h_ref, hs_ref = ref.hypothesis_update(inv, masks, lg, step, fusion)
    gpu = [inv.cuda(), masks.cuda(), None if lg is None else lg.cuda(), step.cuda()]
    for write_s in (False, True):
        h_ext, hs_ext = ext.hypothesis_update_fused(*gpu, fusion, write_per_source=write_s, vectorize=vectorize)
        assert_close_scaled(h_ext, h_ref, 1e-6, f"H_next CUDA 32x48 vectorize={vectorize}")
        if write_s:
            assert_close_scaled(hs_ext, hs_ref, 1e-6, f"H_s CUDA 32x48 vectorize={vectorize}")
        run = lambda: ext.hypothesis_update_fused(*gpu, fusion, write_per_source=write_s, vectorize=vectorize)  # noqa: E731
        assert update_kernel_widths(run) == ({4} if vectorize else {1})
    shifted = torch.empty(masks.numel() + 2, dtype=mask_dtype, device="cuda")[2:].view(masks.shape)
    shifted.copy_(gpu[1])
    assert shifted.is_contiguous() and shifted.data_ptr() % (4 * shifted.element_size()) != 0
    h_ext, hs_ext = ext.hypothesis_update_fused(gpu[0], shifted, gpu[2], gpu[3], fusion, write_per_source=True,
                                                vectorize=vectorize)
    assert_close_scaled(h_ext, h_ref, 1e-6, "H_next CUDA, unaligned masks")
    assert_close_scaled(hs_ext, hs_ref, 1e-6, "H_s CUDA, unaligned masks")
    run = lambda: ext.hypothesis_update_fused(gpu[0], shifted, gpu[2], gpu[3], fusion, write_per_source=True,  # noqa: E731
                                              vectorize=vectorize)
    assert update_kernel_widths(run) == {1}


# ----------------------------------------------------------------------------------- model level
def _look_at(center, target):
    center, target = (torch.tensor(v, dtype=torch.float64) for v in (center, target))
    z = target - center
    z = z / z.norm()
    x = torch.linalg.cross(torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    return R, -R @ center


@pytest.mark.parametrize("device,fast,nhwc", [
    ("cpu", False, False), pytest.param("cuda", False, False, marks=[cuda, pytest.mark.gpu]),
    pytest.param("cuda", True, False, marks=[cuda, pytest.mark.gpu]),
    pytest.param("cuda", True, True, marks=[cuda, pytest.mark.gpu])])
def test_model_backend_ext_matches_torch(ext, device, fast, nhwc, monkeypatch):
    """ext vs torch on a full forward pass; ``fast``: the ext run as reconstruct runs it on a GPU
    (channels-last network and features, one source per batch); ``nhwc``: with the CUDA kernels
    that are the default (the NHWC deformable convolution and the 4-pixels-per-thread update), else
    with them switched off (the NCHW convolution and the one-pixel update)."""
    if device == "cuda" and not _cuda_ok():
        pytest.skip("the extension has no CUDA kernels")
    monkeypatch.setenv("IBMVS_NHWC_KERNEL", "1" if nhwc else "0")
    monkeypatch.setenv("IBMVS_VEC_UPDATE", "1" if nhwc else "0")
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False  # the two runs' convolutions may use different algorithms
    try:
        _compare_model_backends(device, fast)
    finally:
        torch.backends.cudnn.allow_tf32 = tf32


def _compare_model_backends(device, fast):
    model_mod = pytest.importorskip("ibmvs.model")
    if not hasattr(model_mod, "IBMVS") or not hasattr(model_mod, "ViewCameras"):
        pytest.skip("ibmvs.model.IBMVS is not available yet")
    IBMVS, ModelConfig, ViewCameras = model_mod.IBMVS, model_mod.ModelConfig, model_mod.ViewCameras
    torch.manual_seed(0)
    model = IBMVS(ModelConfig(iterations=2)).eval().to(device)
    H, W, S = 32, 48, 2
    K = intrinsic_matrix(40.0, 40.0, W / 2, H / 2)
    Rr, tr = _look_at([0.0, 0.0, 0.0], [0.0, 0.0, 2.0])
    poses = [_look_at([0.15 * math.cos(a), 0.05 * math.sin(a), 0.0], [0.0, 0.0, 2.0]) for a in (0.3, 2.5)]
    R, t = relative_pose(Rr, tr, torch.stack([p[0] for p in poses]), torch.stack([p[1] for p in poses]))
    cams = ViewCameras(K[None].float(), K.expand(1, S, 3, 3).float(), R[None].float(), t[None].float())
    ref_img, src_img = torch.rand(1, 3, H, W), torch.rand(1, S, 3, H, W)
    d_min, d_max = torch.tensor([1.0]), torch.tensor([4.0])
    previous = ops.get_backend()
    try:
        outs = {}
        for backend in ("torch", "ext"):
            ops.set_backend(backend)
            if backend == "ext" and fast:
                model.to(memory_format=torch.channels_last)
                model.source_chunk = 1
                ref_img = ref_img.contiguous(memory_format=torch.channels_last)
            with torch.no_grad():
                outs[backend] = model(*(x.to(device) for x in (ref_img, src_img)), cams.to(device),
                                      d_min.to(device), d_max.to(device), return_history=True)
    finally:
        ops.set_backend(previous)
    a, b = outs["torch"], outs["ext"]
    assert torch.isfinite(b.inv_depth).all()
    assert_close_scaled(b.inv_depth, a.inv_depth, 1e-4, "model inverse depth ext vs torch")
    for it_a, it_b in zip(a.history, b.history):
        for la, lb in zip(it_a.levels, it_b.levels):
            assert_close_scaled(lb.masks, la.masks, 1e-4, f"masks at iteration {it_a.t}")
