"""The benchmark's synthetic scene (rendered once, kept on the CPU) and the network it runs."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from ibmvs.bench.config import BenchConfig
from ibmvs.bench.timing import sync
from ibmvs.device import resolve_device
from ibmvs.geometry import camera_center, transform
from ibmvs.model import DEFAULT_WEIGHTS, IBMVS, load_model

RANDOM_WEIGHTS_WARNING = (
    "WARNING: the shipped weights {path} do not exist yet; benchmarking a RANDOMLY INITIALISED "
    "network. Times and memory are representative, the accuracy numbers are meaningless."
)


@dataclass
class BenchScene:
    """The rendered scene on the CPU, with per-view sources and depth ranges."""

    kind: str
    seed: int
    images: torch.Tensor  # [V, 3, H, W] float32 in [0, 1]
    depths: torch.Tensor  # [V, H, W] float32 GT z-depth, 0 = invalid
    K: torch.Tensor  # [V, 3, 3] float32
    R: torch.Tensor  # [V, 3, 3] float32 cam_from_world
    t: torch.Tensor  # [V, 3] float32
    sources: list[list[int]]  # [V][S] source views, best first
    depth_ranges: np.ndarray  # [V, 2] float64 (d_min, d_max)
    render_s: float  # seconds spent rendering

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)``."""
        return int(self.images.shape[-1]), int(self.images.shape[-2])


def plan_synthetic_views(synth, num_src: int) -> tuple[list[list[int]], np.ndarray]:
    """Sources and depth ranges of a :class:`~ibmvs.data.synthetic.SynthScene` as reconstruct does.

    Uses the scene's sparse points (noise-free 3D, tracks as a matcher would give them) with
    :func:`ibmvs.view_selection.view_scores`, :func:`~ibmvs.view_selection.select_source_views`
    and :func:`~ibmvs.view_selection.depth_ranges`. Exactly ``num_src`` sources per view: views
    with fewer positive scores get the next views by score (then index). A view without a range
    falls back to the scene's GT range.

    Returns:
        ``(sources [V][num_src], ranges [V, 2] float64)``
    """
    from ibmvs.view_selection import ViewSelectionConfig, depth_ranges, select_source_views, view_scores

    V = int(synth.images.shape[0])
    cfg = ViewSelectionConfig(num_src=num_src)
    xyz = synth.sparse.xyz.detach().double().cpu()
    tp = synth.sparse.track_point.cpu().numpy()
    tv = synth.sparse.track_view.cpu().numpy()
    R = synth.R.detach().double().cpu()
    t = synth.t.detach().double().cpu()
    centers = camera_center(R, t).numpy()
    obs = [np.unique(tp[tv == v]) for v in range(V)]
    scores = view_scores(centers, xyz.numpy(), obs, cfg)
    sources = select_source_views(scores, num_src)
    for i, src in enumerate(sources):
        order = np.lexsort((np.arange(V), -np.nan_to_num(scores[i])))
        for j in order:
            if len(src) >= num_src:
                break
            if j != i and j not in src:
                src.append(int(j))
    depths = [transform(xyz[o][None], R[v][None], t[v][None])[0, :, 2].numpy() for v, o in enumerate(obs)]
    ranges = depth_ranges(depths, sources, cfg, strict=False).ranges.copy()
    gt_ranges = synth.depth_ranges.detach().double().cpu().numpy()
    bad = ~np.isfinite(ranges).all(1)
    ranges[bad] = gt_ranges[bad]
    return sources, ranges


def prepare_scene(cfg: BenchConfig, device: torch.device | None = None, log: Callable[[str], None] | None = None) -> BenchScene:
    """Render the benchmark scene of ``cfg`` on ``device`` and keep it on the CPU."""
    from ibmvs.data.synthetic import SynthConfig, generate_scene

    cfg.validate()
    device = device or resolve_device(cfg.device)
    W, H = cfg.resolution
    if log:
        log(f"rendering a {cfg.scene_kind} scene: {cfg.views} views of {W}x{H} on {device}")
    t0 = time.perf_counter()
    synth = generate_scene(SynthConfig(kind=cfg.scene_kind, num_views=cfg.views, width=W, height=H, seed=cfg.seed), device)
    sync(device)
    render_s = time.perf_counter() - t0
    sources, ranges = plan_synthetic_views(synth, cfg.sources)
    cpu = lambda x: x.detach().float().cpu().contiguous()  # noqa: E731
    scene = BenchScene(cfg.scene_kind, cfg.seed, cpu(synth.images), cpu(synth.depths), cpu(synth.K), cpu(synth.R),
                       cpu(synth.t), sources, ranges, render_s)
    del synth
    return scene


def load_bench_model(weights: str | None, device: torch.device, seed: int = 0) -> tuple[IBMVS, dict, list[str]]:
    """The network to benchmark: ``(model, info, warnings)``.

    ``weights=None`` loads the shipped default weights, or, while they do not exist, a randomly
    initialised network (seeded) with a loud warning. A given path must exist.
    """
    if weights is None and not DEFAULT_WEIGHTS.is_file():
        with torch.random.fork_rng(devices=[]):  # seeded, without touching the caller's RNG
            torch.manual_seed(seed)
            model = IBMVS()
        model = model.to(device).eval()
        msg = RANDOM_WEIGHTS_WARNING.format(path=DEFAULT_WEIGHTS)
        return model, {"path": None, "random_init": True}, [msg]
    model = load_model(weights, device)
    return model, {"path": str(weights if weights is not None else DEFAULT_WEIGHTS), "random_init": False}, []
