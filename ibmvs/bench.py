"""``ibmvs bench``: speed, memory and accuracy of the depth estimation on a synthetic scene.

What is measured (see :func:`run_bench`):

* **Scene**: a synthetic ``room`` scene (ETH3D-like wide baselines, the paper's high-resolution
  setting) rendered at the benchmark resolution on the benchmark device by
  :func:`ibmvs.data.synthetic.generate_scene`. Source views and depth ranges come from the scene's
  sparse points through the same view selection as ``ibmvs reconstruct``
  (:mod:`ibmvs.view_selection`); when a view has fewer than ``S`` scored sources the rest are
  filled with the next views by score. The scene is kept on the CPU; each view's ``1 + S``
  images are copied to the device *before* its timed region.
* **Per-view time**: one call of :func:`ibmvs.model.estimate_depth` (FPN of the reference and
  its ``S`` sources from scratch, i.e. no feature cache, which is conservative; reference-only
  terms; ``T`` iterations), until the depth map is ready on the device. Timed with CUDA events
  on CUDA and ``time.perf_counter`` on the CPU; the median over ``repeats`` different reference
  views after ``warmup`` untimed views.
* **Peak memory** (CUDA): ``torch.cuda.max_memory_allocated`` after
  ``reset_peak_memory_stats`` at the start of each timed view, max over the views. It includes
  what is resident when the view starts: the weights and the view's ``1 + S`` input images
  (reported as ``resident_bytes``). On the CPU device memory is ``None``; the process's peak
  resident set size (``ru_maxrss``, over the whole process lifetime) is reported instead.
* **Stages**: one extra view under :mod:`torch.profiler`; per ``record_function`` range of the
  model the number of calls, the CPU time and (CUDA) the summed duration of the kernels launched
  inside it. ``dnet{l}`` ranges include ``sampling`` (the epipolar deformable convolution).
* **Fusion**: :func:`ibmvs.fusion.fuse_point_cloud` over the timed views' depth maps, each
  view's neighbours being the other timed views (its selected sources first); the defaults of
  :class:`~ibmvs.fusion.FusionConfig`, except that the number of agreeing views required is at
  most the number of other timed views (:func:`bench_fusion_config`).
* **Accuracy**: :func:`ibmvs.eval.depth.depth_metrics` of the timed views against the scene's
  GT, pooled over all their valid pixels, so that a fast but wrong configuration cannot hide.

It also holds the pieces of the *floor* used by ``benchmarks/bench_depth.py``:
:func:`count_view_work` (FLOPs and a per-layer traffic model of one view),
:func:`measure_device_rates` (matmul and copy rates of the card) and :func:`view_floor`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import resource
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ibmvs import __version__, ops
from ibmvs.device import resolve_device
from ibmvs.errors import InputError
from ibmvs.eval.depth import DEFAULT_THRESHOLDS, depth_metrics, threshold_label
from ibmvs.fusion import FusionConfig, fuse_point_cloud
from ibmvs.geometry import camera_center, relative_pose, transform
from ibmvs.model import (DEFAULT_WEIGHTS, IBMVS, ViewCameras, auto_image_chunk, auto_source_chunk, estimate_depth, load_model,
                         use_channels_last)

#: ``record_function`` ranges of the model, in the order they are reported.
STAGES = ("fpn", "dnet0", "dnet1", "dnet2", "wnet0", "wnet1", "wnet2", "sampling", "update")
_RANGE_PREFIX = "ibmvs."
_VIEW_RANGE = "ibmvs.bench.view"

DTYPES = ("float32", "bfloat16")
SCENE_KINDS = ("room", "object")

RANDOM_WEIGHTS_WARNING = (
    "WARNING: the shipped weights {path} do not exist yet; benchmarking a RANDOMLY INITIALISED "
    "network. Times and memory are representative, the accuracy numbers are meaningless."
)


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass
class BenchConfig:
    """Settings of one benchmark run (``ibmvs bench``)."""

    resolution: tuple[int, int] = (1984, 1312)
    """``(W, H)`` of the rendered images and depth maps (padded to a multiple of 16 internally)."""

    sources: int = 4
    """Source views ``S`` per reference view."""

    iters: int = 9
    """Iterations ``T`` of the depth inference."""

    dtype: str = "float32"
    """``float32`` or ``bfloat16`` (autocast), as ``ibmvs reconstruct --dtype`` (same default)."""

    backend: str = "auto"
    """Op backend: ``auto``, ``torch`` or ``ext`` (the one that really ran is reported)."""

    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``."""

    warmup: int = 2
    """Untimed views before the timed ones."""

    repeats: int = 5
    """Timed views (different reference views while ``repeats <= views``); the median is reported."""

    views: int = 10
    """Views rendered; must be at least ``sources + 1``."""

    seed: int = 0
    """Seed of the synthetic scene (and of a randomly initialised network)."""

    weights: str | None = None
    """Checkpoint path; None = the shipped default weights (random init with a warning if absent)."""

    scene_kind: str = "room"
    """Synthetic scene: ``room`` (ETH3D-like, wide baselines) or ``object`` (DTU-like ring)."""

    cudnn_benchmark: bool = True
    """Set ``torch.backends.cudnn.benchmark`` (autotuned convolutions; shapes are fixed per run)."""

    channels_last: bool | None = None
    """Run the network with channels-last (NHWC) weights and inputs; None = as ``reconstruct``
    does (:func:`ibmvs.model.use_channels_last`: on CUDA and the CPU)."""

    source_chunk: int | None = None
    """Sources per D-Net/W-Net batch (:attr:`IBMVS.source_chunk`, 0 = all); None = as
    ``reconstruct`` does (:func:`ibmvs.model.auto_source_chunk`)."""

    profile: bool = True
    """Profile one extra view for the per-stage breakdown."""

    top_kernels: int = 0
    """With ``profile``: also list this many kernels that took the most device time (on the CPU:
    the operators with the most CPU self time), to see where a view's time goes."""

    fusion: bool = True
    """Time the fusion of the timed views' depth maps."""

    def validate(self) -> "BenchConfig":
        """Raise :class:`InputError` (one line, naming the setting) for a bad value; returns ``self``."""
        W, H = self.resolution
        if not all(isinstance(x, int) and 16 <= x <= 8192 for x in (W, H)):
            raise InputError(f"--resolution: width and height must be integers in [16, 8192], got {W}x{H}")
        if self.sources < 1:
            raise InputError(f"--sources must be >= 1, got {self.sources}")
        if self.iters < 1:
            raise InputError(f"--iters must be >= 1, got {self.iters}")
        if self.dtype not in DTYPES:
            raise InputError(f"--dtype must be float32 or bfloat16, got {self.dtype!r}")
        if self.backend not in ops.BACKENDS:
            raise InputError(f"--backend must be auto, torch or ext, got {self.backend!r}")
        if self.warmup < 0:
            raise InputError(f"--warmup must be >= 0, got {self.warmup}")
        if self.repeats < 1:
            raise InputError(f"--repeats must be >= 1, got {self.repeats}")
        if self.views < self.sources + 1:
            raise InputError(f"--views must be at least sources + 1 = {self.sources + 1}, got {self.views}")
        if self.scene_kind not in SCENE_KINDS:
            raise InputError(f"--scene must be room or object, got {self.scene_kind!r}")
        if not 0 <= self.seed < 2**63:
            raise InputError(f"--seed must be in [0, 2^63), got {self.seed}")
        if self.top_kernels < 0:
            raise InputError(f"--kernels must be >= 0, got {self.top_kernels}")
        if self.source_chunk is not None and self.source_chunk < 0:
            raise InputError(f"--source-chunk must be >= 0, got {self.source_chunk}")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["resolution"] = list(self.resolution)
        return d


def parse_resolution(text: str) -> tuple[int, int]:
    """``"1984x1312"`` -> ``(1984, 1312)`` (width, height); :class:`InputError` otherwise."""
    parts = str(text).lower().split("x")
    try:
        W, H = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--resolution: expected WIDTHxHEIGHT such as 1984x1312, got {text!r}") from None
    return W, H


# --------------------------------------------------------------------------------------------
# Scene and model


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
    _sync(device)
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


# --------------------------------------------------------------------------------------------
# Measurement helpers


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _ViewTimer:
    """Times one call: CUDA events on CUDA (``device_ms``), always the host wall time (``wall_ms``)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.device_ms: float | None = None
        self.wall_ms = 0.0

    def __enter__(self):
        _sync(self.device)
        if self.device.type == "cuda":
            self._start = torch.cuda.Event(enable_timing=True)
            self._end = torch.cuda.Event(enable_timing=True)
            self._start.record()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            self._end.record()
            self._end.synchronize()
            self.device_ms = float(self._start.elapsed_time(self._end))
        self.wall_ms = (time.perf_counter() - self._t0) * 1e3
        return False

    @property
    def ms(self) -> float:
        return self.device_ms if self.device_ms is not None else self.wall_ms


def _autocast(device: torch.device, dtype: str):
    if dtype == "bfloat16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def resolve_levers(cfg: BenchConfig, device: torch.device) -> dict:
    """The memory format, source chunk and FPN image chunk the run uses (``None`` settings resolved
    as ``reconstruct`` does; ``reconstruct`` encodes each image on its own, for its feature cache)."""
    W, H = cfg.resolution
    channels_last = use_channels_last(device) if cfg.channels_last is None else cfg.channels_last
    chunk = auto_source_chunk(H, W, cfg.sources) if cfg.source_chunk is None else cfg.source_chunk
    return {"cudnn_benchmark": cfg.cudnn_benchmark, "channels_last": bool(channels_last), "source_chunk": int(chunk),
            "image_chunk": auto_image_chunk(H, W, cfg.sources + 1)}


@contextlib.contextmanager
def _settings(cfg: BenchConfig, model: IBMVS, device: torch.device):
    """Backend, cudnn.benchmark, memory format and source/image chunks for the run; restored afterwards."""
    levers = resolve_levers(cfg, device)
    old_backend, old_bench = ops.get_backend(), torch.backends.cudnn.benchmark
    old_chunks = model.source_chunk, model.image_chunk
    ops.set_backend(cfg.backend)
    torch.backends.cudnn.benchmark = cfg.cudnn_benchmark
    model.source_chunk, model.image_chunk = levers["source_chunk"], levers["image_chunk"]
    if levers["channels_last"]:
        model.to(memory_format=torch.channels_last)
    try:
        yield
    finally:
        ops.set_backend(old_backend)
        torch.backends.cudnn.benchmark = old_bench
        model.source_chunk, model.image_chunk = old_chunks
        if levers["channels_last"]:
            model.to(memory_format=torch.contiguous_format)


def stage_breakdown(events) -> dict:
    """Per model range: ``{calls, cpu_ms, device_ms}`` from a profiler's ``events()``.

    ``cpu_ms`` is the inclusive CPU time of the range; ``device_ms`` the summed duration of the
    kernels launched inside it (None without CUDA). The key ``view`` holds the whole profiled view.
    """
    from torch.autograd import DeviceType

    names = {_RANGE_PREFIX + s: s for s in STAGES}
    names[_VIEW_RANGE] = "view"
    out = {s: {"calls": 0, "cpu_ms": 0.0, "device_ms": 0.0} for s in (*STAGES, "view")}
    has_device = False
    for e in events:
        key = names.get(e.name)
        if key is None or e.device_type != DeviceType.CPU:
            continue  # skip the GPU-side copies of user annotations
        out[key]["calls"] += 1
        out[key]["cpu_ms"] += e.cpu_time_total / 1e3
        dev = e.device_time_total / 1e3
        out[key]["device_ms"] += dev
        has_device = has_device or dev > 0
    if not has_device:
        for v in out.values():
            v["device_ms"] = None
    return out


def top_operators(prof, n: int, device: bool) -> list[dict]:
    """The ``n`` costliest entries of a profile: ``{name, calls, ms, share}`` (``share`` of the total).

    ``device=True``: the device's own entries (kernels, copies) by their time; the CPU-side
    operators that launched them are left out, or every kernel would count twice.
    ``device=False``: the CPU operators by their self time.
    """
    from torch.autograd import DeviceType

    rows = []
    for e in prof.key_averages():
        if device and e.device_type == DeviceType.CPU:
            continue
        ms = (e.self_device_time_total if device else e.self_cpu_time_total) / 1e3
        if ms > 0:
            rows.append({"name": e.key[:160], "calls": int(e.count), "ms": ms})
    total = sum(r["ms"] for r in rows) or 1.0
    rows.sort(key=lambda r: -r["ms"])
    return [{**r, "share": r["ms"] / total} for r in rows[:n]]


def pooled_depth_accuracy(preds: list[np.ndarray], gts: list[np.ndarray], thresholds=DEFAULT_THRESHOLDS) -> dict:
    """:func:`depth_metrics` per view and pooled over the valid pixels of all views.

    The pooled shares are weighted by each view's number of valid GT pixels and ``abs_rel`` by
    its number of predicted pixels, which equals :func:`depth_metrics` of all pixels at once.

    Args:
        preds, gts: ``[H, W]`` depth maps (0 or non-finite = missing / no GT).
    """
    per_view = [depth_metrics(p, g, thresholds=thresholds) for p, g in zip(preds, gts)]
    nv = sum(m["num_valid"] for m in per_view)
    npred = sum(m["num_predicted"] for m in per_view)

    def pooled(key, weight):
        total = sum(m[weight] for m in per_view)
        if not total:
            return math.nan
        return sum(m[key] * m[weight] for m in per_view if m[weight]) / total

    def pooled_under(key):
        return {threshold_label(t): (sum(m[key][threshold_label(t)] * m["num_valid"] for m in per_view if m["num_valid"]) / nv
                                     if nv else math.nan) for t in thresholds}

    return {
        "num_valid": nv,
        "num_predicted": npred,
        "completeness": npred / nv if nv else math.nan,
        "abs_rel": pooled("abs_rel", "num_predicted"),
        "under": pooled_under("under"),
        "inv_abs_rel": pooled("inv_abs_rel", "num_predicted"),
        "inv_under": pooled_under("inv_under"),
        "per_view": [{"abs_rel": m["abs_rel"], "under": m["under"], "num_valid": m["num_valid"]} for m in per_view],
    }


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


def device_info(device: torch.device) -> dict:
    info = {"device": str(device), "torch": torch.__version__, "cuda": torch.version.cuda,
            "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
            "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(name=p.name, total_memory_bytes=int(p.total_memory), capability=f"{p.major}.{p.minor}")
    else:
        import platform

        info.update(name=platform.processor() or platform.machine(), threads=torch.get_num_threads())
    return info


def jsonable(obj):
    """NaN / inf -> None and tuples -> lists, so that ``json.dumps(..., allow_nan=False)`` works."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return jsonable(obj.item())
    return obj


# --------------------------------------------------------------------------------------------
# The benchmark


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
        with _autocast(self.device, self.cfg.dtype):
            return estimate_depth(self.model, *args, iterations=self.cfg.iters)

    def timed(self, r: int) -> dict:
        """Time, peak memory (CUDA) and depth map ``[H, W]`` of reference ``r``."""
        args, cuda = self.inputs(r), self.device.type == "cuda"
        res = {}
        if cuda:
            _sync(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            res["resident"] = torch.cuda.memory_allocated(self.device)
        with _ViewTimer(self.device) as tm:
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
        _sync(self.device)
        with profile(activities=acts) as prof:
            with record_function(_VIEW_RANGE):
                self.estimate(args)
            _sync(self.device)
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
        with _ViewTimer(dev) as tm:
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
    with ctx, _settings(cfg, model, device):
        backend = ops.resolved_backend(cfg.backend)
        log(f"bench: {cfg.resolution[0]}x{cfg.resolution[1]}, S={cfg.sources}, T={cfg.iters}, {cfg.dtype}, "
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
                     top, fusion, pooled_depth_accuracy(depths, gts))
    return BenchRun(report, timed, depths, gts)


def _report(cfg, scene, device, backend, weights_info, warnings, schedule, views, stages, top, fusion,
            accuracy) -> dict:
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
                        "view's input images), max over views" if cuda else
                        "no device memory on the CPU; host_max_rss_bytes is the process's peak RSS (whole lifetime)"),
        },
        "stages": stages,
        "stages_note": "dnet{l} includes sampling; device_ms sums the kernels launched inside the range",
        "top_kernels": top,
        "fusion": fusion,
        "accuracy": accuracy,
        "levers": resolve_levers(cfg, device),
    }


def run_bench(cfg: BenchConfig, scene: BenchScene | None = None, model: IBMVS | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    """The report of :func:`run_bench_detailed` (a JSON-ready dict once passed through :func:`jsonable`)."""
    return run_bench_detailed(cfg, scene, model, log).report


def release_memory(device: torch.device) -> None:
    """Collect garbage and return cached blocks to the device (between benchmark configurations)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


# --------------------------------------------------------------------------------------------
# Report formatting


def _fmt(x, spec=".1f", unit="") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec) + unit


def _gb(x) -> str:
    return "-" if x is None else f"{x / 1e9:.2f} GB"


def format_report(report: dict) -> str:
    """A readable multi-line table of a :func:`run_bench` report."""
    c, d, tm, mem, acc = report["config"], report["device"], report["time"], report["memory"], report["accuracy"]
    lines = [w for w in report["warnings"]]
    lines += [
        f"ibmvs bench  {c['resolution'][0]}x{c['resolution'][1]}  S={c['sources']}  T={c['iters']}  {report['dtype']}  "
        f"backend={report['backend']}  device={d['device']} ({d.get('name', '')})",
        f"scene        {report['scene']['kind']}, {report['scene']['views']} views, seed {report['scene']['seed']}, "
        f"timed views {report['scene']['timed_views']}",
        "",
        f"time / view  {_fmt(tm['view_ms'])} ms median ({tm['timer']}; all: "
        f"{', '.join(_fmt(x) for x in tm['view_ms_all'])})",
        f"peak memory  {_gb(mem['peak_allocated_bytes'])} allocated, {_gb(mem['peak_reserved_bytes'])} reserved, "
        f"{_gb(mem['resident_bytes'])} resident at start" if mem["peak_allocated_bytes"] is not None
        else f"peak memory  - (CPU; process peak RSS {_gb(mem['host_max_rss_bytes'])})",
    ]
    fu = report["fusion"]
    lines.append(f"fusion       {_fmt(fu['ms'])} ms for {fu['views']} views, {fu['points']} points" if fu else "fusion       -")
    under = acc["under"]
    lines.append(f"accuracy     under 1/2/5 %: {_fmt(100 * under['1%'], '.2f')} / {_fmt(100 * under['2%'], '.2f')} / "
                 f"{_fmt(100 * under['5%'], '.2f')} %   abs_rel {_fmt(acc['abs_rel'], '.4f')}   "
                 f"({acc['num_valid']} GT pixels)")
    st = report["stages"]
    if st:
        lines += ["", f"{'stage':<10}{'calls':>7}{'device ms':>12}{'cpu ms':>12}"]
        for name in (*STAGES, "view"):
            s = st[name]
            lines.append(f"{name:<10}{s['calls']:>7}{_fmt(s['device_ms']):>12}{_fmt(s['cpu_ms']):>12}")
        lines.append("(dnet ranges include sampling; 'view' is the whole profiled view)")
    if report.get("top_kernels"):
        lines += ["", f"{'ms':>9}{'share':>7}{'calls':>7}  operator (self time)"]
        for k in report["top_kernels"]:
            lines.append(f"{k['ms']:>9.1f}{100 * k['share']:>6.1f}%{k['calls']:>7}  {k['name'][:100]}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The floor: work of a view and rates of the card


def _stage_of(name: str) -> str:
    """``dnets.1.conv2`` -> ``dnet1``; ``fpn.stage0.0`` -> ``fpn``."""
    parts = name.split(".")
    if parts[0] == "fpn":
        return "fpn"
    if parts[0] in ("dnets", "wnets") and len(parts) > 1:
        return parts[0][:-1] + parts[1]
    return "other"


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

    from ibmvs.model.layers import EpipolarDeformConv

    W, H = proxy
    if W % 16 or H % 16:
        raise ValueError(f"proxy size must be a multiple of 16, got {W}x{H}")
    device = torch.device(device)
    px = W * H
    root = type(model).__name__
    leaves = {name: m for name, m in model.named_modules() if name and not any(True for _ in m.children())}
    elements = {}
    weight_elements = [0]
    deform_analytic = [0.0]

    def hook(name):
        def fn(module, inputs, output):
            weight_elements[0] += sum(p.numel() for p in module.parameters(recurse=False))
            n = output.numel()
            if isinstance(module, EpipolarDeformConv):
                n += inputs[0].numel() + inputs[1].numel()
                deform_analytic[0] += 2.0 * module.weight.numel() * output.numel() / output.shape[1]
            else:
                n += inputs[0].numel()
            elements[_stage_of(name)] = elements.get(_stage_of(name), 0) + n
            if isinstance(module, EpipolarDeformConv):
                elements["sampling"] = elements.get("sampling", 0) + n
        return fn

    conv_types = (torch.nn.Conv2d, torch.nn.ConvTranspose2d, EpipolarDeformConv)
    handles = [m.register_forward_hook(hook(n)) for n, m in leaves.items() if isinstance(m, conv_types)]
    g = torch.Generator().manual_seed(0)
    ref = torch.rand(1, 3, H, W, generator=g).to(device)
    src = torch.rand(1, sources, 3, H, W, generator=g).to(device)
    K = torch.tensor([[0.8 * W, 0.0, W / 2], [0.0, 0.8 * W, H / 2], [0.0, 0.0, 1.0]])
    R = torch.eye(3).expand(1, sources, 3, 3).contiguous()
    t = torch.stack([torch.tensor([0.1 * (s + 1), 0.02, 0.0]) for s in range(sources)])[None]
    cams = ViewCameras(K[None].to(device), K.expand(1, sources, 3, 3).contiguous().to(device), R.to(device), t.to(device))
    old_backend = ops.get_backend()
    ops.set_backend("torch")
    counter = FlopCounterMode(display=False)
    try:
        with counter:
            model(ref, src, cams, torch.tensor([1.0], device=device), torch.tensor([10.0], device=device), iters)
    finally:
        ops.set_backend(old_backend)
        for h in handles:
            h.remove()
    counts = counter.get_flop_counts()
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
    seen = deform_analytic[0] > 0 and abs(deform_counted - deform_analytic[0]) <= 0.01 * deform_analytic[0]
    if not seen:  # the counter missed (part of) the deformable contraction: add the analytic figure
        total += deform_analytic[0] - deform_counted
    update = iters * (2 + 2 * sources) * px
    elements["update"] = update
    return {
        "proxy": [W, H], "sources": sources, "iters": iters,
        "flops_per_pixel": total / px,
        "flops_per_pixel_by_stage": {k: v / px for k, v in by_stage.items()},
        "deform_flops_per_pixel_counted": deform_counted / px,
        "deform_flops_per_pixel_analytic": deform_analytic[0] / px,
        "deform_seen_by_counter": bool(seen),
        "elements_per_pixel": sum(v for k, v in elements.items() if k != "sampling") / px,
        "elements_per_pixel_by_stage": {k: v / px for k, v in elements.items()},
        "weight_elements_per_view": weight_elements[0],
    }


def _matmul_rate(device: torch.device, dtype: torch.dtype, tf32: bool, n: int, repeats: int) -> float:
    """FLOP/s of ``n x n`` by ``n x n`` matmuls (``tf32`` sets ``torch.backends.cuda.matmul.allow_tf32``)."""
    old = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        a = torch.randn(n, n, device=device, dtype=dtype)
        b = torch.randn(n, n, device=device, dtype=dtype)
        c = a @ b  # warm-up (library initialisation, kernel choice)
        with _ViewTimer(device) as tm:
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
    with _ViewTimer(device) as tm:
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
