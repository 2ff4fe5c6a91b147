"""The compiled (C++/CUDA) twins of :mod:`ibmvs.ops._torch_impl`: loading, checks and autograd.

The kernels live in ``csrc/`` at the repository root. They are loaded lazily, on the first call of
:func:`available` or of an op:

1. the prebuilt module ``ibmvs._C`` that ``setup.py`` compiles (``pip install``), if it imports
   and was built against the running torch's major.minor version (and has CUDA when a GPU is
   visible and the JIT route could add it);
2. otherwise a JIT build of the same sources with ``torch.utils.cpp_extension.load`` and ninja,
   cached in ``$IBMVS_EXT_CACHE`` or ``~/.cache/ibmvs/ext-<hash>`` (the hash covers the sources,
   the torch, CUDA and Python versions and the build flags), so it compiles once (~1 min on a
   few cores; a notice is printed to stderr while it does).

Environment switches: ``IBMVS_NO_JIT=1`` skips step 2; ``IBMVS_FORCE_CUDA=1`` builds the CUDA
kernels in step 2 even without a visible GPU; ``IBMVS_NO_CUDA=1`` builds them never;
``IBMVS_JIT_VERBOSE=1`` shows the compiler's output; ``IBMVS_NHWC_KERNEL=1`` sends channels-last
CUDA features to the NHWC forward kernel (see :func:`nhwc_kernel_enabled`); ``IBMVS_VEC_UPDATE=1``
runs the CUDA hypothesis update 4 pixels per thread (see :func:`vectorized_update_enabled`).

Every op checks shapes, dtypes and devices in Python first (``ValueError`` for shapes and
devices, ``TypeError`` for dtypes, one line each) and then runs the kernels; the deformable
convolution and the entropy are ``torch.autograd.Function``s. :func:`hypothesis_update` has no
compiled backward: when a gradient is required it runs the reference implementation instead.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import sys
import threading
from pathlib import Path

import torch

from ibmvs.ops import _torch_impl

ENTROPY_EPS = _torch_impl.ENTROPY_EPS
MAX_TAPS = 25

_CSRC = Path(__file__).resolve().parents[2] / "csrc"
_CPP_SOURCES = ("ops.cpp", "ext.cpp", "epipolar_conv_cpu.cpp", "update_entropy_cpu.cpp")
_CUDA_SOURCES = ("epipolar_conv_cuda.cu", "update_entropy_cuda.cu")
_HEADERS = ("cpu_math.h", "epipolar_conv.h", "epipolar_geometry.h", "update_entropy.h")
_CXX_FLAGS = ["-O3", "-fno-trapping-math"]
_CUDA_FLAGS = ["-O3", "--expt-relaxed-constexpr"]
_FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)

_lock = threading.RLock()
_module = None
_error: str | None = None
_tried = False
_notified = False
_cuda_error: str | None = None


# ---------------------------------------------------------------------------------------------- loading
def _env(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _torch_major_minor() -> str:
    return ".".join(torch.__version__.split("+")[0].split(".")[:2])


def _jit_wants_cuda() -> bool:
    if _env("IBMVS_NO_CUDA") or torch.version.cuda is None:
        return False
    from torch.utils.cpp_extension import CUDA_HOME

    if CUDA_HOME is None or not (Path(CUDA_HOME) / "bin" / "nvcc").exists():
        return False
    return _env("IBMVS_FORCE_CUDA") or torch.cuda.is_available()


def _load_prebuilt():
    """``(module, None)`` or ``(None, reason)`` for the ``ibmvs._C`` module built by setup.py."""
    try:
        mod = importlib.import_module("ibmvs._C")
    except ImportError as exc:  # not built, or built against another torch (undefined symbols)
        return None, f"no usable prebuilt ibmvs._C ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
    built = getattr(mod, "torch_version", "?")
    if built != _torch_major_minor():
        return None, f"prebuilt ibmvs._C was built for torch {built}, running {_torch_major_minor()}"
    digest = getattr(mod, "source_digest", "")
    if digest and _sources_present() and digest != "x" + _source_digest():
        return None, "prebuilt ibmvs._C is older than the sources in csrc/"
    return mod, None


def _sources_present() -> bool:
    return all((_CSRC / n).is_file() for n in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS)


def _source_digest() -> str:
    """Digest of the csrc/ files (the recipe of setup.py's ``_source_digest``)."""
    digest = hashlib.sha256()
    for name in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS:
        digest.update(name.encode())
        digest.update((_CSRC / name).read_bytes())
    return digest.hexdigest()[:16]


def _cache_dir(with_cuda: bool) -> Path:
    digest = hashlib.sha256(_source_digest().encode())
    for part in (torch.__version__, str(torch.version.cuda), sys.version, str(with_cuda), " ".join(_CXX_FLAGS),
                 " ".join(_CUDA_FLAGS)):
        digest.update(part.encode())
    root = os.environ.get("IBMVS_EXT_CACHE")
    if root:
        base = Path(root)
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ibmvs"
    return base / f"ext-{digest.hexdigest()[:16]}"


def _load_jit(with_cuda: bool | None = None, retry_cpu: bool = True):
    """``(module, None)`` or ``(None, reason)`` from a (cached) JIT build of ``csrc/``.

    ``with_cuda=None`` builds the CUDA kernels when :func:`_jit_wants_cuda`; a failed CUDA build
    is retried without them if ``retry_cpu`` (the reason of the failure is kept in ``_cuda_error``).
    """
    global _cuda_error
    missing = [n for n in _CPP_SOURCES + _CUDA_SOURCES + _HEADERS if not (_CSRC / n).is_file()]
    if missing:
        return None, f"sources not found in {_CSRC} (missing {missing[0]})"
    try:
        from torch.utils import cpp_extension
    except Exception as exc:  # pragma: no cover - torch always ships it
        return None, f"torch.utils.cpp_extension unavailable: {exc}"
    if not cpp_extension.is_ninja_available():
        return None, "ninja is not installed (pip install ninja), needed for the JIT build"
    if with_cuda is None:
        with_cuda = _jit_wants_cuda()
    build_dir = _cache_dir(with_cuda)
    name = f"ibmvs_ext_{build_dir.name[4:]}"
    sources = [str(_CSRC / n) for n in _CPP_SOURCES]
    if with_cuda:
        sources += [str(_CSRC / n) for n in _CUDA_SOURCES]
    defines = ["-DIBMVS_WITH_CUDA"] if with_cuda else []
    build_dir.mkdir(parents=True, exist_ok=True)
    if not any(build_dir.glob(f"{name}*.so")) and not any(build_dir.glob(f"{name}*.pyd")):
        kind, eta = ("C++/CUDA", "a few minutes") if with_cuda else ("C++", "~1 min")
        print(f"ibmvs: compiling the {kind} extension (first use, {eta}) into {build_dir} ...",
              file=sys.stderr, flush=True)
    try:
        mod = cpp_extension.load(
            name=name,
            sources=sources,
            extra_cflags=_CXX_FLAGS + defines,
            extra_cuda_cflags=_CUDA_FLAGS + defines,
            extra_include_paths=[str(_CSRC)],
            build_directory=str(build_dir),
            with_cuda=with_cuda,
            verbose=_env("IBMVS_JIT_VERBOSE"),
        )
    except Exception as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
        reason = f"JIT build failed: {first[:200]} (IBMVS_JIT_VERBOSE=1 shows the compiler output)"
        if with_cuda:
            _cuda_error = reason
            if retry_cpu:
                return _load_jit(with_cuda=False)
        return None, reason
    return mod, None


def _load():
    """The compiled module, loading it on first use; ``(module or None, reason or None)``."""
    global _module, _error, _tried
    with _lock:
        if _tried:
            return _module, _error
        _tried = True
        mod, reason = _load_prebuilt()
        if mod is not None and not mod.has_cuda() and _jit_wants_cuda() and not _env("IBMVS_NO_JIT"):
            jit, _ = _load_jit(with_cuda=True, retry_cpu=False)  # the prebuilt one has no CUDA kernels
            mod = jit or mod
        if mod is None:
            if _env("IBMVS_NO_JIT"):
                reason = f"{reason}; JIT build disabled by IBMVS_NO_JIT"
            else:
                mod, jit_reason = _load_jit()
                reason = None if mod is not None else f"{jit_reason}; {reason}"
        _module, _error = mod, reason
        return _module, _error


def available(required: bool = False) -> bool:
    """Whether the compiled extension can be used (loads or builds it on the first call).

    Args:
        required: raise ``ImportError`` with the reason when it cannot be loaded (backend
            ``'ext'``); otherwise return False and print a one-line notice once (``'auto'``),
            also when a GPU is visible but the loaded build has no CUDA kernels.
    """
    global _notified
    mod, reason = _load()
    if mod is not None:
        if required or mod.has_cuda() or not torch.cuda.is_available():
            return True
        # 'auto' on a GPU machine with a CPU-only build: the reference's CUDA path beats failing
        reason = "it was built without CUDA kernels and a GPU is visible"
        if _cuda_error:
            reason += f"; CUDA {_cuda_error}"
    elif required:
        raise ImportError(f"ibmvs: compiled extension unavailable ({reason})")
    with _lock:
        if not _notified:
            _notified = True
            print(f"ibmvs: compiled extension unavailable ({reason}); using the pure-PyTorch path",
                  file=sys.stderr, flush=True)
    return False


def has_cuda() -> bool:
    """Whether the loaded extension contains the CUDA kernels (False when it is unavailable)."""
    mod, _ = _load()
    return mod is not None and bool(mod.has_cuda())


def _lib(device: torch.device):
    mod, reason = _load()
    if mod is None:
        raise ImportError(f"ibmvs: compiled extension unavailable ({reason})")
    if device.type == "cuda" and not mod.has_cuda():
        raise RuntimeError("ibmvs: the compiled extension was built without CUDA kernels; rebuild it with nvcc "
                           "available (or IBMVS_FORCE_CUDA=1), or use backend='torch'")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"ibmvs: the compiled extension supports CPU and CUDA tensors, got {device}")
    return mod


# ---------------------------------------------------------------------------------------------- checks
def _check_tensor(op: str, name: str, x, device: torch.device | None = None, float_only: bool = True) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a torch.Tensor, got {type(x).__name__}")
    if float_only and not x.is_floating_point():
        raise TypeError(f"{op}: {name} must be a floating-point tensor, got {x.dtype}")
    if device is not None and x.device != device:
        raise ValueError(f"{op}: {name} is on {x.device} but src/first input is on {device}; "
                         "move all inputs to one device")


def _check_shape(op: str, name: str, x: torch.Tensor, shape: tuple, what: str) -> None:
    if tuple(x.shape) != shape:
        raise ValueError(f"{op}: {name} must be {what} = {list(shape)}, got {list(x.shape)}")


def _check_conv(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias) -> None:
    op = "epipolar_deform_conv"
    _check_tensor(op, "src_feat", src_feat)
    dev = src_feat.device
    if src_feat.dim() != 4:
        raise ValueError(f"{op}: src_feat must be [N, C, Hs, Ws], got {list(src_feat.shape)}")
    if src_feat.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{op}: src_feat must be float32, float64, float16 or bfloat16, got {src_feat.dtype}")
    N, C = src_feat.shape[:2]
    for name, x in (("inv_depth", inv_depth), ("K_ref_inv", K_ref_inv), ("K_src", K_src), ("R", R), ("t", t),
                    ("weight", weight)):
        _check_tensor(op, name, x, dev)
    if inv_depth.dim() != 4 or inv_depth.shape[0] != N or inv_depth.shape[1] != 1:
        raise ValueError(f"{op}: inv_depth must be [N, 1, H, W] with N = {N}, got {list(inv_depth.shape)}")
    for name, x in (("K_ref_inv", K_ref_inv), ("K_src", K_src), ("R", R)):
        _check_shape(op, name, x, (N, 3, 3), "[N, 3, 3]")
    _check_shape(op, "t", t, (N, 3), "[N, 3]")
    if weight.dim() != 3 or weight.shape[1] != C or not 1 <= weight.shape[2] <= MAX_TAPS:
        raise ValueError(f"{op}: weight must be [Cout, C, K] with C = {C} and 1 <= K <= {MAX_TAPS}, "
                         f"got {list(weight.shape)}")
    if bias is not None:
        _check_tensor(op, "bias", bias, dev)
        _check_shape(op, "bias", bias, (weight.shape[0],), "[Cout]")


def _needs_grad(*xs) -> bool:
    return torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in xs)


# ---------------------------------------------------------------------------------------------- deform conv
class _EpipolarDeformConv(torch.autograd.Function):
    """Autograd of the fused kernel: gradients for src_feat, weight and bias (none for geometry)."""

    @staticmethod
    def forward(ctx, src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias):
        lib = _lib(src_feat.device)
        out = lib.epipolar_deform_conv_forward(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias)
        ctx.save_for_backward(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight)
        ctx.has_bias = bias is not None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        src_feat, inv_depth, K_ref_inv, K_src, R, t, weight = ctx.saved_tensors
        need = ctx.needs_input_grad
        grad_src = grad_w = grad_b = None
        if need[0] or need[6] or (ctx.has_bias and need[7]):
            lib = _lib(src_feat.device)
            grad_src, grad_w, grad_b = lib.epipolar_deform_conv_backward(
                grad_out, src_feat, inv_depth, K_ref_inv, K_src, R, t, weight,
                bool(need[0]), bool(need[6]), bool(ctx.has_bias and need[7]))
        return grad_src, None, None, None, None, None, grad_w, grad_b


def nhwc_kernel_enabled() -> bool:
    """Whether channels-last CUDA features go to the NHWC forward kernel (``IBMVS_NHWC_KERNEL=1``).

    Off by default: that kernel compiles (CI) and passes its tests when the CUDA sources run on
    CPU threads (tests/test_cuda_emulated.py), but its GPU tests have not yet run on a GPU and it
    has not been timed there; until then channels-last features are made contiguous and take the
    NCHW kernel that has been verified and timed on a GPU.
    """
    return _env("IBMVS_NHWC_KERNEL")


def sampling_layout(src_feat: torch.Tensor) -> torch.Tensor:
    """``src_feat`` in the memory layout the compiled sampling reads without copying it: channels-last
    as it is on the CPU and for the NHWC kernel (CUDA, :func:`nhwc_kernel_enabled`), else contiguous
    (NCHW)."""
    if src_feat.device.type == "cpu" or (src_feat.is_cuda and nhwc_kernel_enabled()):
        if src_feat.dim() == 4 and src_feat.is_contiguous(memory_format=torch.channels_last):
            return src_feat
    return src_feat.contiguous()


def epipolar_deform_conv(
    src_feat: torch.Tensor,
    inv_depth: torch.Tensor,
    K_ref_inv: torch.Tensor,
    K_src: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
) -> torch.Tensor:
    """Compiled :func:`ibmvs.ops._torch_impl.epipolar_deform_conv` (same arguments and result).

    The geometry (``inv_depth`` and the cameras) is evaluated in float32 (float64 for float64
    features) whatever its input dtype, and receives no gradient; ``weight`` and ``bias`` are
    cast to the features' dtype (differentiably), as the reference does.

    Args:
        src_feat: ``[N, C, Hs, Ws]`` float32 / float64 / float16 / bfloat16.
        inv_depth: ``[N, 1, H, W]``.
        K_ref_inv, K_src, R: ``[N, 3, 3]``; t: ``[N, 3]`` (one set per batch element, on the
            device of ``src_feat``).
        weight: ``[Cout, C, K]`` with ``K <= 25``; bias: ``[Cout]`` or None.
    Returns:
        ``[N, Cout, H, W]`` in the dtype of ``src_feat``.
    """
    _check_conv(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias)
    src_feat = sampling_layout(src_feat)  # a no-op when the caller prepared the features (IBMVS.prepare)
    weight = weight.to(src_feat.dtype)
    bias = None if bias is None else bias.to(src_feat.dtype)
    geo = (x.detach() for x in (inv_depth, K_ref_inv, K_src, R, t))
    return _EpipolarDeformConv.apply(src_feat, *geo, weight, bias)


# ---------------------------------------------------------------------------------------------- update
def _check_update(inv_depth, masks, weights_logit, step, fusion) -> None:
    op = "hypothesis_update"
    if fusion not in ("wnet", "mean"):
        raise ValueError(f"unknown fusion mode {fusion!r} (expected 'wnet' or 'mean')")
    _check_tensor(op, "inv_depth", inv_depth)
    dev = inv_depth.device
    _check_tensor(op, "masks", masks, dev)
    if inv_depth.dim() != 4 or inv_depth.shape[1] != 1:
        raise ValueError(f"{op}: inv_depth must be [B, 1, H, W], got {list(inv_depth.shape)}")
    B, _, H, W = inv_depth.shape
    if masks.dim() != 4 or masks.shape[0] != B or tuple(masks.shape[2:]) != (H, W) or masks.shape[1] < 1:
        raise ValueError(f"{op}: masks must be [B, S, H, W] = [{B}, S, {H}, {W}] with S >= 1, got {list(masks.shape)}")
    if masks.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{op}: masks must be float32, float64, float16 or bfloat16, got {masks.dtype}")
    if fusion == "wnet":
        if weights_logit is None:
            raise ValueError(f"{op}: weights_logit is required for fusion 'wnet'")
        _check_tensor(op, "weights_logit", weights_logit, dev)
        if weights_logit.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"{op}: weights_logit must be float32, float64, float16 or bfloat16, "
                            f"got {weights_logit.dtype}")
        _check_shape(op, "weights_logit", weights_logit, tuple(masks.shape), "[B, S, H, W]")
    _check_tensor(op, "step", step, float_only=False)
    if step.numel() not in (1, B):
        raise ValueError(f"{op}: step must have B = {B} entries (or 1), got shape {list(step.shape)}")


def vectorized_update_enabled() -> bool:
    """Whether the CUDA update runs 4 pixels per thread with wide loads (``IBMVS_VEC_UPDATE=1``).

    Off by default: the variant compiles (CI) and passes its tests when the CUDA sources run on
    CPU threads (tests/test_cuda_emulated.py), but its GPU tests have not yet run on a GPU and
    it has not been timed there. The default one pixel per thread is the same kernel template
    with a width of 1: per pixel the arithmetic of the kernel that passed the GPU tests on the
    H200 (benchmarks/results/gpu_tests_nvidia_h200_2026-12-17.log), rewritten since, emulated
    but not yet run on a GPU either; the 4-pixel width adds the packing and the alignment checks.
    """
    return _env("IBMVS_VEC_UPDATE")


def hypothesis_update_fused(
    inv_depth: torch.Tensor,
    masks: torch.Tensor,
    weights_logit: torch.Tensor | None,
    step: torch.Tensor,
    fusion: str = "wnet",
    write_per_source: bool = False,
    vectorize: bool | None = None,
):
    """The compiled update; ``write_per_source=False`` skips writing ``H_s`` (returned as None).

    Same arguments and results as :func:`ibmvs.ops._torch_impl.hypothesis_update`, forward only.
    ``vectorize``: the CUDA kernel's 4-pixels-per-thread variant (same results; used where the
    pixel count is a multiple of 4 and the tensors are aligned); None: :func:`vectorized_update_enabled`.
    """
    _check_update(inv_depth, masks, weights_logit, step, fusion)
    lib = _lib(inv_depth.device)
    logits = weights_logit if fusion == "wnet" else None
    vec = vectorized_update_enabled() if vectorize is None else bool(vectorize)
    fused, per_source = lib.hypothesis_update(inv_depth.detach(), masks.detach(),
                                              None if logits is None else logits.detach(), step.detach(), fusion,
                                              bool(write_per_source), vec)
    return fused, per_source


def hypothesis_update(
    inv_depth: torch.Tensor,
    masks: torch.Tensor,
    weights_logit: torch.Tensor | None,
    step: torch.Tensor,
    fusion: str = "wnet",
    per_source: bool = True,
):
    """Compiled :func:`ibmvs.ops._torch_impl.hypothesis_update`: ``(H^{t+1} [B, 1, H, W], H_s [B, S, H, W] or None)``.

    The kernel has no backward: when autograd needs a gradient through the update (an input
    requires grad and grad mode is on), the differentiable reference is used instead.
    """
    if _needs_grad(inv_depth, masks, weights_logit if fusion == "wnet" else None, step):
        _check_update(inv_depth, masks, weights_logit, step, fusion)
        return _torch_impl.hypothesis_update(inv_depth, masks, weights_logit, step, fusion, per_source)
    return hypothesis_update_fused(inv_depth, masks, weights_logit, step, fusion, write_per_source=per_source)


# ---------------------------------------------------------------------------------------------- entropy
class _Entropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, masks, eps):
        lib = _lib(masks.device)
        ctx.save_for_backward(masks)
        ctx.eps = eps
        return lib.entropy_forward(masks, eps)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (masks,) = ctx.saved_tensors
        return _lib(masks.device).entropy_backward(grad, masks, ctx.eps), None


class _SigmoidEntropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, eps):
        masks, ent = _lib(logits.device).sigmoid_entropy(logits, eps)
        ctx.save_for_backward(masks)
        ctx.eps = eps
        return masks, ent

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_masks, grad_ent):
        (masks,) = ctx.saved_tensors
        total = torch.zeros_like(masks) if grad_masks is None else grad_masks.to(masks.dtype)
        if grad_ent is not None:
            total = total + _lib(masks.device).entropy_backward(grad_ent, masks, ctx.eps)
        return total * masks * (1 - masks), None


def _check_masks(op: str, masks) -> None:
    _check_tensor(op, "masks", masks)
    if masks.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{op}: masks must be float32, float64, float16 or bfloat16, got {masks.dtype}")


def entropy(masks: torch.Tensor, eps: float = ENTROPY_EPS) -> torch.Tensor:
    """Compiled :func:`ibmvs.ops._torch_impl.entropy` (differentiable): ``[...] -> [...]``.

    Computed in float32 (float64 for float64) and returned in the dtype of ``masks``; unlike the
    reference evaluated in float16, the clamp bound ``1 - eps`` is applied in float32, so
    float16 masks equal to 1 give a finite entropy.
    """
    _check_masks("entropy", masks)
    return _Entropy.apply(masks, float(eps))


def sigmoid_entropy(logits: torch.Tensor, eps: float = ENTROPY_EPS):
    """Fused ``B = sigmoid(logits)`` and ``entropy(B, eps)`` in one pass (differentiable).

    Args:
        logits: ``[...]`` pre-sigmoid mask logits.
    Returns:
        ``(masks [...], entropy [...])`` in the dtype of ``logits``.
    """
    _check_masks("sigmoid_entropy", logits)
    return _SigmoidEntropy.apply(logits, float(eps))


def reset_for_tests() -> None:
    """Forget the loaded module and the one-time notice (tests only)."""
    global _module, _error, _tried, _notified, _cuda_error
    with _lock:
        _module, _error, _tried, _notified, _cuda_error = None, None, False, False, None
