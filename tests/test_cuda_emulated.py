"""The CUDA kernels of csrc/*.cu, run on the CPU by tests/cuda_emulation, against the PyTorch reference.

cuda_emulation.h executes the CUDA sources as written, one host thread per CUDA thread (blocks
in turn, __syncthreads and warp shuffles / votes as barriers), so that the kernels' indexing,
memory layouts, vector widths, shared memory and warp code are tested on a machine without a
GPU. It says nothing about speed; the GPU tests of tests/test_ops_ext.py run the same kernels on
the device. Inputs sit inside NaN-filled buffers, so a read past a tensor's end shows as NaN, and
the last test runs the others again on an AddressSanitizer build (any access outside a tensor).
"""
from __future__ import annotations

import math
import os
import shutil

import pytest
import torch

from ibmvs.ops import _ext, _loader
from ibmvs.ops import _torch_impl as ref
from tests.test_ops_ext import assert_close_scaled, in_nan_buffer, make_case, make_update

THREADS = 256  # the kernels' block size
# set by test_emulated_kernels_under_address_sanitizer for its subprocess (libasan preloaded)
SANITIZED = os.environ.get("IBMVS_EMULATION_ASAN") == "1"


def skip_without_toolchain() -> None:
    """The emulated module is a JIT build: it needs a C++ compiler and ninja (a build that fails
    with them present is a test failure, not a skip)."""
    from torch.utils import cpp_extension

    if shutil.which(os.environ.get("CXX", "c++")) is None or not cpp_extension.is_ninja_available():
        pytest.skip("no C++ compiler or ninja here for the JIT build of the emulated kernels")


@pytest.fixture(scope="module")
def emu():
    skip_without_toolchain()
    from tests.cuda_emulation import build

    return build.load(sanitize=SANITIZED)


@pytest.fixture(scope="module")
def selftest():
    skip_without_toolchain()
    from tests.cuda_emulation import build

    return build.load_selftest()


def last_launch(emu) -> dict:
    launches = emu.emulated_launches()
    assert len(launches) == 1, launches
    return launches[0]


# ----------------------------------------------------------------------------------- hypothesis update
@pytest.mark.parametrize("fusion", ["wnet", "mean"])
@pytest.mark.parametrize("mask_dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("vectorize", [False, True])
@pytest.mark.parametrize("shape", [(3, 3, 32, 48), (2, 4, 37, 53)])  # H*W a multiple of 4, and not
def test_update_kernel_matches_reference(emu, fusion, mask_dtype, vectorize, shape):
    B, S, H, W = shape
    inv, masks, logits, step = make_update(B=B, S=S, H=H, W=W)
    masks, logits = masks.to(mask_dtype), logits.to(mask_dtype)
    lg = logits if fusion == "wnet" else None
    h_ref, hs_ref = ref.hypothesis_update(inv, masks, lg, step, fusion)
    width = 4 if vectorize and (H * W) % 4 == 0 else 1
    for write_s, mask_offset in ((False, 64), (True, 64), (True, 66)):  # 66: masks off their 4-element packs
        args = [in_nan_buffer(inv), in_nan_buffer(masks, mask_offset), None if lg is None else in_nan_buffer(lg), step]
        emu.clear_emulated_launches()
        h, hs = emu.hypothesis_update(*args, fusion, write_s, vectorize)
        assert_close_scaled(h, h_ref, 1e-6, f"H_next write_s={write_s}")
        if write_s:
            assert_close_scaled(hs, hs_ref, 1e-6, "H_s")
        else:
            assert hs is None
        w = width if mask_offset == 64 else 1
        launch = last_launch(emu)
        assert launch["grid"] == (math.ceil(math.ceil(H * W / w) / THREADS), B, 1), f"{w} pixels per thread"
        assert launch["packed_bytes"] == 4 * w  # float32 results: w at once


def test_update_kernel_float64_stays_one_pixel_per_thread(emu):
    inv, masks, logits, step = make_update(B=2, S=3, H=8, W=16, dtype=torch.float64)
    h_ref, hs_ref = ref.hypothesis_update(inv, masks, logits, step, "wnet")
    emu.clear_emulated_launches()
    h, hs = emu.hypothesis_update(inv, masks, logits, step, "wnet", True, True)
    assert h.dtype == torch.float64
    assert_close_scaled(h, h_ref, 1e-13, "H_next float64")
    assert_close_scaled(hs, hs_ref, 1e-13, "H_s float64")
    assert last_launch(emu)["grid"] == (1, 2, 1)
    assert last_launch(emu)["packed_bytes"] == 8  # one float64 at a time


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-6), (torch.float64, 1e-12), (torch.float16, 1e-2),
                                       (torch.bfloat16, 2e-2)])
def test_entropy_kernels_match_reference(emu, dtype, tol):
    g = torch.Generator().manual_seed(3)
    m = torch.rand(2, 3, 17, 19, generator=g, dtype=torch.float64).clamp(0.01, 0.99)
    m.view(-1)[:2] = torch.tensor([0.0, 1.0], dtype=torch.float64)
    m = m.to(dtype)
    exact = m.double().requires_grad_(True)
    e_ref = ref.entropy(exact)
    assert_close_scaled(emu.entropy_forward(in_nan_buffer(m), _ext.ENTROPY_EPS), e_ref, tol, "entropy")
    cot = torch.randn(m.shape, generator=g, dtype=torch.float64).to(dtype)
    (g_ref,) = torch.autograd.grad(e_ref, exact, cot.double())
    g_emu = emu.entropy_backward(in_nan_buffer(cot), in_nan_buffer(m), _ext.ENTROPY_EPS)
    assert_close_scaled(g_emu, g_ref, tol * 10, "entropy gradient")
    z = (4 * torch.randn(2, 3, 17, 19, generator=g, dtype=torch.float64)).to(dtype)
    b_emu, e_emu = emu.sigmoid_entropy(in_nan_buffer(z), _ext.ENTROPY_EPS)
    b_ref = torch.sigmoid(z.double())
    assert_close_scaled(b_emu, b_ref, tol, "sigmoid")
    assert_close_scaled(e_emu, ref.entropy(b_emu.double()), tol, "sigmoid entropy")


# ----------------------------------------------------------------------------------- deformable convolution
CONV_TOL = {torch.float32: 2e-4, torch.float16: 4e-3, torch.bfloat16: 3e-2, torch.float64: 1e-10}


def conv_inputs(shape, dtype, seed):
    """(inputs in ``dtype`` / float32 geometry, the same values in float64 for the reference)."""
    case = make_case(**shape, seed=seed)
    low = {k: None if v is None else (v.to(dtype) if k in ("src_feat", "weight", "bias") else v.to(
        torch.float64 if dtype == torch.float64 else torch.float32)) for k, v in case.items()}
    exact = {k: None if v is None else v.double() for k, v in low.items()}
    return low, exact


def conv_args(low, src):
    """(src, inv_depth, K_ref_inv, K_src, R, t, weight) of the extension's conv entry points."""
    return src, in_nan_buffer(low["inv_depth"]), low["K_ref_inv"], low["K_src"], low["R"], low["t"], low["weight"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64])
@pytest.mark.parametrize("shape,layout,vector", [
    (dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8), "nchw", False),
    (dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8), "nhwc", True),  # 16-byte loads
    (dict(N=2, C=8, Hs=24, Ws=32, H=16, W=20, Cout=8), "nhwc-misaligned", False),  # element loads
    (dict(N=3, C=5, Hs=21, Ws=19, H=13, W=17, Cout=7), "nhwc", False),  # C not a multiple of the vector
    (dict(N=1, C=32, Hs=19, Ws=23, H=11, W=13, Cout=40), "nchw", False),  # two output tiles
    (dict(N=1, C=32, Hs=19, Ws=23, H=11, W=13, Cout=40), "nhwc", True),
])
def test_conv_forward_kernels_match_reference(emu, dtype, shape, layout, vector):
    low, exact = conv_inputs(shape, dtype, seed=7)
    out_ref = ref.epipolar_deform_conv(**exact)
    nhwc = layout.startswith("nhwc")
    src = in_nan_buffer(low["src_feat"], 65 if layout == "nhwc-misaligned" else 64, channels_last=nhwc)
    assert nhwc != src.is_contiguous()
    emu.clear_emulated_launches()
    out = emu.epipolar_deform_conv_forward(*conv_args(low, src), low["bias"])
    assert out.dtype == dtype
    assert out.is_contiguous(memory_format=torch.channels_last if nhwc else torch.contiguous_format)
    assert_close_scaled(out, out_ref, CONV_TOL[dtype], f"forward {layout} {dtype}")
    launch = last_launch(emu)
    assert (launch["vector_loads"] > 0) == vector, launch


def test_conv_forward_opts_in_to_more_shared_memory(emu):
    """64 channels x 25 taps x a tile of 8 float32 weights = 51200 bytes: above the 48 KiB default,
    so the launch needs cudaFuncSetAttribute (the emulation rejects it otherwise)."""
    low, exact = conv_inputs(dict(N=1, C=64, Hs=12, Ws=14, H=7, W=9, Cout=8), torch.float32, seed=5)
    emu.clear_emulated_launches()
    out = emu.epipolar_deform_conv_forward(*conv_args(low, in_nan_buffer(low["src_feat"])), low["bias"])
    assert_close_scaled(out, ref.epipolar_deform_conv(**exact), CONV_TOL[torch.float32], "forward, 64 channels")
    assert last_launch(emu)["shared_bytes"] == 64 * 25 * 8 * 4


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("Cout", [3, 1])  # an output tile of 4 (one padded channel) and of 1
def test_conv_backward_kernels_match_reference(emu, dtype, Cout):
    shape = dict(N=2, C=4, Hs=15, Ws=18, H=9, W=11, Cout=Cout)
    low, exact = conv_inputs(shape, dtype, seed=9)
    leaves = {k: exact[k].clone().requires_grad_(True) for k in ("src_feat", "weight")}
    out = ref.epipolar_deform_conv(**dict(exact, **leaves))
    cot = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(dtype)
    g_src, g_w = torch.autograd.grad(out, list(leaves.values()), cot.double())
    args = (in_nan_buffer(cot), *conv_args(low, in_nan_buffer(low["src_feat"])))
    for need_src, need_w in ((True, True), (True, False), (False, True)):
        gs, gw, gb = emu.epipolar_deform_conv_backward(*args, need_src, need_w, True)
        assert (gs is not None) == need_src and (gw is not None) == need_w
        if need_src:
            assert_close_scaled(gs, g_src, CONV_TOL[dtype], f"grad src {dtype}")
        if need_w:
            assert_close_scaled(gw, g_w, 4 * CONV_TOL[dtype], f"grad weight {dtype}")
        assert_close_scaled(gb, cot.double().sum((0, 2, 3)), CONV_TOL[dtype], "grad bias")


# ----------------------------------------------------------------------------------- the emulation itself
def test_emulation_runs_correct_warp_block_and_atomic_code(selftest):
    assert selftest.shuffle(-1) == [i ^ 5 for i in range(32)]
    assert selftest.block_reverse(True) == [float(255 - i) for i in range(256)]
    assert selftest.count(4, 256) == 1024
    assert selftest.vector_load(0) == [float(4 * i) for i in range(32)]
    assert all(math.isnan(v) for v in selftest.dynamic_read(1024, False))  # never written: 0xff bytes
    assert all(math.isnan(v) for v in selftest.dynamic_read(60000, True))


@pytest.mark.parametrize("fault,message", [
    ("shuffle", "different warp operations"),  # lane 3 exits before a full-mask shuffle
    ("diverged", "different warp operations"),  # half the lanes vote, half shuffle
    ("dynamic_read", "cudaFuncSetAttribute missing"),  # 60000 bytes without the opt-in
    ("vector_load", "not aligned to 16 bytes"),
])
def test_emulation_rejects_faulty_kernels(selftest, fault, message):
    call = {"shuffle": lambda: selftest.shuffle(3), "diverged": selftest.diverged,
            "dynamic_read": lambda: selftest.dynamic_read(60000, False), "vector_load": lambda: selftest.vector_load(1)}
    with pytest.raises(RuntimeError, match=message):
        call[fault]()


# ----------------------------------------------------------------------------------- the model on them
def test_model_gpu_path_on_emulated_kernels_matches_torch(emu, monkeypatch):
    """The network as reconstruct runs it on a GPU (channels-last layers and features, one source per
    chunk, the NHWC forward kernel and 4-pixel update, the CUDA defaults) on the emulated CUDA kernels, against
    the pure-PyTorch backend: the integration the GPU test ``test_model_backend_ext_matches_torch
    [cuda-True-True]`` checks on the device."""
    from tests.test_ops_ext import _compare_model_backends

    monkeypatch.setattr(_loader, "_module", emu)
    monkeypatch.setattr(_loader, "_error", None)
    monkeypatch.setattr(_loader, "_tried", True)
    monkeypatch.setattr(_ext, "sampling_layout", lambda x: x)  # what it returns on CUDA with the NHWC kernel
    monkeypatch.setenv("IBMVS_VEC_UPDATE", "1")
    emu.clear_emulated_launches()
    _compare_model_backends("cpu", fast=True)
    launches = emu.emulated_launches()
    assert any(launch["vector_loads"] > 0 for launch in launches), "the NHWC kernel with 16-byte loads never ran"
    assert max(launch["packed_bytes"] for launch in launches) == 16, "the 4-pixel update never ran"


# ----------------------------------------------------------------------------------- out-of-bounds accesses
def test_emulated_kernels_under_address_sanitizer():
    """The tests above again, in a subprocess, on a build with AddressSanitizer: any read or write
    of a kernel outside its tensors' memory (CPU tensors here, so heap blocks with red zones) stops
    the run with ASan's report. Skips where the compiler has no libasan."""
    import subprocess
    import sys
    from pathlib import Path

    if SANITIZED:
        pytest.skip("this is the sanitized run")
    skip_without_toolchain()
    try:
        lib = subprocess.run(["g++", "-print-file-name=libasan.so"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        lib = ""
    if not lib or not Path(lib).is_file():
        pytest.skip("g++ has no libasan.so here")
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, LD_PRELOAD=lib, ASAN_OPTIONS="detect_leaks=0", IBMVS_EMULATION_ASAN="1")
    # -s: ASan writes its report to the process's stderr, which pytest's capture would swallow on abort
    cmd = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(Path(__file__)),
           "-k", "not sanitizer and not emulation_"]
    run = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=1800)
    report = [ln for ln in (run.stderr + run.stdout).splitlines() if "AddressSanitizer" in ln or " passed" in ln
              or "failed" in ln or "Error" in ln]
    assert run.returncode == 0, "\n".join(report[:12]) or (run.stdout + run.stderr)[-3000:]
    assert " passed" in run.stdout and "failed" not in run.stdout
