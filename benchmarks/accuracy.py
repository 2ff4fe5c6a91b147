"""Depth accuracy of the trained network against a classical plane sweep, on held-out data.

Data:

* Held-out synthetic scenes of both kinds (``object``: turntable ring, ``room``: wide baselines),
  rendered exactly as the training and validation samples are (:func:`ibmvs.data.datasets.synthetic_sample`:
  one reference, ``S`` sources, the depth range of the sample), at 640x480 with S = 4. Their seeds
  (default: ``900000 + i`` for objects, ``950000 + i`` for rooms) lie outside the validation seeds
  (``0 .. 999``) and below the first training seed (``10^6``), so none was ever trained or
  validated on (checked at start-up).
* scikit-image's bundled Middlebury motorcycle pair (S = 1, dense GT; :mod:`ibmvs.data.middlebury`),
  with the search range from its GT depth widened by 10 %.

Methods, on the very same views and depth ranges: the network with T = 8 and T = 9 iterations (one
run of 9 iterations: the hypothesis after 8 iterations is the T = 8 result, since nothing but the
confidence depends on T), and :func:`ibmvs.baselines.plane_sweep_depth` (NCC, winner-take-all,
parabola refinement).

Metrics (:func:`ibmvs.eval.depth.depth_metrics`), pixel-weighted over all scenes of a kind: share
of valid GT pixels with relative depth error below 1 %, 2 %, 5 % (a missing estimate counts as a
miss), mean absolute relative error over the predicted pixels, completeness.

Usage::

    python benchmarks/accuracy.py                       # shipped weights, GPU if available
    python benchmarks/accuracy.py --weights runs/s3/final.pt --scenes 8 --max-minutes 8
    python benchmarks/accuracy.py --quick --device cpu --weights untrained   # smoke test, not a measurement
    python benchmarks/accuracy.py --upscale 2 --coarse-start 2:2   # both methods on inputs magnified 2x
    python benchmarks/accuracy.py --coarse-start 2:2 --fine-end 2:3   # the network's last 3 iterations magnified 2x

Writes ``benchmarks/results/accuracy_<tag>.json`` (after every scene, so an interrupted run keeps
what it measured) and prints a markdown table.
"""
from __future__ import annotations

import hashlib
import json
import math
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import numpy as np
import torch
import torch.nn.functional as F

from ibmvs.baselines import plane_sweep_depth
from ibmvs.data.datasets import TRAIN_SEED_BASE, VALIDATION_SEEDS, synthetic_sample
from ibmvs.device import keep_freed_host_memory
from ibmvs.errors import IbmvsError, InputError
from ibmvs.eval.depth import depth_metrics, resize_nearest
from ibmvs.geometry import scale_intrinsics
from ibmvs.io import atomic_write_text, strict_json
from ibmvs.model import DEFAULT_WEIGHTS, IBMVS, ViewCameras, estimate_depth, load_model
from ibmvs.model.coarse_start import (CoarseStart, FineEndSpec, check_coarse_start, parse_coarse_start, parse_fine_end,
                                      resolve_coarse_start, resolve_fine_end)

REPO = Path(__file__).resolve().parents[1]
KIND_SEED_OFFSET = {"object": 0, "room": 50_000}
#: The issue's aims for the share of pixels under 1 % (T = 9): objects and rooms.
AIMS = {"object": 0.85, "room": 0.75}
#: Choices of AccuracyConfig.back_map.
BACK_MAPS = ("area", "nearest")


@dataclass
class AccuracyConfig:
    """Settings of one accuracy benchmark run."""

    weights: str | None = None
    """Checkpoint to measure; None = the shipped default weights; ``"untrained"`` = a randomly
    initialised network (seed 0), for smoke tests only."""

    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N``."""

    scenes: int = 8
    """Held-out synthetic scenes per kind."""

    kinds: tuple[str, ...] = ("object", "room")
    """Synthetic scene kinds."""

    width: int = 640
    """Synthetic image width (a multiple of 16)."""

    height: int = 480
    """Synthetic image height (a multiple of 16)."""

    num_src: int = 4
    """Source views S of the synthetic scenes."""

    iterations: tuple[int, ...] = (8, 9)
    """Iteration counts T reported for the network."""

    coarse_start: CoarseStart = ()
    """The network's first iterations on downscaled images (``--coarse-start 2:3``, or ``auto``, as
    reconstruct's default, per image size; :mod:`ibmvs.model.coarse_start`); ``()`` is the paper's algorithm."""

    fine_end: FineEndSpec = ()
    """The network's last iterations on magnified images (``--fine-end 2:3``, or ``auto``, as
    reconstruct's default, per image size; :mod:`ibmvs.model.coarse_start`); ``()``: none. With one,
    each T of :attr:`iterations` is its own run (the magnified iterations are the last ones of each)."""

    seed_base: int = 900_000
    """Scene i of a kind has seed ``seed_base + {object: 0, room: 50000}[kind] + i``."""

    planes: int = 256
    """Plane-sweep planes (uniform in inverse depth over the sample's range)."""

    window: int = 7
    """Plane-sweep NCC window (odd)."""

    top_k: int | None = None
    """Plane-sweep sources averaged per plane (best scores); None = ceil(S / 2)."""

    motorcycle: bool = True
    """Also measure the Middlebury motorcycle pair."""

    motorcycle_downscale: int = 1
    """Integer downscale of the motorcycle pair (1 = full 741x500; > 1 only for smoke tests)."""

    upscale: float = 1.0
    """Input magnification of both methods (``--upscale``; 1 = none): each sample's images are
    resized by this factor (:func:`upscale_sample`) and the depth maps brought back to the GT grid
    (:func:`to_gt_grid`), so the metrics count the same pixels as without it."""

    back_map: str = "area"
    """How magnified depth maps come back to the GT grid: ``area`` (inverse depth area-averaged) or
    ``nearest`` (:func:`ibmvs.eval.depth.resize_nearest`: the sample that contains each GT pixel's
    centre, for an odd integer ``upscale`` the one centred on it), which mixes no depths across an edge."""

    max_minutes: float = 8.0
    """Wall-clock budget (0 = none): no new scene starts after it (so one command of 10 minutes
    holds a default run); the JSON says what was done."""

    tag: str | None = None
    """Name of the result file ``accuracy_<tag>.json``; default from the weights (and ``quick``)."""

    out_dir: str = str(REPO / "benchmarks" / "results")
    """Folder of the result file."""

    quick: bool = False
    """Smoke-test sizes (set by ``--quick``); recorded so that nobody mistakes it for a measurement."""

    def validate(self) -> "AccuracyConfig":
        if self.scenes < 0:
            raise InputError(f"--scenes: must be >= 0, got {self.scenes}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v < 16 or v % 16:
                raise InputError(f"--{name}: must be a positive multiple of 16, got {v}")
        if self.num_src < 1:
            raise InputError(f"--num-src: must be >= 1, got {self.num_src}")
        if not self.iterations or min(self.iterations) < 1:
            raise InputError(f"--iterations: must be positive, got {list(self.iterations)}")
        # "auto" resolves to what leaves full-size iterations; check what is given
        check_coarse_start(() if self.coarse_start == "auto" else self.coarse_start, min(self.iterations),
                           () if self.fine_end == "auto" else self.fine_end)
        if self.planes < 2 or self.window < 1 or self.window % 2 == 0:
            raise InputError(f"--planes >= 2 and an odd --window are required, got {self.planes}, {self.window}")
        if not 1.0 <= self.upscale <= 4.0:
            raise InputError(f"--upscale: must be in [1, 4], got {self.upscale}")
        if self.back_map not in BACK_MAPS:
            raise InputError(f"--back-map: must be one of {', '.join(BACK_MAPS)}, got {self.back_map!r}")
        if self.motorcycle_downscale < 1:
            raise InputError(f"motorcycle_downscale must be >= 1, got {self.motorcycle_downscale}")
        if self.max_minutes < 0:
            raise InputError(f"--max-minutes: must be >= 0, got {self.max_minutes}")
        for kind in self.kinds:
            if kind not in KIND_SEED_OFFSET:
                raise InputError(f"--kinds: unknown kind {kind!r} (object, room)")
        return self


# ------------------------------------------------------------------------------------- data
def held_out_seeds(kind: str, count: int, base: int) -> list[int]:
    """Scene seeds of the benchmark, refused if any could be a training or validation seed."""
    seeds = [base + KIND_SEED_OFFSET[kind] + i for i in range(count)]
    bad = [s for s in seeds if s in VALIDATION_SEEDS or s >= TRAIN_SEED_BASE or s < 0]
    if bad:
        raise InputError(f"seeds {bad[:3]}... overlap the validation seeds or the training stream (>= {TRAIN_SEED_BASE})")
    return seeds


def downscale_sample(s: dict, factor: int) -> dict:
    """A sample at ``1 / factor`` size (smoke tests only): images box-averaged, K scaled exactly
    after cropping to a multiple of ``factor``, GT depth subsampled at pixel ``factor // 2`` of
    each block (half an original pixel off the new pixel centre for even factors)."""
    if factor == 1:
        return s
    H, W = (x // factor * factor for x in s["ref_depth"].shape)
    out = dict(s)
    out["ref_image"] = F.avg_pool2d(s["ref_image"][None, :, :H, :W], factor)[0]
    out["src_images"] = F.avg_pool2d(s["src_images"][:, :, :H, :W], factor)
    out["ref_K"] = scale_intrinsics(s["ref_K"], 1.0 / factor)
    out["src_K"] = scale_intrinsics(s["src_K"], 1.0 / factor)
    out["ref_depth"] = s["ref_depth"][factor // 2:H:factor, factor // 2:W:factor].contiguous()
    return out


def upscale_sample(s: dict, factor: float) -> dict:
    """The sample's images magnified by ``factor`` (bicubic, clamped to [0, 1]; the size rounded to
    whole pixels, K scaled by the exact per-axis ratio); the GT depth stays at its size."""
    if factor == 1.0:
        return s
    H, W = s["ref_image"].shape[-2:]
    h, w = round(H * factor), round(W * factor)
    out = dict(s)
    out["ref_image"] = F.interpolate(s["ref_image"][None], size=(h, w), mode="bicubic", align_corners=False)[0].clamp(0, 1)
    out["src_images"] = F.interpolate(s["src_images"], size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)
    out["ref_K"] = scale_intrinsics(s["ref_K"], w / W, h / H)
    out["src_K"] = scale_intrinsics(s["src_K"], w / W, h / H)
    return out


def to_gt_grid(depth: np.ndarray, height: int, width: int, mode: str = "area") -> np.ndarray:
    """A depth map ``[h, w]`` on the ``[height, width]`` grid. ``area``: its inverse depth
    area-averaged (antialiased bilinear, the pixel-centre convention of :func:`upscale_sample`); a
    pixel that averages in a missing estimate (0) comes out too deep, one with none at all stays 0.
    ``nearest``: :func:`ibmvs.eval.depth.resize_nearest`."""
    if mode not in BACK_MAPS:
        raise ValueError(f"back-mapping must be one of {BACK_MAPS}, got {mode!r}")
    if depth.shape == (height, width):
        return depth
    if mode == "nearest":
        return resize_nearest(depth, height, width)
    d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float64))
    inv = torch.where(d > 0, 1.0 / d.clamp_min(1e-12), torch.zeros_like(d))[None, None]
    inv = F.interpolate(inv, size=(height, width), mode="bilinear", align_corners=False, antialias=True)[0, 0]
    return torch.where(inv > 0, 1.0 / inv.clamp_min(1e-12), torch.zeros_like(inv)).numpy().astype(np.float32)


# ---------------------------------------------------------------------------------- methods
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_network(model: IBMVS, s: dict, iterations: tuple[int, ...], device: torch.device,
                coarse_start: CoarseStart = (), fine_end: FineEndSpec = ()) -> tuple[dict, float]:
    """``({T: depth [H, W] numpy}, seconds)`` for every requested T, from one run of max(T) (with a
    fine end one run per T; the seconds are then those of the run of max(T))."""
    T = max(iterations)
    W, H = s["ref_image"].shape[-1], s["ref_image"].shape[-2]
    if resolve_fine_end(fine_end, W, H, T) and len(iterations) > 1:
        runs = {it: run_network(model, s, (it,), device, coarse_start, fine_end) for it in iterations}
        return {it: r[0][it] for it, r in runs.items()}, runs[T][1]
    coarse_start = resolve_coarse_start(coarse_start, W, H, T)
    fine_end = resolve_fine_end(fine_end, W, H, T)
    cams = ViewCameras(s["ref_K"][None], s["src_K"][None], s["rel_R"][None], s["rel_t"][None])
    _sync(device)
    t0 = time.perf_counter()
    out = estimate_depth(model, s["ref_image"][None], s["src_images"][None], cams, s["depth_min"].reshape(1),
                         s["depth_max"].reshape(1), T, return_history=min(iterations) < T, coarse_start=coarse_start,
                         fine_end=fine_end)
    _sync(device)
    seconds = time.perf_counter() - t0
    depths, history = {}, {h.t: h for h in out.history}
    for it in iterations:
        d = out.depth[0, 0] if it == T else 1.0 / history[it].inv_depth[0, 0, :H, :W]
        depths[it] = d.float().cpu().numpy()
    return depths, seconds


def run_plane_sweep(s: dict, cfg: AccuracyConfig, device: torch.device) -> tuple[np.ndarray, float]:
    _sync(device)
    t0 = time.perf_counter()
    d = plane_sweep_depth(s["ref_image"], s["src_images"], s["ref_K"], s["src_K"], s["rel_R"], s["rel_t"],
                          float(s["depth_min"]), float(s["depth_max"]), num_planes=cfg.planes, window=cfg.window,
                          top_k=cfg.top_k)
    _sync(device)
    return d.cpu().numpy(), time.perf_counter() - t0


def warm_up(model: IBMVS, cfg: AccuracyConfig, device: torch.device) -> None:
    """One tiny run of both methods, so that one-off costs (building the compiled ops on first use,
    CUDA start-up) do not land in the first view's timing."""
    g = torch.Generator().manual_seed(0)
    S, H, W = cfg.num_src, 32, 48
    K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    s = {"ref_image": torch.rand(3, H, W, generator=g), "src_images": torch.rand(S, 3, H, W, generator=g),
         "ref_K": K, "src_K": K.expand(S, 3, 3).clone(), "rel_R": torch.eye(3).expand(S, 3, 3).clone(),
         "rel_t": torch.tensor([[0.1, 0.0, 0.0]]).expand(S, 3).clone(),
         "depth_min": torch.tensor(1.0), "depth_max": torch.tensor(4.0)}
    s = {k: v.to(device) for k, v in s.items()}
    run_network(model, s, (1, 2), device)
    run_plane_sweep(s, AccuracyConfig(planes=4, window=cfg.window, top_k=None), device)


# ---------------------------------------------------------------------------------- results
def summary(m: dict) -> dict:
    return {"under_1": m["under"]["1%"], "under_2": m["under"]["2%"], "under_5": m["under"]["5%"],
            "abs_rel": m["abs_rel"], "completeness": m["completeness"], "num_valid": m["num_valid"]}


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def markdown_table(report: dict) -> str:
    rows = ["| data | views | method | < 1 % | < 2 % | < 5 % | abs rel | complete | s / view |",
            "|---|---|---|---|---|---|---|---|---|"]
    for data, methods in report["results"].items():
        for name, m in methods.items():
            rows.append(f"| {data} | {m['num_views']} | {name} | {_pct(m['under_1'])} | {_pct(m['under_2'])} | "
                        f"{_pct(m['under_5'])} | {m['abs_rel']:.4f} | {_pct(m['completeness'])} | {m['seconds_per_view']:.2f} |")
    return "\n".join(rows)


class Collector:
    """Per-data, per-method prediction/GT maps; pixel-weighted metrics over all views of a data set."""

    def __init__(self):
        self.maps: dict[str, dict[str, list]] = {}
        self.times: dict[str, dict[str, list]] = {}

    def add(self, data: str, method: str, pred: np.ndarray, gt: np.ndarray, seconds: float) -> dict:
        self.maps.setdefault(data, {}).setdefault(method, []).append((pred.ravel(), gt.ravel()))
        self.times.setdefault(data, {}).setdefault(method, []).append(seconds)
        return summary(depth_metrics(pred, gt))

    def results(self) -> dict:
        out = {}
        for data, methods in self.maps.items():
            out[data] = {}
            for method, pairs in methods.items():
                pred = np.concatenate([p for p, _ in pairs])[None]
                gt = np.concatenate([g for _, g in pairs])[None]
                m = summary(depth_metrics(pred, gt))
                m["num_views"] = len(pairs)
                m["seconds_per_view"] = float(np.mean(self.times[data][method]))
                out[data][method] = m
        return out


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, timeout=10)
        return (r.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")) if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _weights_info(cfg: AccuracyConfig) -> dict:
    if cfg.weights == "untrained":
        return {"path": None, "untrained": True}
    path = Path(cfg.weights) if cfg.weights else DEFAULT_WEIGHTS
    info = {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    for beside in sorted(path.parent.glob(path.stem + "*.json")):  # how the weights were trained, if recorded
        try:
            info.setdefault("records", {})[beside.name] = json.loads(beside.read_text())
        except (OSError, ValueError):
            pass
    return info


def _load_network(cfg: AccuracyConfig, device: torch.device) -> IBMVS:
    if cfg.weights == "untrained":
        torch.manual_seed(0)
        return IBMVS().to(device).eval()
    path = cfg.weights or DEFAULT_WEIGHTS
    if cfg.weights is None and not Path(path).is_file():
        raise InputError(f"{path}: no shipped weights yet; pass --weights CKPT (or --weights untrained for a smoke test)")
    return load_model(path, device)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("--device: CUDA was requested but is not available")
    return dev


def run(cfg: AccuracyConfig, command: str = "") -> dict:
    """Run the benchmark; returns the report (also written as JSON after every view)."""
    cfg.validate()
    device = _device(cfg.device)
    start = time.perf_counter()
    seeds = {kind: held_out_seeds(kind, cfg.scenes, cfg.seed_base) for kind in cfg.kinds}
    model = _load_network(cfg, device)
    tag = cfg.tag or ("untrained" if cfg.weights == "untrained" else Path(cfg.weights or DEFAULT_WEIGHTS).stem)
    if cfg.quick and not cfg.tag:
        tag += "_quick"
    out_path = Path(cfg.out_dir) / f"accuracy_{tag}.json"
    report = {
        "tag": tag, "command": command, "quick": cfg.quick,
        "note": "smoke test at reduced sizes, not a measurement" if cfg.quick else "",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "git_commit": _git_commit(),
        "device": (torch.cuda.get_device_name(device) if device.type == "cuda"
                   else f"cpu ({platform.processor() or platform.machine()})"),
        "torch": torch.__version__, "tf32_conv": bool(torch.backends.cudnn.allow_tf32),
        "weights": _weights_info(cfg), "config": asdict(cfg), "seeds": seeds,
        "plane_sweep": {"planes": cfg.planes, "window": cfg.window, "top_k": cfg.top_k or "ceil(S/2)",
                        "score": "windowed NCC on greyscale, mean of the best top_k sources, winner-take-all, "
                                 "parabola refinement in inverse depth"},
        "complete": False, "results": {}, "per_view": [], "errors": [], "wall_s": 0.0,
    }
    col = Collector()
    t0 = time.perf_counter()
    warm_up(model, cfg, device)
    report["warmup_s"] = time.perf_counter() - t0  # extension JIT build, CUDA context: kept out of the timings

    def save():
        report["results"] = col.results()
        report["wall_s"] = time.perf_counter() - start
        out_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out_path, strict_json.dumps(report, indent=2) + "\n")  # NaN -> null

    jobs = []
    if cfg.motorcycle:
        jobs.append(("motorcycle", None))
    for i in range(cfg.scenes):  # interleaved, so that a cut-off run keeps both kinds
        jobs += [(kind, seeds[kind][i]) for kind in cfg.kinds]
    stopped = False
    for data, seed in jobs:
        if cfg.max_minutes and time.perf_counter() - start > 60 * cfg.max_minutes:
            stopped = True
            print(f"time budget of {cfg.max_minutes} min reached; stopping before {data} {seed}", file=sys.stderr)
            break
        try:
            t0 = time.perf_counter()
            if data == "motorcycle":
                from ibmvs.data.middlebury import load_stereo_motorcycle  # noqa: PLC0415

                s = downscale_sample(load_stereo_motorcycle(), cfg.motorcycle_downscale)
                s = {k: v.to(device) for k, v in s.items() if k != "disparity"}
            else:
                s = synthetic_sample(data, seed, cfg.num_src, cfg.width, cfg.height, device)
            render_s = time.perf_counter() - t0
            gt = s["ref_depth"].cpu().numpy()
            s = upscale_sample(s, cfg.upscale)
            entry = {"data": data, "seed": seed, "size": list(gt.shape[::-1]),
                     "input_size": list(s["ref_image"].shape[-1:-3:-1]), "num_src": int(s["src_images"].shape[0]),
                     "valid_share": float((gt > 0).mean()),
                     "depth_range": [float(s["depth_min"]), float(s["depth_max"])], "data_s": render_s, "methods": {}}
            depths, net_s = run_network(model, s, cfg.iterations, device, cfg.coarse_start, cfg.fine_end)
            for it, d in depths.items():
                entry["methods"][f"ibmvs T={it}"] = col.add(data, f"ibmvs T={it}", to_gt_grid(d, *gt.shape, cfg.back_map), gt, net_s)
            ps, ps_s = run_plane_sweep(s, cfg, device)
            ps = to_gt_grid(ps, *gt.shape, cfg.back_map)
            entry["methods"]["plane sweep"] = col.add(data, "plane sweep", ps, gt, ps_s)
            entry["seconds"] = {"network": net_s, "plane_sweep": ps_s}
            report["per_view"].append(entry)
            best = entry["methods"][f"ibmvs T={max(cfg.iterations)}"]["under_1"]
            label = f"{data:10s} {'' if seed is None else f'seed {seed}':12s}"
            print(f"{label}: ibmvs <1% {_pct(best)}  plane sweep <1% {_pct(entry['methods']['plane sweep']['under_1'])}"
                  f"  ({render_s:.1f}+{net_s:.1f}+{ps_s:.1f} s)", file=sys.stderr)
        except (IbmvsError, RuntimeError) as exc:  # e.g. CUDA out of memory: recorded, the run goes on
            msg = f"{data}{'' if seed is None else f' seed {seed}'}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
            report["errors"].append(msg)
            print("error: " + msg, file=sys.stderr)
            if device.type == "cuda":
                torch.cuda.empty_cache()
        save()
    report["stopped_by_time_budget"] = stopped
    report["complete"] = not stopped and not report["errors"]
    save()
    report["output"] = str(out_path)
    return report


@click.command()
@click.option("--weights", default=None, help="Checkpoint (default: the shipped weights; 'untrained' = random init).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--scenes", type=int, default=None, help="Held-out synthetic scenes per kind [default: 8; --quick: 1].")
@click.option("--max-minutes", type=float, default=AccuracyConfig.max_minutes, show_default=True,
              help="No new scene starts after this many minutes (0 = no limit).")
@click.option("--quick", is_flag=True, help="Smoke test: 160x128, 1 scene per kind, 48 planes, motorcycle at 1/4.")
@click.option("--planes", type=int, default=None, help="Plane-sweep planes [default: 256; --quick: 48].")
@click.option("--kinds", default="object,room", show_default=True, help="Comma-separated synthetic kinds.")
@click.option("--no-motorcycle", is_flag=True, help="Skip the Middlebury motorcycle pair.")
@click.option("--tag", default=None, help="Result name: benchmarks/results/accuracy_<tag>.json.")
@click.option("--out-dir", default=AccuracyConfig.out_dir, show_default=True, help="Folder of the result file.")
@click.option("--upscale", type=float, default=1.0, show_default=True,
              help="Magnify both methods' input images by this factor; the depth maps are compared on the GT grid.")
@click.option("--back-map", type=click.Choice(BACK_MAPS), default="area", show_default=True,
              help="With --upscale: depth back to the GT grid by area-averaging, or the sample at each GT pixel's centre.")
@click.option("--coarse-start", default="none", show_default=True,
              help="FACTOR:ITERATIONS[,...]: the network's first iterations on downscaled images; auto: "
                   "reconstruct's default, by image size; none: the paper's algorithm.")
@click.option("--fine-end", default="none", show_default=True,
              help="FACTOR:ITERATIONS: the network's last iterations on images magnified FACTOR times; auto: "
                   "reconstruct's default, by image size; none: no fine end.")
def main(weights, device, scenes, max_minutes, quick, planes, kinds, no_motorcycle, tag, out_dir, upscale, back_map,
         coarse_start, fine_end):
    """Accuracy of IB-MVS vs. a plane-sweep baseline on held-out synthetic scenes and the Middlebury motorcycle."""
    keep_freed_host_memory()  # as the ibmvs command (matters on the CPU)
    cfg = AccuracyConfig(weights=weights, device=device, max_minutes=max_minutes, quick=quick, tag=tag, out_dir=out_dir,
                         kinds=tuple(k.strip() for k in kinds.split(",") if k.strip()), motorcycle=not no_motorcycle,
                         upscale=upscale, back_map=back_map)
    if quick:
        cfg.width, cfg.height, cfg.scenes, cfg.planes, cfg.motorcycle_downscale = 160, 128, 1, 48, 4
    if scenes is not None:
        cfg.scenes = scenes
    if planes is not None:
        cfg.planes = planes
    try:
        cfg.coarse_start, cfg.fine_end = parse_coarse_start(coarse_start), parse_fine_end(fine_end)
        report = run(cfg, command=" ".join(shlex.quote(a) for a in ["python", "benchmarks/accuracy.py"] + sys.argv[1:]))
    except IbmvsError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    if report["quick"]:
        click.echo("(quick smoke test at reduced sizes: NOT a measurement)")
    click.echo(f"{report['device']}, weights {report['weights'].get('path') or 'untrained'}, "
               f"{cfg.width}x{cfg.height} S={cfg.num_src} synthetic, {report['wall_s'] / 60:.1f} min"
               + ("" if report["complete"] else "  [INCOMPLETE: see 'errors' / time budget]"))
    click.echo(markdown_table(report))
    click.echo(f"aims (share < 1 %): object >= {100 * AIMS['object']:.0f} %, room >= {100 * AIMS['room']:.0f} %")
    click.echo(f"written: {report['output']}")
    sys.exit(0 if report["complete"] else 1)


if __name__ == "__main__":
    main()
