"""The floor of a view: its FLOPs and minimum traffic, and the matmul and copy rates of the card.

Used by ``benchmarks/bench_depth.py`` to say how far each configuration is from the card's limits.
"""
from __future__ import annotations

import contextlib

import torch

from ibmvs import ops
from ibmvs.bench.timing import ViewTimer, release_memory
from ibmvs.model import IBMVS, ViewCameras
from ibmvs.model.layers import EpipolarDeformConv


def _stage_of(name: str) -> str:
    """``dnets.1.conv2`` -> ``dnet1``; ``fpn.stage0.0`` -> ``fpn``."""
    parts = name.split(".")
    if parts[0] == "fpn":
        return "fpn"
    if parts[0] in ("dnets", "wnets") and len(parts) > 1:
        return parts[0][:-1] + parts[1]
    return "other"


class _TrafficHooks:
    """Forward hooks that add up the per-layer minimum traffic (elements) and the deformable FLOPs."""

    def __init__(self, leaves: dict[str, torch.nn.Module]):
        self.elements: dict[str, int] = {}
        self.weight_elements = 0
        self.deform_analytic = 0.0
        conv_types = (torch.nn.Conv2d, torch.nn.ConvTranspose2d, EpipolarDeformConv)
        self._handles = [m.register_forward_hook(self._hook(n)) for n, m in leaves.items()
                         if isinstance(m, conv_types)]

    def _add(self, key: str, n: int) -> None:
        self.elements[key] = self.elements.get(key, 0) + n

    def _hook(self, name: str):
        def fn(module, inputs, output):
            self.weight_elements += sum(p.numel() for p in module.parameters(recurse=False))
            n = output.numel() + inputs[0].numel()
            deform = isinstance(module, EpipolarDeformConv)
            if deform:
                n += inputs[1].numel()
                self.deform_analytic += 2.0 * module.weight.numel() * output.numel() / output.shape[1]
            self._add(_stage_of(name), n)
            if deform:
                self._add("sampling", n)
        return fn

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def _proxy_inputs(W: int, H: int, sources: int, device: torch.device):
    """Random images and a sideways-moving camera rig at ``W x H``: ``(ref, src, cams)``."""
    g = torch.Generator().manual_seed(0)
    ref = torch.rand(1, 3, H, W, generator=g).to(device)
    src = torch.rand(1, sources, 3, H, W, generator=g).to(device)
    K = torch.tensor([[0.8 * W, 0.0, W / 2], [0.0, 0.8 * W, H / 2], [0.0, 0.0, 1.0]])
    R = torch.eye(3).expand(1, sources, 3, 3).contiguous()
    t = torch.stack([torch.tensor([0.1 * (s + 1), 0.02, 0.0]) for s in range(sources)])[None]
    cams = ViewCameras(K[None].to(device), K.expand(1, sources, 3, 3).contiguous().to(device), R.to(device), t.to(device))
    return ref, src, cams


@torch.inference_mode()
def count_view_work(model: IBMVS, sources: int = 4, iters: int = 9, proxy: tuple[int, int] = (128, 96),
                    device: torch.device | str = "cpu") -> dict:
    """FLOPs and a per-layer traffic model of one view, per pixel (run once at a proxy size).

    The network runs (pure-PyTorch ops, float32) on random images of ``proxy = (W, H)`` (a
    multiple of 16): every layer works on a grid ``W H / 4^k``, so its cost is exactly
    proportional to the pixel count, and the per-pixel figures hold at any multiple-of-16 size.

    * FLOPs: :class:`torch.utils.flop_counter.FlopCounterMode` (2 per multiply-add of convolutions
      and matrix products). The deformable convolutions' contraction (``einsum`` -> ``bmm`` in the
      pure-PyTorch path) is counted there; their analytic ``2 C Cout 25`` per output pixel is
      reported beside it as a check. Bilinear sampling, normalisation, activations and the
      update are not counted (no multiply-add work of note).
    * Traffic model ("per-layer minimum"): every convolution reads its input once and writes its
      output once, plus its weights; a deformable convolution reads its source features, the
      hypothesis and writes its output; the update reads ``H``, the ``S`` masks and weights and
      writes ``H``. Activations, normalisation, concatenation, entropy, pooling and the sampling
      grid are assumed fused into these reads and writes. Counted in elements; multiply by the
      element size of the compute dtype. Activations scale with the pixels; the weights read by
      every layer call do not and are counted per view (``weight_elements_per_view``).

    Args:
        model: the network (its weights do not matter).
        sources, iters: ``S`` and ``T``.
        proxy: ``(W, H)`` of the counting run.
        device: where to run it.
    Returns:
        ``{"flops_per_pixel", "flops_per_pixel_by_stage", "deform_flops_per_pixel_counted",
        "deform_flops_per_pixel_analytic", "deform_seen_by_counter", "elements_per_pixel",
        "elements_per_pixel_by_stage", "weight_elements_per_view", "proxy", "sources", "iters"}``
    """
    from torch.utils.flop_counter import FlopCounterMode

    W, H = proxy
    if W % 16 or H % 16:
        raise ValueError(f"proxy size must be a multiple of 16, got {W}x{H}")
    device = torch.device(device)
    px = W * H
    leaves = {name: m for name, m in model.named_modules() if name and not any(True for _ in m.children())}
    ref, src, cams = _proxy_inputs(W, H, sources, device)
    traffic = _TrafficHooks(leaves)
    old_backend = ops.get_backend()
    ops.set_backend("torch")
    counter = FlopCounterMode(display=False)
    try:
        with counter:
            model(ref, src, cams, torch.tensor([1.0], device=device), torch.tensor([10.0], device=device), iters)
    finally:
        ops.set_backend(old_backend)
        traffic.remove()

    counts = counter.get_flop_counts()
    root = type(model).__name__
    total = float(counter.get_total_flops())
    by_stage, deform_counted = {}, 0.0
    for name, m in leaves.items():
        flops = float(sum(counts.get(f"{root}.{name}", {}).values()))
        if flops:
            by_stage[_stage_of(name)] = by_stage.get(_stage_of(name), 0.0) + flops
        if isinstance(m, EpipolarDeformConv):
            deform_counted += flops
    by_stage["sampling"] = deform_counted
    by_stage["other"] = by_stage.get("other", 0.0) + total - sum(v for k, v in by_stage.items() if k not in ("sampling", "other"))
    deform_analytic = traffic.deform_analytic
    seen = deform_analytic > 0 and abs(deform_counted - deform_analytic) <= 0.01 * deform_analytic
    if not seen:  # the counter missed (part of) the deformable contraction: add the analytic figure
        total += deform_analytic - deform_counted
    elements = dict(traffic.elements, update=iters * (2 + 2 * sources) * px)
    return {
        "proxy": [W, H], "sources": sources, "iters": iters,
        "flops_per_pixel": total / px,
        "flops_per_pixel_by_stage": {k: v / px for k, v in by_stage.items()},
        "deform_flops_per_pixel_counted": deform_counted / px,
        "deform_flops_per_pixel_analytic": deform_analytic / px,
        "deform_seen_by_counter": bool(seen),
        "elements_per_pixel": sum(v for k, v in elements.items() if k != "sampling") / px,
        "elements_per_pixel_by_stage": {k: v / px for k, v in elements.items()},
        "weight_elements_per_view": traffic.weight_elements,
    }


def _matmul_rate(device: torch.device, dtype: torch.dtype, tf32: bool, n: int, repeats: int) -> float:
    """FLOP/s of ``n x n`` by ``n x n`` matmuls (``tf32`` sets ``torch.backends.cuda.matmul.allow_tf32``)."""
    old = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        a = torch.randn(n, n, device=device, dtype=dtype)
        b = torch.randn(n, n, device=device, dtype=dtype)
        c = a @ b  # warm-up (library initialisation, kernel choice)
        with ViewTimer(device) as tm:
            for _ in range(repeats):
                torch.matmul(a, b, out=c)
        return 2.0 * n**3 * repeats / (tm.ms / 1e3)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = old


def _copy_rate(device: torch.device, nbytes: int, repeats: int) -> float:
    """Bytes/s of device-to-device copies, counting read + write (``2 * nbytes`` per copy)."""
    src = torch.ones(nbytes, dtype=torch.uint8, device=device)
    dst = torch.empty_like(src)
    dst.copy_(src)  # warm-up
    with ViewTimer(device) as tm:
        for _ in range(repeats):
            dst.copy_(src)
    return 2.0 * nbytes * repeats / (tm.ms / 1e3)


def measure_device_rates(device: torch.device | str, n: int = 8192, copy_bytes: int = 1 << 30, repeats: int = 10) -> dict:
    """Matmul rates (FLOP/s) in bfloat16, strict float32 and TF32, and the device-to-device copy rate.

    The copy rate counts the bytes read plus the bytes written (``2 * copy_bytes`` per copy),
    i.e. it is comparable with a traffic model that counts reads and writes.
    """
    device = torch.device(device)
    ctx = torch.cuda.device(device) if device.type == "cuda" else contextlib.nullcontext()
    with ctx:
        out = {
            "matmul_n": n, "copy_bytes": copy_bytes,
            "matmul_bf16_flops": _matmul_rate(device, torch.bfloat16, False, n, repeats),
            "matmul_fp32_flops": _matmul_rate(device, torch.float32, False, n, repeats),
            "matmul_tf32_flops": _matmul_rate(device, torch.float32, True, n, repeats),
            "copy_bytes_per_s": _copy_rate(device, copy_bytes, repeats),
        }
    release_memory(device)
    return out


def view_floor(work: dict, resolution: tuple[int, int], dtype: str, rates: dict, tf32: bool | None = None) -> dict:
    """Lower bounds on the time of one view at ``resolution`` from :func:`count_view_work`.

    ``compute_s = FLOPs / matmul rate`` (bfloat16; float32 uses the TF32 rate when cuDNN may use
    TF32, ``torch.backends.cudnn.allow_tf32``, else the strict float32 rate) and
    ``memory_s = bytes / copy rate``; the floor is the larger of the two.
    """
    W, H = resolution
    px = W * H
    if tf32 is None:
        tf32 = torch.backends.cudnn.allow_tf32
    rate_key = "matmul_bf16_flops" if dtype == "bfloat16" else ("matmul_tf32_flops" if tf32 else "matmul_fp32_flops")
    flops = work["flops_per_pixel"] * px
    nbytes = (work["elements_per_pixel"] * px + work["weight_elements_per_view"]) * (2 if dtype == "bfloat16" else 4)
    compute_s = flops / rates[rate_key]
    memory_s = nbytes / rates["copy_bytes_per_s"]
    return {"flops": flops, "bytes": nbytes, "rate": rate_key, "compute_s": compute_s, "memory_s": memory_s,
            "floor_s": max(compute_s, memory_s)}
