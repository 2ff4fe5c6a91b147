"""Running the benchmark: warm-up, timed and profiled views, the timed fusion, the report."""
from __future__ import annotations

import contextlib
import dataclasses
import resource
import statistics
import sys
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ibmvs import __version__, ops
from ibmvs.bench.config import BenchConfig
from ibmvs.bench.profiling import VIEW_RANGE, stage_breakdown, top_operators
from ibmvs.bench.scene import BenchScene, load_bench_model, prepare_scene
from ibmvs.bench.timing import ViewTimer, device_info, sync
from ibmvs.device import resolve_device
from ibmvs.errors import InputError
from ibmvs.eval.depth import pooled_depth_metrics
from ibmvs.fusion import FusionConfig, fuse_point_cloud
from ibmvs.geometry import relative_pose
from ibmvs.model import (IBMVS, ViewCameras, auto_image_chunk, auto_source_chunk, autocast, default_dtype, estimate_depth,
                         use_channels_last, use_compile)
from ibmvs.model.compile import compile_networks
from ibmvs.model.coarse_start import format_coarse_start, format_fine_end


def resolve_defaults(cfg: BenchConfig, device: torch.device) -> BenchConfig:
    """``cfg`` with ``dtype="auto"`` and ``compile=None`` resolved for ``device`` as ``reconstruct``
    resolves them (:func:`ibmvs.model.default_dtype`, :func:`ibmvs.model.use_compile`)."""
    return dataclasses.replace(cfg, dtype=default_dtype(device) if cfg.dtype == "auto" else cfg.dtype,
                               compile=use_compile(device) if cfg.compile is None else cfg.compile)


def resolve_levers(cfg: BenchConfig, device: torch.device) -> dict:
    """The memory format, source chunk and FPN image chunk the run uses (``None`` settings resolved
    as ``reconstruct`` does; ``reconstruct`` encodes each image on its own, for its feature cache)."""
    W, H = cfg.resolution
    channels_last = use_channels_last(device) if cfg.channels_last is None else cfg.channels_last
    chunk = auto_source_chunk(H, W, cfg.sources) if cfg.source_chunk is None else cfg.source_chunk
    return {"cudnn_benchmark": cfg.cudnn_benchmark, "channels_last": bool(channels_last), "source_chunk": int(chunk),
            "image_chunk": auto_image_chunk(H, W, cfg.sources + 1),
            "cuda_graphs": bool(cfg.cuda_graphs and device.type == "cuda"), "compile": bool(cfg.compile)}


@contextlib.contextmanager
def _settings(cfg: BenchConfig, model: IBMVS, device: torch.device, warnings: list[str]):
    """Backend, cudnn.benchmark, memory format, source/image chunks and CUDA graphs for the run;
    restored afterwards. ``compile`` compiles ``model`` in place (not undone); a reason it cannot
    goes to ``warnings``."""
    levers = resolve_levers(cfg, device)
    old_backend, old_bench = ops.get_backend(), torch.backends.cudnn.benchmark
    old_chunks, old_graphs = (model.source_chunk, model.image_chunk), model.cuda_graphs
    ops.set_backend(cfg.backend)
    torch.backends.cudnn.benchmark = cfg.cudnn_benchmark
    model.source_chunk, model.image_chunk = levers["source_chunk"], levers["image_chunk"]
    model.cuda_graphs = levers["cuda_graphs"]
    model._graphs.clear(counts=True)  # the report counts this run's captures and replays
    if levers["channels_last"]:
        model.to(memory_format=torch.channels_last)
    if cfg.compile and (reason := compile_networks(model)):
        warnings.append(f"--compile ignored: {reason}")
    try:
        yield
    finally:
        ops.set_backend(old_backend)
        torch.backends.cudnn.benchmark = old_bench
        model.source_chunk, model.image_chunk = old_chunks
        model.cuda_graphs = old_graphs
        model._graphs.clear()
        if levers["channels_last"]:
            model.to(memory_format=torch.contiguous_format)



def depth_accuracy(depths: list[np.ndarray], gts: list[np.ndarray]) -> dict:
    """The report's accuracy: :func:`~ibmvs.eval.depth.pooled_depth_metrics` of the timed views'
    ``[H, W]`` depth maps, pooled, with each view's ``abs_rel``, ``under`` and ``num_valid`` under
    ``per_view``."""
    pooled, per_view = pooled_depth_metrics(depths, gts)
    return {**pooled, "per_view": [{k: m[k] for k in ("abs_rel", "under", "num_valid")} for m in per_view]}


def bench_fusion_config(num_views: int) -> FusionConfig:
    """The fusion the benchmark times over ``num_views`` depth maps: the defaults, with the number of
    agreeing views required capped at the ``num_views - 1`` other views (with the default 3 and
    fewer than 4 timed views no pixel could be kept, and the time would be of an empty fusion)."""
    default = FusionConfig()
    return dataclasses.replace(default, min_consistent_views=max(1, min(default.min_consistent_views, num_views - 1)))


def _fusion_neighbours(refs: list[int], sources: list[list[int]], num_src: int) -> list[list[int]]:
    """Per timed view (index into ``refs``): the other timed views, its own sources first."""
    out = []
    for i, r in enumerate(refs):
        others = [j for j in range(len(refs)) if refs[j] != r]
        first = [j for s in sources[r] for j in others if refs[j] == s]
        first = list(dict.fromkeys(first))
        out.append((first + [j for j in others if j not in first])[:num_src])
    return out



@dataclass
class BenchRun:
    """A benchmark's report plus the timed views' depth maps (for checks)."""

    report: dict
    refs: list[int]  # the timed reference views
    depths: list[np.ndarray] = field(default_factory=list)  # [H, W] float32 per timed view
    gts: list[np.ndarray] = field(default_factory=list)  # [H, W] float32 GT per timed view


def _view_schedule(cfg: BenchConfig) -> tuple[list[int], list[int], int]:
    """``(warm-up refs, timed refs, profiled ref)``: timed views spread over the scene, distinct
    while ``repeats <= views``."""
    V = cfg.views
    timed = [int(i * V / cfg.repeats) % V if cfg.repeats <= V else i % V for i in range(cfg.repeats)]
    rest = [v for v in range(V) if v not in timed] or list(range(V))
    warm = [rest[i % len(rest)] for i in range(cfg.warmup)]
    return warm, timed, rest[cfg.warmup % len(rest)]


class _ViewRunner:
    """Runs the depth estimation of one reference view of a :class:`BenchScene` the way it is timed."""

    def __init__(self, cfg: BenchConfig, scene: BenchScene, model: IBMVS, device: torch.device):
        self.cfg, self.scene, self.model, self.device = cfg, scene, model, device
        self.memfmt = torch.channels_last if resolve_levers(cfg, device)["channels_last"] else torch.contiguous_format

    def inputs(self, r: int) -> tuple:
        """Arguments of :func:`estimate_depth` for reference ``r``, on the device."""
        sc, dev, src = self.scene, self.device, self.scene.sources[r][: self.cfg.sources]
        ref_img = sc.images[r][None].to(dev).contiguous(memory_format=self.memfmt)  # [1, 3, H, W]
        src_img = sc.images[src][None].to(dev)  # [1, S, 3, H, W] (concatenated with ref_img: its format wins)
        R, t = relative_pose(sc.R[r].double(), sc.t[r].double(), sc.R[src].double(), sc.t[src].double())
        cams = ViewCameras(sc.K[r][None].to(dev), sc.K[src][None].to(dev), R[None].float().to(dev), t[None].float().to(dev))
        d_lo, d_hi = sc.depth_ranges[r]
        return ref_img, src_img, cams, torch.tensor([d_lo], device=dev), torch.tensor([d_hi], device=dev)

    def estimate(self, args: tuple):
        with autocast(self.device, self.cfg.dtype):
            return estimate_depth(self.model, *args, iterations=self.cfg.iters, coarse_start=self.cfg.coarse_start,
                                  fine_end=self.cfg.fine_end)

    def timed(self, r: int) -> dict:
        """Time, peak memory (CUDA) and depth map ``[H, W]`` of reference ``r``."""
        args, cuda = self.inputs(r), self.device.type == "cuda"
        res = {}
        if cuda:
            sync(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            res["resident"] = torch.cuda.memory_allocated(self.device)
        with ViewTimer(self.device) as tm:
            out = self.estimate(args)
        if cuda:
            res["peak"] = torch.cuda.max_memory_allocated(self.device)
            res["reserved"] = torch.cuda.max_memory_reserved(self.device)
        res.update(ms=tm.ms, wall_ms=tm.wall_ms, depth=out.depth[0, 0].float().cpu().numpy())
        return res

    def profiled(self, r: int) -> tuple[dict, list[dict] | None]:
        """:func:`stage_breakdown` and :func:`top_operators` of reference ``r`` under :mod:`torch.profiler`."""
        from torch.profiler import ProfilerActivity, profile, record_function

        args = self.inputs(r)
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.device.type == "cuda" else [])
        sync(self.device)
        with profile(activities=acts) as prof:
            with record_function(VIEW_RANGE):
                self.estimate(args)
            sync(self.device)
        top = top_operators(prof, self.cfg.top_kernels, self.device.type == "cuda") if self.cfg.top_kernels else None
        return stage_breakdown(prof.events()), top

    def fusion(self, refs: list[int], depths: list[np.ndarray]) -> dict:
        """Time :func:`fuse_point_cloud` of the depth maps of ``refs`` (on the device)."""
        sc, dev = self.scene, self.device
        idx = torch.tensor(refs)
        d = torch.from_numpy(np.stack(depths)).to(dev)
        Ks, Rs, ts = (x[idx].to(dev) for x in (sc.K, sc.R, sc.t))
        nb = _fusion_neighbours(refs, sc.sources, self.cfg.sources)
        cfg = bench_fusion_config(len(refs))
        with ViewTimer(dev) as tm:
            cloud = fuse_point_cloud(d, Ks, Rs, ts, sc.images[idx].to(dev), nb, cfg)
        return {"ms": tm.wall_ms, "views": len(refs), "points": len(cloud), "neighbours": nb,
                "config": dataclasses.asdict(cfg)}


def run_bench_detailed(cfg: BenchConfig, scene: BenchScene | None = None, model: IBMVS | None = None,
                       log: Callable[[str], None] | None = None) -> BenchRun:
    """Run the benchmark of ``cfg`` (see the module docstring); also return the depth maps.

    Args:
        cfg: settings (validated here).
        scene: a scene from :func:`prepare_scene` for ``cfg`` (rendered here when None); its size
            must equal ``cfg.resolution`` and it needs ``cfg.sources`` sources per view.
        model: the network (loaded per ``cfg.weights`` when None); its weights stay unchanged.
        log: progress messages (default: none).
    """
    cfg.validate()
    log = log or (lambda msg: None)
    device = resolve_device(cfg.device)
    cfg = resolve_defaults(cfg, device)
    warnings: list[str] = []
    if model is None:
        model, weights_info, warnings = load_bench_model(cfg.weights, device, cfg.seed)
    else:
        model = model.to(device).eval()
        weights_info = {"path": cfg.weights, "random_init": None, "note": "model given by the caller"}
    for w in warnings:
        log(w)
    if scene is None:
        scene = prepare_scene(cfg, device, log)
    if scene.size != tuple(cfg.resolution) or min(len(s) for s in scene.sources) < cfg.sources:
        raise InputError(f"bench: the scene is {scene.size[0]}x{scene.size[1]} with "
                         f"{min(len(s) for s in scene.sources)} sources, the config asks for "
                         f"{cfg.resolution[0]}x{cfg.resolution[1]} with {cfg.sources}")
    warm, timed, prof_ref = _view_schedule(cfg)
    runner = _ViewRunner(cfg, scene, model, device)
    ctx = torch.cuda.device(device) if device.type == "cuda" else contextlib.nullcontext()
    with ctx, _settings(cfg, model, device, warnings):
        backend = ops.resolved_backend(cfg.backend)
        log(f"bench: {cfg.resolution[0]}x{cfg.resolution[1]}, S={cfg.sources}, T={cfg.iters}"
            + f", coarse start {format_coarse_start(cfg.coarse_start)}, fine end {format_fine_end(cfg.fine_end)}, {cfg.dtype}, "
            f"backend {backend}, device {device}; {len(warm)} warm-up + {len(timed)} timed views")
        for r in warm:
            runner.estimate(runner.inputs(r))
        views = []
        for r in timed:
            views.append(runner.timed(r))
            log(f"  view {r}: {views[-1]['ms']:.1f} ms")
        depths = [v["depth"] for v in views]
        stages, top = runner.profiled(prof_ref) if cfg.profile else (None, None)
        fusion = None
        if cfg.fusion and len(set(timed)) == len(timed) >= 2:
            fusion = runner.fusion(timed, depths)
        elif cfg.fusion:
            warnings.append("fusion not timed: it needs at least 2 distinct timed views")
    gts = [scene.depths[r].numpy() for r in timed]
    report = _report(cfg, scene, device, backend, weights_info, warnings, (warm, timed, prof_ref), views, stages,
                     top, fusion, depth_accuracy(depths, gts),
                     model._graphs if resolve_levers(cfg, device)["cuda_graphs"] else None)
    return BenchRun(report, timed, depths, gts)


def _report(cfg, scene, device, backend, weights_info, warnings, schedule, views, stages, top, fusion,
            accuracy, model_graphs=None) -> dict:
    """The JSON-ready report of :func:`run_bench_detailed`."""
    warm, timed, prof_ref = schedule
    cuda = device.type == "cuda"
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1024 if sys.platform != "darwin" else 1)
    return {
        "ibmvs_version": __version__,
        "config": cfg.to_dict(),
        "device": device_info(device),
        "backend": backend,
        "dtype": cfg.dtype,
        "weights": weights_info,
        "warnings": warnings,
        "scene": {
            "kind": scene.kind, "seed": scene.seed, "views": scene.num_views, "resolution": list(scene.size),
            "render_s": scene.render_s, "timed_views": timed, "warmup_views": warm, "profiled_view": prof_ref,
            "sources": {str(r): scene.sources[r][: cfg.sources] for r in timed},
            "depth_ranges": {str(r): [float(x) for x in scene.depth_ranges[r]] for r in timed},
        },
        "time": {
            "view_ms": statistics.median(v["ms"] for v in views),
            "view_ms_all": [v["ms"] for v in views],
            "wall_ms": statistics.median(v["wall_ms"] for v in views),
            "timer": "cuda_events" if cuda else "perf_counter",
            "includes": "FPN of the reference and its S sources (no feature cache), reference terms, T iterations; "
                        "images already on the device",
        },
        "memory": {
            "peak_allocated_bytes": max(v["peak"] for v in views) if cuda else None,
            "peak_reserved_bytes": max(v["reserved"] for v in views) if cuda else None,
            "resident_bytes": max(v["resident"] for v in views) if cuda else None,
            "host_max_rss_bytes": int(rss),
            "measure": ("torch.cuda.max_memory_allocated per timed view (includes the resident weights and the "
                        "view's input images), max over views"
                        + ("; with CUDA graphs a replay allocates nothing: the graph's memory pool is reserved, so "
                           "peak_reserved_bytes is the figure to read" if model_graphs is not None else "") if cuda else
                        "no device memory on the CPU; host_max_rss_bytes is the process's peak RSS (whole lifetime)"),
        },
        "cuda_graphs": ({"captures": model_graphs.captures, "replays": model_graphs.replays}
                        if model_graphs is not None else None),
        "stages": stages,
        "stages_note": "dnet{l} includes sampling; device_ms sums the kernels launched inside the range",
        "top_kernels": top,
        "fusion": fusion,
        "accuracy": accuracy,
        "levers": resolve_levers(cfg, device),
    }


def run_bench(cfg: BenchConfig, scene: BenchScene | None = None, model: IBMVS | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    """The report of :func:`run_bench_detailed` (a JSON-ready dict once passed through :func:`ibmvs.io.strict_json.jsonable`)."""
    return run_bench_detailed(cfg, scene, model, log).report

