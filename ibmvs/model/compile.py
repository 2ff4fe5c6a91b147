"""``torch.compile`` of the networks for inference (``--compile``): fewer, fused kernels.

Most of a view's kernels outside the convolutions are memory-bound element-wise work: the bias
added after each cuDNN convolution, the leaky ReLU, the concatenations of the D-Net and the
instance norms of the FPN. TorchInductor fuses such chains into one kernel each and leaves the
convolutions to cuDNN. The FPN, the three D-Nets and the three W-Nets are compiled in place
(``nn.Module.compile``: the weights and the state dict are unchanged); the epipolar deformable
convolution stays an eager op (:class:`ibmvs.model.layers.EpipolarDeformConv` is excluded from
tracing), so each D-Net becomes a few compiled pieces around its three sampling calls.

Shapes are static (``dynamic=False``): a new image size compiles again (tens of seconds), so the
lever pays off over many views of one size, as in a reconstruction or a benchmark.
"""
from __future__ import annotations

import torch

from ibmvs.model.network import IBMVS


def compile_unavailable_reason(device: torch.device) -> str | None:
    """None when ``torch.compile`` can generate kernels for ``device``, else why not (one line)."""
    if not hasattr(torch, "compile"):
        return "this PyTorch has no torch.compile"
    if torch.device(device).type == "cuda":
        try:
            from torch.utils._triton import has_triton
        except ImportError:
            return "this PyTorch cannot tell whether Triton is installed"
        if not has_triton():
            return "torch.compile on CUDA needs Triton, which is not installed"
    return None


def compile_networks(model: IBMVS, mode: str | None = None) -> str | None:
    """Compile ``model``'s FPN, D-Nets and W-Nets in place for inference, on the device of its weights.

    Returns None when done, or (compiling nothing) :func:`compile_unavailable_reason`'s one line.
    ``mode``: ``torch.compile``'s mode (None = its default). Compilation errors at the first call
    fall back to eager execution of the failing piece, with PyTorch's warning (``suppress_errors``).
    """
    reason = compile_unavailable_reason(next(model.parameters()).device)
    if reason:
        return reason
    import torch._dynamo

    torch._dynamo.config.suppress_errors = True
    # three D-Nets and three W-Nets, each possibly at a few sizes per run
    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 32)
    for module in (model.fpn, *model.dnets, *model.wnets):
        module.compile(dynamic=False, mode=mode)
    return None


__all__ = ["compile_networks", "compile_unavailable_reason"]
