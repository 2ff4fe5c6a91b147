"""``ibmvs reconstruct``: COLMAP scene -> per-view IB-MVS depth -> fused point cloud."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np
import torch

from ibmvs import __version__, distributed, ops
from ibmvs.device import resolve_device
from ibmvs.errors import InputError
from ibmvs.fusion import FusedCloud, FusionConfig, fuse_point_cloud, normals_from_depth
from ibmvs.io.atomic import atomic_write_text
from ibmvs.io.dense import write_dense_map
from ibmvs.io.ply import write_point_cloud, write_vis
from ibmvs.model import DEFAULT_WEIGHTS, IBMVS, default_dtype, load_model, use_compile
from ibmvs.model.compile import compile_networks
from ibmvs.model.coarse_start import format_coarse_start, format_fine_end
from ibmvs.reconstruct.config import DEFAULT_MAX_SIZE, ReconstructConfig
from ibmvs.reconstruct.depth_stage import DepthEstimator, available_bytes, estimate_view_bytes, view_grid
from ibmvs.reconstruct.previews import write_confidence_preview, write_depth_preview
from ibmvs.reconstruct.views import WorkView, make_work_views, undistorted_sizes, working_size
from ibmvs.reconstruct.workspace import Workspace
from ibmvs.scene import Scene
from ibmvs.view_selection import ViewPlan, ViewSelectionConfig, geometric_sources, plan_views


def check_writable(out: Path, workspace: Path) -> None:
    """Fail before any work if the cloud or the workspace cannot be written."""
    if out.is_dir():
        raise InputError(f"--out {out}: is a folder; give the path of the .ply file to write")
    for folder, what in ((out.parent, "--out"), (workspace, "workspace")):
        probe = folder
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
            raise InputError(f"{what} {folder}: cannot write there (no permission or not a folder)")
    if out.exists() and not os.access(out, os.W_OK):
        raise InputError(f"--out {out}: file exists and is not writable")


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _fit_memory(sizes: list[tuple[int, int]], max_size: int, cfg, stride: int, device, log) -> int:
    """The largest ``max_size`` whose views fit in memory (or stop when --max-size was given).

    ``sizes`` are the undistorted full sizes ``(W, H)``; nothing is written before this check.
    """
    for _ in range(8):
        # the coarse start, the fine end and the padded grid as DepthEstimator will have them (checked
        # together here, before anything is written)
        schedule, fine_end, (H, W) = view_grid([working_size(w, h, max_size) for w, h in sizes], cfg.coarse_start,
                                               cfg.fine_end, cfg.iters, stride)
        need = estimate_view_bytes(W, H, cfg.num_src, cfg.dtype, min(cfg.feature_cache, len(sizes)), schedule, fine_end)
        free = available_bytes(device)
        if need <= 0.9 * free:
            return max_size
        if cfg.max_size is not None:
            raise InputError(f"a {W}x{H} view needs about {need / 2**30:.1f} GiB but only {free / 2**30:.1f} GiB are "
                             f"free on {device}; lower --max-size (now {cfg.max_size})")
        new_side = int(max(W, H) * (0.9 * free / need) ** 0.5) // stride * stride
        if new_side < 32:
            raise InputError(f"not enough memory on {device} even for 32-pixel views ({free / 2**30:.2f} GiB free)")
        log(f"warning: a {W}x{H} view needs about {need / 2**30:.1f} GiB, {free / 2**30:.1f} GiB free on {device}; "
            f"lowering the resolution to a longest side of {new_side}")
        max_size = new_side
    return max_size


def _image_sizes(scales) -> str:
    """How many image sizes a view runs the networks at: one per pass (:attr:`DepthEstimator.scales`)."""
    n = len(scales)
    return "1 image size" if n == 1 else f"{n} image sizes"


def reconstruct(cfg: ReconstructConfig, log=None, progress: bool = True) -> dict:
    """Run the whole pipeline; returns the summary that is also written as JSON.

    Every check on the input happens before any output is written.

    Under ``torchrun`` (see :mod:`ibmvs.distributed`) every rank checks the input, rank 0 writes
    the workspace's scene files, the views still to do are shared among the ranks (each on its
    own device), and rank 0 fuses the cloud and writes the summary; the other ranks return
    ``{"rank": k, "views_computed": n, "per_view_s": {...}}`` once every depth map is written.
    """
    log = log or (lambda msg: click.echo(msg, err=True))
    cfg.validate()
    with distributed.session(cfg.device) as dctx:
        return _reconstruct(cfg, dctx, log if dctx.is_main else (lambda msg: None), progress and dctx.is_main)


@dataclass
class _Inputs:
    """What the checks of the input established (the same on every rank)."""

    device: torch.device
    scene: Scene
    plan: ViewPlan
    weights: Path
    model: IBMVS
    fusion: FusionConfig


@dataclass
class _Work:
    """The working views (undistorted, at the resolution that fits) and where their results go."""

    ws: Workspace
    views: list[WorkView]
    estimator: DepthEstimator
    record: Path  # where a failed rank leaves its traceback

    @property
    def grid(self) -> tuple[int, int]:
        """``(W, H)``: the largest width and height of the views (the fusion's common grid)."""
        return max(v.size[0] for v in self.views), max(v.size[1] for v in self.views)


def _reconstruct(cfg: ReconstructConfig, dctx: distributed.DistContext, log, progress: bool) -> dict:
    """:func:`reconstruct` on one rank: check, prepare the views, estimate depths, fuse (rank 0)."""
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    with dctx.guard("input validation"):  # 1. every check before any work, on every rank
        inp = _check_input(cfg, dctx, log)
    times["load"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    work = _prepare_views(cfg, dctx, inp, log)  # 2. undistortion (cached), resolution, memory
    times["prepare"] = time.perf_counter() - t0
    ranks = f", {dctx.world_size} ranks ({dctx.backend})" if dctx.distributed else ""
    log(f"ibmvs: {len(work.views)} views at up to {work.grid[0]}x{work.grid[1]}, S={cfg.num_src}, T={cfg.iters}, "
        f"device {inp.device}{ranks}, {cfg.dtype}, ops backend {ops.resolved_backend(cfg.backend)}"
        + (f"; networks compiled at the first view, for each of its {_image_sizes(work.estimator.scales)} "
           "(at 1984x1312 on an H200 about 80 s in all with an empty compile cache, 17 s with a warm one; "
           "--no-compile skips it)" if cfg.compile else ""))

    t0 = time.perf_counter()
    per_view_seconds, skipped = _estimate_depths(cfg, dctx, inp, work, progress)  # 3. this rank's views
    per_rank = dctx.gather(per_view_seconds)  # also the barrier: every depth map is written now
    times["depth"] = time.perf_counter() - t0
    if not dctx.is_main:
        return {"rank": dctx.rank, "views_computed": len(per_view_seconds), "per_view_s": per_view_seconds,
                "workspace": str(work.ws.root), "device": str(inp.device)}
    per_view_seconds = {k: s for d in per_rank for k, s in d.items()}

    t0 = time.perf_counter()
    cloud = _fuse(cfg, inp, work)  # 4. geometric consistency, the cloud and the fused depth maps
    times["fusion"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - t_start

    diag = cloud.diagnostics
    summary = {
        "views": len(work.views), "views_computed": len(per_view_seconds), "views_resumed": skipped,
        "points": len(cloud), "cloud": str(cfg.out), "workspace": str(work.ws.root),
        "size": list(work.grid), "device": str(inp.device), "dtype": cfg.dtype,
        "compiled": bool(cfg.compile), "backend": ops.resolved_backend(cfg.backend), "times_s": times, "per_view_s": per_view_seconds,
        "ranks": {"world_size": dctx.world_size, "backend": dctx.backend,
                  "views_per_rank": [len(d) for d in per_rank]},
        "fusion": {"config": inp.fusion.__dict__, "diagnostics": diag.to_dict(), "explanation": diag.explain(inp.fusion)},
    }
    atomic_write_text(work.ws.root / "ibmvs_summary.json", json.dumps(summary, indent=1, default=str))
    mean_view = np.mean(list(per_view_seconds.values())) if per_view_seconds else 0.0
    log(f"ibmvs: {len(cloud)} points from {len(work.views)} views -> {cfg.out} "
        f"(depth {times['depth']:.1f} s, {mean_view:.2f} s/view; fusion {times['fusion']:.1f} s; total {times['total']:.1f} s)")
    if diag.kept / max(diag.valid_pixels, 1) < 0.05:
        log(f"warning: {diag.explain(inp.fusion)}")
    return summary


def _check_input(cfg: ReconstructConfig, dctx: distributed.DistContext, log) -> _Inputs:
    """Every check of the input (scene, sources, depth ranges, weights, fusion settings); writes nothing."""
    device = dctx.device if dctx.distributed else resolve_device(cfg.device)
    check_writable(cfg.out, cfg.workspace)
    if not cfg.images.is_dir():
        raise InputError(f"--images {cfg.images}: image folder not found")
    scene = Scene.load(cfg.sparse, cfg.images, check_images=True, strict=True)
    if len(scene.views) < 2:
        raise InputError(f"{cfg.sparse}: needs at least 2 registered images, found {len(scene.views)}")
    if len(scene.points) == 0 and cfg.depth_range is None:
        raise InputError(f"{cfg.sparse}: the model has no 3D points; give --depth-range MIN,MAX")
    plan = plan_views(scene, ViewSelectionConfig(num_src=cfg.num_src), depth_range=cfg.depth_range)
    for w in plan.depth.warnings:
        log(f"warning: {w}")
    no_src = [scene.views[i].name for i, s in enumerate(plan.sources) if not s]
    if no_src and cfg.depth_range is not None:  # no shared points (e.g. converted rings): use the poses
        fallback = geometric_sources(np.stack([v.center for v in scene.views]),
                                     np.stack([np.asarray(v.R)[2] for v in scene.views]), cfg.num_src)
        plan.sources = [s or f for s, f in zip(plan.sources, fallback)]
        log(f"warning: {len(no_src)} view(s) share no sparse points with other views; "
            "their source views were chosen from the camera poses")
        no_src = [scene.views[i].name for i, s in enumerate(plan.sources) if not s]
    if no_src:
        raise InputError(f"view {no_src[0]} shares no sparse points with any other view "
                         f"({len(no_src)} such view(s)); cannot pick source views")
    weights = Path(cfg.weights or DEFAULT_WEIGHTS)
    model = load_model(weights, device)
    ops.set_backend(cfg.backend)
    if cfg.dtype == "auto":  # resolved once the device is known; the workspace records the resolved value
        cfg.dtype = default_dtype(device)
    if cfg.compile is None:
        cfg.compile = use_compile(device)
    if cfg.compile and (reason := compile_networks(model)):
        log(f"warning: --compile ignored: {reason}")
        cfg.compile = False
    fusion = FusionConfig.preset(cfg.preset, min_consistent_views=cfg.min_consistent_views,
                                 reproj_error=cfg.reproj_error, rel_depth_error=cfg.rel_depth_error,
                                 confidence_threshold=cfg.min_confidence)
    if cfg.min_consistent_views is None and fusion.min_consistent_views > cfg.num_src:
        log(f"warning: the '{cfg.preset}' fusion preset asks for S_g={fusion.min_consistent_views} agreeing "
            f"views but only {cfg.num_src} source views are used; using S_g={cfg.num_src} (set --min-views)")
        fusion.min_consistent_views = cfg.num_src
    return _Inputs(device, scene, plan, weights, model, fusion)


def _prepare_views(cfg: ReconstructConfig, dctx: distributed.DistContext, inp: _Inputs, log) -> _Work:
    """Fit the resolution to the memory (before anything is written), then undistort the views and
    write the workspace's images, sparse model, patch-match.cfg and config (rank 0; shared out)."""
    ws = Workspace(cfg.workspace)
    max_size = cfg.max_size if cfg.max_size is not None else DEFAULT_MAX_SIZE[inp.device.type]
    with dctx.guard("estimating the memory"):
        max_size = _fit_memory(undistorted_sizes(inp.scene), max_size, cfg, inp.model.cfg.stride, inp.device, log)
    fitted = min(dctx.gather(max_size))  # every rank uses the resolution of the one with the least memory
    if fitted < max_size:
        log(f"warning: another rank has less free memory; every rank uses a longest side of {fitted}")
    max_size = fitted
    record = ws.root / "stereo" / "ibmvs_state" / f"rank{dctx.rank}.error"
    with dctx.guard("preparing the working views", record):  # rank 0 fills the undistortion cache ...
        if dctx.is_main:
            for stale in (ws.root / "stereo" / "ibmvs_state").glob("rank*.error"):  # of an earlier failed run
                stale.unlink()
            ws.root.mkdir(parents=True, exist_ok=True)
            views = make_work_views(inp.scene, ws.root, max_size)
    with dctx.guard("preparing the working views", record):  # ... that the other ranks then reuse
        if not dctx.is_main:
            views = make_work_views(inp.scene, ws.root, max_size)
    estimator = DepthEstimator(inp.model, views, inp.device, cfg.dtype, cfg.feature_cache, cfg.coarse_start, cfg.iters,
                               cfg.fine_end)
    log(f"coarse start: {format_coarse_start(estimator.coarse_start)}"
        + (" (auto, by the depth-map size; --coarse-start none runs the paper's algorithm)" if cfg.coarse_start == "auto" else "")
        + f"; fine end: {format_fine_end(estimator.fine_end)}"
        + (" (auto, by the depth-map size; --fine-end none runs them all at full size)" if cfg.fine_end == "auto" else ""))
    with dctx.guard("writing the workspace", record):
        part = dctx.shard(range(len(views)))  # the depth-map-resolution images, in blocks over the ranks
        ws.write_images([views[i] for i in part], lambda k: estimator.image(part[k]))
        if dctx.is_main:
            ws.write_sparse(inp.scene, views)
            ws.write_cfgs(views, inp.plan.sources)
            atomic_write_text(ws.root / "ibmvs_config.json", json.dumps(
                {"ibmvs_version": __version__, "config": cfg.to_dict(), "max_size": max_size,
                 "device": str(inp.device), "world_size": dctx.world_size,
                 "coarse_start": [list(x) for x in estimator.coarse_start], "fine_end": list(estimator.fine_end),
                 "backend": ops.resolved_backend(cfg.backend), "fusion": inp.fusion.__dict__,
                 "weights": str(inp.weights)}, indent=1, default=str))
    return _Work(ws, views, estimator, record)


def _estimate_depths(cfg: ReconstructConfig, dctx: distributed.DistContext, inp: _Inputs, work: _Work,
                     progress: bool) -> tuple[dict[str, float], int]:
    """Depth, confidence and normal maps of this rank's share of the views still to do (the others
    are kept with --resume); returns ``({view name: seconds}, number of views resumed)``."""
    views, plan = work.views, inp.plan
    weights_id = _file_digest(inp.weights)
    d_ranges = [tuple(float(x) for x in plan.depth.ranges[i]) for i in range(len(views))]
    schedule = work.estimator.coarse_start  # as run ("auto" resolved), so the same schedule resumes either way
    coarse = {"coarse_start": [list(x) for x in schedule]} if schedule else {}  # old keys stay valid
    if work.estimator.fine_end:
        coarse["fine_end"] = list(work.estimator.fine_end)
    keys = [{"weights": weights_id, "iters": cfg.iters, **coarse, "sources": [views[s].name for s in plan.sources[i]],
             "depth_range": list(d_ranges[i]), "size": list(v.size), "dtype": cfg.dtype,
             "K": np.round(v.K, 9).tolist()} for i, v in enumerate(views)]
    done = [i for i in dctx.shard(range(len(views))) if cfg.resume and work.ws.view_done(views[i].name, keys[i])]
    done = set().union(*dctx.gather(done))
    todo = [i for i in range(len(views)) if i not in done]
    mine, per_view_seconds = dctx.shard(todo), {}
    bar = click.progressbar(length=len(views), label="depth maps", show_eta=True, show_pos=True, file=sys.stderr) \
        if progress else None
    with bar if bar is not None else contextlib.nullcontext():
        if bar is not None:
            bar.update(len(done))
        for r in range(-(-len(todo) // dctx.world_size)):  # rounds: every rank takes part in each one
            i = mine[r] if r < len(mine) else None
            with dctx.guard(f"view {views[i].name}" if i is not None else "no view (waiting)", work.record,
                            hint="the finished views are kept: rerun with --resume to compute the others"):
                if i is not None:
                    v = views[i]
                    distributed.inject_fault(v.name)
                    tv = time.perf_counter()
                    depth, conf = work.estimator.estimate(i, plan.sources[i], d_ranges[i], cfg.iters)
                    normals = normals_from_depth(torch.from_numpy(depth), torch.tensor(v.K, dtype=torch.float32)).numpy()
                    seconds = time.perf_counter() - tv
                    work.ws.write_view(v.name, keys[i], depth, conf, normals, seconds)
                    per_view_seconds[v.name] = seconds
            if bar is not None:
                bar.update(min(dctx.world_size, len(todo) - r * dctx.world_size))
    return per_view_seconds, len(done)


def _fuse(cfg: ReconstructConfig, inp: _Inputs, work: _Work) -> FusedCloud:
    """Fuse the depth maps of the workspace (rank 0): the cloud (.ply, .ply.vis), the geometric
    depth and normal maps, the previews."""
    views, ws, device = work.views, work.ws, inp.device
    W, H = work.grid
    depths = torch.zeros(len(views), H, W)
    confs = torch.zeros(len(views), H, W)
    imgs = torch.zeros(len(views), 3, H, W)
    for i, v in enumerate(views):
        d, c = ws.read_view(v.name)
        w, h = v.size
        depths[i, :h, :w] = torch.from_numpy(d)
        confs[i, :h, :w] = torch.from_numpy(c)
        imgs[i, :, :h, :w] = work.estimator.image(i)
    Ks = torch.tensor(np.stack([v.K for v in views]), device=device)
    Rs = torch.tensor(np.stack([v.R for v in views]), device=device)
    ts = torch.tensor(np.stack([v.t for v in views]), device=device)
    cloud = fuse_point_cloud(depths.to(device), Ks, Rs, ts, imgs, inp.plan.sources, inp.fusion,
                             confs.to(device) if cfg.min_confidence is not None else None)
    for i, v in enumerate(views):
        w, h = v.size
        geo = np.ascontiguousarray(cloud.fused_depths[i, :h, :w], np.float32)
        write_dense_map(ws.depth_map(v.name, "geometric"), geo)
        geo_normals = normals_from_depth(torch.from_numpy(geo), torch.tensor(v.K, dtype=torch.float32)).numpy()
        write_dense_map(ws.normal_map(v.name, "geometric"), geo_normals)
        if cfg.previews:
            write_depth_preview(ws.preview(v.name, "depth"), depths[i, :h, :w].numpy())  # read back above
            write_depth_preview(ws.preview(v.name, "geometric"), geo)
            write_confidence_preview(ws.preview(v.name, "confidence"), confs[i, :h, :w].numpy())
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    write_point_cloud(cfg.out, cloud.xyz, normals=cloud.normals, rgb=cloud.rgb)
    write_vis(cfg.out.with_name(cfg.out.name + ".vis"), cloud.visibility)
    return cloud
