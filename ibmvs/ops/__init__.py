"""The IB-MVS hot-path ops, dispatched to the compiled extension or the pure-PyTorch reference.

Backends: ``'torch'`` (``ibmvs.ops._torch_impl``, always available), ``'ext'`` (the C++/CUDA
extension in ``csrc/``, an error if it cannot be loaded) and ``'auto'`` (the extension when it can
be loaded, otherwise the reference, with a one-line notice). Choose with :func:`set_backend`, the
``IBMVS_BACKEND`` environment variable, or the ``backend=`` argument of each op.
"""
from __future__ import annotations

import os

from ibmvs.ops import _torch_impl

BACKENDS = ("auto", "torch", "ext")
_backend = os.environ.get("IBMVS_BACKEND", "auto")


def set_backend(name: str) -> None:
    """Select the default backend: ``'auto'``, ``'torch'`` or ``'ext'``."""
    global _backend
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")
    _backend = name


def get_backend() -> str:
    return _backend


def _impl(backend: str | None):
    """Module implementing the ops for ``backend`` (``None`` = the default)."""
    name = backend or _backend
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")
    if name == "torch":
        return _torch_impl
    try:
        from ibmvs.ops import _ext
    except ImportError:  # the extension wrapper module itself is not part of this build
        _ext = None
    if _ext is not None and _ext.available(required=(name == "ext")):
        return _ext
    return _torch_impl


def resolved_backend(backend: str | None = None) -> str:
    """``'ext'`` or ``'torch'``: what an op called with ``backend`` would run."""
    return "torch" if _impl(backend) is _torch_impl else "ext"


def kernel_switches() -> tuple[str, str]:
    """The environment switches the compiled kernels read per call (``IBMVS_NHWC_KERNEL``,
    ``IBMVS_VEC_UPDATE``, see :mod:`ibmvs.ops._ext`): part of what a captured CUDA graph depends on."""
    return tuple(os.environ.get(name, "") for name in ("IBMVS_NHWC_KERNEL", "IBMVS_VEC_UPDATE"))


def epipolar_deform_conv(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias=None, backend=None):
    """See :func:`ibmvs.ops._torch_impl.epipolar_deform_conv`."""
    return _impl(backend).epipolar_deform_conv(src_feat, inv_depth, K_ref_inv, K_src, R, t, weight, bias)


def sampling_layout(src_feat, backend=None):
    """``src_feat [N, C, H, W]`` in the memory layout :func:`epipolar_deform_conv` reads without a
    copy. The source features stay the same over a view's iterations: convert them once."""
    return _impl(backend).sampling_layout(src_feat)


def hypothesis_update(inv_depth, masks, weights_logit, step, fusion="wnet", per_source=True, backend=None):
    """See :func:`ibmvs.ops._torch_impl.hypothesis_update`."""
    return _impl(backend).hypothesis_update(inv_depth, masks, weights_logit, step, fusion, per_source)


def entropy(masks, eps=_torch_impl.ENTROPY_EPS, backend=None):
    """See :func:`ibmvs.ops._torch_impl.entropy`."""
    return _impl(backend).entropy(masks, eps)


fuse_masks = _torch_impl.fuse_masks
