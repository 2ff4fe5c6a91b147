"""IB-MVS: FPN + three-level D-Net/W-Net, and the iterative depth inference of Sec. 3.2."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn
from torch.profiler import record_function

from ibmvs import ops
from ibmvs.geometry import inverse_depth_range
from ibmvs.model.config import ModelConfig
from ibmvs.model.cuda_graph import InferGraphs, graphs_supported
from ibmvs.model.dnet import DNet, downscale_pyramid
from ibmvs.model.fpn import FeaturePyramid
from ibmvs.model.layers import EpipolarCameras, select_sources
from ibmvs.model.wnet import WNet

NUM_LEVELS = 3  # quarter, half, full resolution (l = 0, 1, 2)


@dataclass
class Features:
    """FPN features of ``N`` images: ``levels[l]`` is ``[N, F_l, H / 2^(2-l), W / 2^(2-l)]``."""

    levels: list[torch.Tensor]

    @staticmethod
    def cat(items: list["Features"]) -> "Features":
        return Features([torch.cat([f.levels[l] for f in items], 0) for l in range(NUM_LEVELS)])

    def to(self, *args, **kwargs) -> "Features":
        return Features([x.to(*args, **kwargs) for x in self.levels])


@dataclass
class ViewCameras:
    """Cameras of ``B`` reference views with ``S`` sources each, at the full (padded) image grid.

    ``K_ref [B, 3, 3]``, ``K_src [B, S, 3, 3]``, and the source-from-reference poses
    ``R [B, S, 3, 3]``, ``t [B, S, 3]`` (see :func:`ibmvs.geometry.relative_pose`).
    """

    K_ref: torch.Tensor
    K_src: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor

    def to(self, *args, **kwargs) -> "ViewCameras":
        return ViewCameras(*(x.to(*args, **kwargs) for x in (self.K_ref, self.K_src, self.R, self.t)))

    def check(self, B: int, S: int) -> None:
        for name, x, shape in (("K_ref", self.K_ref, (B, 3, 3)), ("K_src", self.K_src, (B, S, 3, 3)),
                               ("R", self.R, (B, S, 3, 3)), ("t", self.t, (B, S, 3))):
            if tuple(x.shape) != shape:
                raise ValueError(f"ViewCameras.{name} has shape {tuple(x.shape)}, expected {shape}")


@dataclass
class Context:
    """Everything that depends only on the reference and the sources, computed once per view."""

    B: int
    S: int
    size: tuple[int, int]  # (H, W) of the full-resolution grid
    chunk: int  # sources per D-Net/W-Net batch (S, or IBMVS.source_chunk when no gradient is needed)
    ref_terms: list[list[torch.Tensor]]  # per level: Conv1, Conv3, Conv6 repeated per source of a chunk [B*chunk, ...]
    src_pyramids: list[list[torch.Tensor]]  # per level: source features at the 3 internal grids [B*S, ...]
    cams: list[EpipolarCameras]  # per downscale exponent e = 0..4 (grid of size / 2^e), [B*S, ...]


def _memory_format_of(x: torch.Tensor) -> torch.memory_format:
    """``channels_last`` for an NHWC-strided 4-D tensor (that is not also NCHW-contiguous), else contiguous."""
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def repeat_per_source(x: torch.Tensor, n: int) -> torch.Tensor:
    """``[B, ...] -> [B*n, ...]``, each reference repeated for its ``n`` sources."""
    if n == 1:
        return x
    # = x.repeat_interleave(n, 0) (a contiguous copy), by expand: no device-to-host size check (CUDA-graph safe)
    return x.unsqueeze(1).expand(x.shape[0], n, *x.shape[1:]).flatten(0, 1).contiguous()


@dataclass
class LevelOutput:
    """One level's output for all sources: masks ``B_s`` and W-Net outputs ``w_s``, ``[B, S, h, w]``
    (``weights_logit`` is None when :meth:`IBMVS.decide` skipped the W-Nets)."""

    masks: torch.Tensor
    weights_logit: torch.Tensor | None


@dataclass
class Iteration:
    """What iteration ``t`` saw and produced (kept when ``return_history=True``)."""

    t: int
    inv_depth: torch.Tensor  # H^t [B, 1, H, W]
    levels: list[LevelOutput]  # B_s^t, w_s^t at quarter, half, full resolution
    per_source: torch.Tensor  # H_s^{t+1} [B, S, H, W]


@dataclass
class DepthOutput:
    depth: torch.Tensor  # d = 1 / H^T, [B, 1, H, W]
    inv_depth: torch.Tensor  # H^T, [B, 1, H, W]
    confidence: torch.Tensor  # [B, 1, H, W] in [0, 1], see decisiveness()
    history: list[Iteration] = field(default_factory=list)


def decisiveness(level: LevelOutput, fusion: str) -> torch.Tensor:
    """How sure the fused decision is: ``sum_s W_s |2 B_s - 1| / sum_s W_s`` in [0, 1], ``[B, 1, h, w]``.

    The per-pixel confidence of a depth map is its mean over the iterations ``t < T - 2``: once the
    step is below the matching precision the masks are expected to sit near 0.5, so the last two
    iterations say nothing about reliability.
    """
    certainty = (2.0 * level.masks.float() - 1.0).abs()
    if fusion == "mean":
        return certainty.mean(1, keepdim=True)
    return (torch.softmax(-level.weights_logit.float(), 1) * certainty).sum(1, keepdim=True)


class IBMVS(nn.Module):
    """The IB-MVS network. See :meth:`infer` for the algorithm.

    ``source_chunk`` (a run-time setting, not a weight): when no gradient is needed as
    :meth:`prepare` runs, the D-Nets and W-Nets see at most this many sources at once (0 = all
    ``S``). The decisions are the same; fewer sources per batch lower a view's peak memory (the
    activations scale with it) at the cost of more, smaller kernel launches. See :func:`ibmvs.model.inference.auto_source_chunk`.
    ``image_chunk`` does the same for the FPN in :meth:`encode` (images per batch, 0 = all).
    ``cuda_graphs``: replay :meth:`infer` from CUDA graphs (see there); off by default.
    """

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.source_chunk = 0
        self.image_chunk = 0
        self.cuda_graphs = False
        self._graphs = InferGraphs()
        self.cfg = (cfg or ModelConfig()).validate()
        F = self.cfg.features
        slope = self.cfg.leaky_slope
        self.fpn = FeaturePyramid(F, self.cfg.fpn_base_channels)
        self.dnets = nn.ModuleList(
            DNet(F[l], 4 * F[l - 1] if l else 0, slope, self.cfg.kernel_taps) for l in range(NUM_LEVELS)
        )
        self.wnets = nn.ModuleList(WNet(F[l], F[l - 1] if l else None, slope) for l in range(NUM_LEVELS))

    # ------------------------------------------------------------------ features and context
    def encode(self, images: torch.Tensor) -> Features:
        """FPN features of ``images [N, 3, H, W]`` (RGB in [0, 1], H and W multiples of 16).

        Without gradients the images go through the FPN :attr:`image_chunk` at a time (the
        features are per image, so the result is the same), into preallocated outputs.
        """
        N, H, W = images.shape[0], *images.shape[-2:]
        if images.dim() != 4 or images.shape[1] != 3 or H % self.cfg.stride or W % self.cfg.stride:
            raise ValueError(f"images must be [N, 3, H, W] with H, W multiples of {self.cfg.stride}, got {tuple(images.shape)}")
        step = N if self.image_chunk <= 0 or torch.is_grad_enabled() else self.image_chunk
        with record_function("ibmvs.fpn"):
            if step >= N:
                return Features(self.fpn(images))
            levels = None
            for i in range(0, N, step):
                part = self.fpn(images[i:i + step])
                if levels is None:
                    levels = [torch.empty((N, *x.shape[1:]), dtype=x.dtype, device=x.device,
                                          memory_format=_memory_format_of(x)) for x in part]
                for out, x in zip(levels, part):
                    out[i:i + step].copy_(x)
                del part
            return Features(levels)

    def prepare(self, ref: Features, src: Features, cams: ViewCameras) -> Context:
        """Reference-only convolutions, source pyramids and per-grid cameras (once per view).

        ``ref`` holds ``B`` images, ``src`` holds ``B * S`` images ordered reference-major.
        """
        B = ref.levels[0].shape[0]
        S = src.levels[0].shape[0] // B
        if S < 1 or src.levels[0].shape[0] != B * S:
            raise ValueError(f"src must hold B*S images (B={B}), got {src.levels[0].shape[0]}")
        cams.check(B, S)
        H, W = ref.levels[-1].shape[-2:]
        K_ref = repeat_per_source(cams.K_ref.float(), S)
        K_src, R, t = (x.float().flatten(0, 1) for x in (cams.K_src, cams.R, cams.t))
        with torch.autocast(K_ref.device.type, enabled=False):  # cameras stay float32 under autocast
            grid_cams = [EpipolarCameras.at_scale(K_ref, K_src, R, t, 0.5**e) for e in range(NUM_LEVELS + 2)]
        chunk = S if self.source_chunk <= 0 or torch.is_grad_enabled() else min(self.source_chunk, S)
        ref_terms, src_pyramids = [], []
        for l, dnet in enumerate(self.dnets):
            terms = dnet.reference_terms(downscale_pyramid(ref.levels[l]))
            ref_terms.append([repeat_per_source(x, chunk) for x in terms])
            src_pyramids.append([ops.sampling_layout(x) for x in downscale_pyramid(src.levels[l])])
        return Context(B, S, (H, W), chunk, ref_terms, src_pyramids, grid_cams)

    # ------------------------------------------------------------------ one decision
    def decide(self, ctx: Context, inv_depth: torch.Tensor, weights: bool = True) -> list[LevelOutput]:
        """D-Net and W-Net at the three levels for hypothesis ``inv_depth [B, 1, H, W]``.

        Returns per level ``l`` (quarter, half, full) the masks ``B_s`` and W-Net outputs
        ``w_s``, each ``[B, S, H / 2^(2-l), W / 2^(2-l)]``. The sources are independent here; they
        run in batches of ``ctx.chunk`` (set by :meth:`prepare` from :attr:`source_chunk`).
        ``weights=False`` skips the W-Nets (``weights_logit`` is None; the masks are the same):
        training stages 1 and 2, whose losses do not see them (a stage-2 step at 320x256 on the
        2-core CPU: 7.75 s instead of 8.27, best of three; not yet timed on a GPU).
        """
        S, chunk = ctx.S, ctx.chunk
        h = downscale_pyramid(inv_depth.detach().float(), NUM_LEVELS + 2)
        parts = [self._decide_sources(ctx, h, s0, min(s0 + chunk, S), weights) for s0 in range(0, S, chunk)]
        if len(parts) == 1:
            return parts[0]
        return [LevelOutput(torch.cat([p[l].masks for p in parts], 1),
                            torch.cat([p[l].weights_logit for p in parts], 1) if weights else None)
                for l in range(NUM_LEVELS)]

    def _decide_sources(self, ctx: Context, hyp: list[torch.Tensor], s0: int, s1: int,
                        weights: bool = True) -> list[LevelOutput]:
        """:meth:`decide` for the sources ``s0 <= s < s1`` only; ``hyp``: the hypothesis pyramid ``[B, 1, ...]``."""
        B, S, n = ctx.B, ctx.S, s1 - s0
        h = [repeat_per_source(x, n) for x in hyp]
        cams = [c.select(B, S, s0, s1) for c in ctx.cams]
        out, fo_d, fo_w = [], None, None
        for l in range(NUM_LEVELS):
            e = NUM_LEVELS - 1 - l  # downscale exponent of this level's full grid
            ref_terms = [select_sources(x, B, ctx.chunk, 0, n) for x in ctx.ref_terms[l]]  # a shorter last chunk
            src = [select_sources(x, B, S, s0, s1) for x in ctx.src_pyramids[l]]
            with record_function(f"ibmvs.dnet{l}"):
                mask, fo_d = self.dnets[l](ref_terms, src, h[e:e + 3], cams[e:e + 3], fo_d)
            hl, wl = mask.shape[-2:]
            w = None
            if weights:
                with record_function(f"ibmvs.wnet{l}"):
                    w, fo_w = self.wnets[l](ops.entropy(mask, self.cfg.entropy_eps).to(mask.dtype), fo_w)
                w = w.view(B, n, hl, wl)
            out.append(LevelOutput(mask.view(B, n, hl, wl), w))
        return out

    # ------------------------------------------------------------------ the algorithm
    def infer(self, ref: Features, src: Features, cams: ViewCameras, depth_min: torch.Tensor,
              depth_max: torch.Tensor, iterations: int | None = None, return_history: bool = False,
              start: int = 0, stop: int | None = None, init: torch.Tensor | None = None) -> DepthOutput:
        """Iterative depth inference (Sec. 3.2, :meth:`iterate`). ``depth_min, depth_max``: ``[B]``.

        ``start``, ``stop``, ``init``: only the iterations ``start <= t < stop`` of the ``T``
        (default all) from the hypothesis ``init [B, 1, H, W]`` (default ``H^0``); see :meth:`iterate`.

        With :attr:`cuda_graphs` set, no gradient and no history asked, a CUDA view runs as a
        replay of a captured graph from the second view of its size on (:mod:`ibmvs.model.cuda_graph`).
        """
        T = iterations or self.cfg.iterations
        stop = T if stop is None else stop
        if not (self.cuda_graphs and not return_history and not torch.is_grad_enabled()
                and graphs_supported(depth_min)):
            return self.iterate(ref, src, cams, depth_min, depth_max, T, return_history, start, stop, init)
        inputs = [*ref.levels, *src.levels, cams.K_ref, cams.K_src, cams.R, cams.t, depth_min, depth_max]
        if init is not None:
            inputs.append(init)

        def run(*x):
            n = NUM_LEVELS
            out = self.iterate(Features(list(x[:n])), Features(list(x[n:2 * n])), ViewCameras(*x[2 * n:2 * n + 4]),
                               x[2 * n + 4], x[2 * n + 5], T, start=start, stop=stop,
                               init=x[2 * n + 6] if init is not None else None)
            return out.depth, out.inv_depth, out.confidence

        settings = (T, start, stop, init is None, self.source_chunk, ops.resolved_backend(), ops.kernel_switches(),
                    self.training)
        return DepthOutput(*self._graphs.run(run, inputs, settings, slot=(start, stop)))  # a graph per span

    def iterate(self, ref: Features, src: Features, cams: ViewCameras, depth_min: torch.Tensor,
                depth_max: torch.Tensor, T: int, return_history: bool = False, start: int = 0,
                stop: int | None = None, init: torch.Tensor | None = None) -> DepthOutput:
        """The ``T`` iterations of Sec. 3.2, eagerly (see :meth:`infer`).

        ``start``, ``stop``, ``init``: run only the iterations ``start <= t < stop`` (steps
        ``R / 2^(t+1)``) from ``init [B, 1, H, W]`` (the hypothesis after ``start`` iterations)
        instead of ``H^0``; the confidence is then these iterations' share of the ``T``-iteration
        confidence, so that those of consecutive spans add up. The defaults are the paper's algorithm.
        """
        ctx = self.prepare(ref, src, cams)
        D_min, D_max, R = inverse_depth_range(depth_min.float(), depth_max.float())  # R < 0
        if init is None:
            H = ((D_max + D_min) / 2).view(-1, 1, 1, 1).expand(ctx.B, 1, *ctx.size).contiguous()  # H^0
        else:
            H = init.float().contiguous()
        history, confidence = [], torch.zeros_like(H)
        for t in range(start, T if stop is None else stop):
            levels = self.decide(ctx, H)  # B_s^t, w_s^t at all levels
            full = levels[-1]  # the full-resolution level drives the update
            if t < max(T - 2, 1):
                confidence += decisiveness(full, self.cfg.fusion) / max(T - 2, 1)
            step = R / 2 ** (t + 1)  # ΔR^t = R / 2^(t+1)
            # Eq. 2: H_s^{t+1} = H^t - ΔR^t (2 B_s^t - 1);  Eq. 3: H^{t+1} = Σ_s W_s H_s / Σ_s W_s
            with record_function("ibmvs.update"):
                H_next, H_s = ops.hypothesis_update(H, full.masks, full.weights_logit, step, self.cfg.fusion,
                                                    per_source=return_history)
            if return_history:
                history.append(Iteration(t, H, levels, H_s))
            H = H_next.detach()  # no back-propagation across iterations
        return DepthOutput(depth=1.0 / H, inv_depth=H, confidence=confidence, history=history)

    def forward(self, ref_images, src_images, cams: ViewCameras, depth_min, depth_max, iterations=None,
                return_history=False) -> DepthOutput:
        """Depth of ``ref_images [B, 3, H, W]`` from ``src_images [B, S, 3, H, W]``."""
        B, S = src_images.shape[:2]
        feats = self.encode(torch.cat([ref_images, src_images.flatten(0, 1)], 0))
        ref = Features([x[:B] for x in feats.levels])
        src = Features([x[B:] for x in feats.levels])
        return self.infer(ref, src, cams, depth_min, depth_max, iterations, return_history)
