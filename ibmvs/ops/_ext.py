"""The compiled (C++/CUDA) twins of :mod:`ibmvs.ops._torch_impl`: checks and autograd.

The compiled module is loaded (or built) on first use by :mod:`ibmvs.ops._loader`. Environment
switches of the kernels, both on by default: ``IBMVS_NHWC_KERNEL=0`` makes channels-last CUDA
features contiguous for the NCHW forward kernel instead of the NHWC one (see
:func:`nhwc_kernel_enabled`); ``IBMVS_VEC_UPDATE=0`` runs the CUDA hypothesis update one pixel per
thread instead of four (see :func:`vectorized_update_enabled`).

Every op checks shapes, dtypes and devices in Python first (``ValueError`` for shapes and
devices, ``TypeError`` for dtypes, one line each) and then runs the kernels; the deformable
convolution and the entropy are ``torch.autograd.Function``s. :func:`hypothesis_update` has no
compiled backward: when a gradient is required it runs the reference implementation instead.
"""
from __future__ import annotations

import torch

from ibmvs.ops import _torch_impl
from ibmvs.ops._loader import available, compiled_module, env_flag, has_cuda

__all__ = ["available", "has_cuda", "epipolar_deform_conv", "sampling_layout", "hypothesis_update",
           "hypothesis_update_fused", "entropy", "sigmoid_entropy", "nhwc_kernel_enabled",
           "vectorized_update_enabled", "ENTROPY_EPS", "MAX_TAPS"]

ENTROPY_EPS = _torch_impl.ENTROPY_EPS
MAX_TAPS = 25
_FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)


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
        lib = compiled_module(src_feat.device)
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
            lib = compiled_module(src_feat.device)
            grad_src, grad_w, grad_b = lib.epipolar_deform_conv_backward(
                grad_out, src_feat, inv_depth, K_ref_inv, K_src, R, t, weight,
                bool(need[0]), bool(need[6]), bool(ctx.has_bias and need[7]))
        return grad_src, None, None, None, None, None, grad_w, grad_b


def nhwc_kernel_enabled() -> bool:
    """Whether channels-last CUDA features go to the NHWC forward kernel (on unless ``IBMVS_NHWC_KERNEL=0``).

    On since its GPU tests passed on an H100 (2026-12-21, 44 of 44 ``-m gpu`` tests,
    benchmarks/results/gpu_tests_nvidia_h100_2026-12-21.log), where it ran the forward at
    1984x1312 in 4.0 ms against the NCHW kernel's 21.1 (bfloat16; benchmarks/OPS.md). Off, the
    channels-last features are made contiguous and take the NCHW kernel.
    """
    return env_flag("IBMVS_NHWC_KERNEL", default=True)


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
    """Whether the CUDA update runs 4 pixels per thread with wide loads (on unless ``IBMVS_VEC_UPDATE=0``).

    On since its GPU tests passed on an H100 (2026-12-21, with the one-pixel width, the same
    kernel template); there it moved 1752-1889 GB/s in float32 against 1743-1779 for one pixel per
    thread, and 1448-1818 against 1223-1682 in float16 (benchmarks/OPS.md). Tensors whose pixel
    count is not a multiple of 4 or that are not aligned take the one-pixel width anyway.
    """
    return env_flag("IBMVS_VEC_UPDATE", default=True)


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
    lib = compiled_module(inv_depth.device)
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
        lib = compiled_module(masks.device)
        ctx.save_for_backward(masks)
        ctx.eps = eps
        return lib.entropy_forward(masks, eps)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (masks,) = ctx.saved_tensors
        return compiled_module(masks.device).entropy_backward(grad, masks, ctx.eps), None


class _SigmoidEntropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, eps):
        masks, ent = compiled_module(logits.device).sigmoid_entropy(logits, eps)
        ctx.save_for_backward(masks)
        ctx.eps = eps
        return masks, ent

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_masks, grad_ent):
        (masks,) = ctx.saved_tensors
        total = torch.zeros_like(masks) if grad_masks is None else grad_masks.to(masks.dtype)
        if grad_ent is not None:
            total = total + compiled_module(masks.device).entropy_backward(grad_ent, masks, ctx.eps)
        return total * masks * (1 - masks), None


def _check_masks(op: str, masks) -> None:
    _check_tensor(op, "masks", masks)
    if masks.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{op}: masks must be float32, float64, float16 or bfloat16, got {masks.dtype}")


def entropy(masks: torch.Tensor, eps: float = ENTROPY_EPS) -> torch.Tensor:
    """Compiled :func:`ibmvs.ops._torch_impl.entropy` (differentiable): ``[...] -> [...]``.

    Computed in float32 (float64 for float64) and returned in the dtype of ``masks``, as the
    reference: the clamp bound ``1 - eps`` is applied in float32, so half-precision masks equal
    to 1 give a finite entropy.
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
