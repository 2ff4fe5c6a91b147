"""Quick depth accuracy of checkpoints on held-out synthetic validation scenes (CPU-sized).

    python benchmarks/validate_weights.py CKPT [CKPT ...] [--fusion mean|wnet] [--size WxH] [--trace]
        [--scenes N] [--first-seed S] [--device cpu|cuda] [--sharpen K] [--coarse-start ";2:3;2:4"]
        [--fine-end "none;2:3"] [--dtype float32|bfloat16]

Seeds 500-502 per kind (``--first-seed S --scenes N``: S .. S+N-1) lie in the validation range (0-999)
that training never uses. Each scene has 5 views at 128x96 (``--size``); view 0 is the reference, views 1-4 the sources
(S = 4), T = 8, depth range [0.95 min, 1.05 max] of the valid GT depths. The scenes are rendered once and
every checkpoint sees the same ones. Prints one JSON object per checkpoint, one per line (pixel-pooled per kind).
With ``--trace`` it adds, per kind and iteration, :func:`ibmvs.eval.decisions.decision_trace`
(share of right decisions and of pixels still within reach of their GT). ``--sharpen K`` is an
experiment, not an inference option: the update (Eq. 2) uses ``sigmoid(K logit(B))`` instead of the
masks ``B`` (``K = inf``: hard decisions, ``B > 0.5``); the W-Net still sees the entropy of ``B``.
``--coarse-start`` takes schedules separated by ``;`` (:mod:`ibmvs.model.coarse_start`, ``""`` = the
paper's algorithm) and prints one line per checkpoint and schedule, with the schedule in it (``"none"``
for the paper's; ``""`` in the records made before 2026-12-25); its
trace holds the full-size iterations only. ``--fine-end`` takes fine ends separated by ``;`` alike and runs each
with each schedule. ``--dtype bfloat16`` runs the network under bfloat16
autocast, as ``ibmvs reconstruct`` does on CUDA by default (float32, the default here, is what every
record of this script before 2026-12-25 used). All scenes are rendered on the CPU before the first network
loads. On the 16-core GPU machine two of these runs side by side had not loaded a network after 450 s (GPU memory
stayed at 0-4 MiB), where one alone rendered and scored 32 scenes per kind in 79 s: run them one at a time there.
"""
from __future__ import annotations

import json
import math

import click
import numpy as np
import torch

import ibmvs.ops

from ibmvs.data.synthetic import SynthConfig, generate_scene
from ibmvs.device import keep_freed_host_memory
from ibmvs.eval.decisions import decision_trace, pool_traces
from ibmvs.eval.depth import depth_metrics
from ibmvs.geometry import relative_pose
from ibmvs.errors import InputError
from ibmvs.model import ViewCameras, autocast, estimate_depth, load_model
from ibmvs.model.coarse_start import (FineEnd, Schedule, check_coarse_start, format_coarse_start, format_fine_end,
                                      parse_coarse_start, parse_fine_end, resolve_coarse_start, resolve_fine_end)

#: T of every validation run.
ITERATIONS = 8

FIRST_SEED = 500


@click.command()
@click.argument("checkpoints", nargs=-1, required=True)
@click.option("--fusion", type=click.Choice(["checkpoint", "mean", "wnet"]), default="checkpoint", show_default=True)
@click.option("--size", default="128x96", show_default=True, help="WIDTHxHEIGHT of the validation scenes.")
@click.option("--trace", is_flag=True, help="Also report the decisions of every iteration against the GT.")
@click.option("--scenes", type=click.IntRange(1, 500), default=3, show_default=True, help="Scenes per kind.")
@click.option("--first-seed", type=click.IntRange(0, 999), default=FIRST_SEED, show_default=True,
              help="Seed of the first scene (the validation range is 0-999).")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda or cuda:N.")
@click.option("--sharpen", type=float, default=None, help="Experiment: masks in the update sharpened by this factor.")
@click.option("--coarse-start", "coarse_starts", default=None,
              help="Schedules FACTOR:N[,...] separated by ';', each run ('' or none = the paper's algorithm, "
                   "auto = reconstruct's default for --size).")
@click.option("--fine-end", "fine_ends", default=None,
              help="Fine ends FACTOR:N separated by ';', each run with each schedule ('' or none = none, "
                   "auto = reconstruct's default for --size).")
@click.option("--dtype", type=click.Choice(["float32", "bfloat16"]), default="float32", show_default=True,
              help="bfloat16: the network under autocast, as reconstruct on CUDA.")
def main(checkpoints, fusion, size, trace, scenes, first_seed, device, sharpen, coarse_starts, fine_ends, dtype):
    if first_seed + scenes > 1000:
        raise click.UsageError(f"--first-seed {first_seed} --scenes {scenes} leaves the validation seeds 0-999")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise click.UsageError("--device: CUDA is not available")
    if device == "cpu":
        torch.set_num_threads(1)  # as every CPU record of this script was made
    width, height = (int(x) for x in size.lower().split("x"))
    try:
        schedules = [resolve_coarse_start(parse_coarse_start(text), width, height, ITERATIONS)
                     for text in (coarse_starts or "").split(";")]
        ends = [resolve_fine_end(parse_fine_end(text), width, height, ITERATIONS) for text in (fine_ends or "").split(";")]
        for schedule in schedules:
            for end in ends:
                check_coarse_start(schedule, ITERATIONS, end)
    except InputError as e:
        raise click.UsageError(str(e))
    if sharpen is not None:
        sharpen_update_masks(sharpen)
    keep_freed_host_memory()  # as the ibmvs command: CPU inference reuses freed buffers
    seeds = range(first_seed, first_seed + scenes)
    rendered = {kind: [generate_scene(SynthConfig(kind=kind, num_views=5, width=width, height=height, seed=seed))
                       for seed in seeds] for kind in ("object", "room")}
    setting = (f"seeds {seeds[0]}-{seeds[-1]} per kind (validation range), {width}x{height}, reference view 0, "
               "S=4 (views 1-4), T=8, GT depth range [0.95 min, 1.05 max]"
               + ("" if sharpen is None else f"; update masks sharpened, K = {sharpen}")
               + f"; {dtype}{' autocast' if dtype == 'bfloat16' else ''}, backend {ibmvs.ops.resolved_backend()}")
    for checkpoint in checkpoints:
        model = load_model(checkpoint, device)
        if fusion != "checkpoint":
            model.cfg.fusion = fusion
        for schedule, end in ((schedule, end) for schedule in schedules for end in ends):
            result = {"checkpoint": checkpoint}
            if coarse_starts is not None:
                result["coarse_start"] = format_coarse_start(schedule)
            if fine_ends is not None:
                result["fine_end"] = format_fine_end(end)
            for kind, kind_scenes in rendered.items():
                with autocast(torch.device(device), dtype):
                    result[kind] = evaluate(model, kind_scenes, trace, device, schedule, end)
            result["setting"] = setting
            click.echo(json.dumps(result))


def evaluate(model, scenes, trace: bool, device, coarse_start: Schedule = (), fine_end: FineEnd = ()) -> dict:
    """Pixel-pooled depth metrics (and, with ``trace``, the pooled decision trace) of ``model`` on ``scenes``,
    with each scene's share under 1 %."""
    preds, gts, traces = [], [], []
    for sc in scenes:
        R, t = relative_pose(sc.R[0].double(), sc.t[0].double(), sc.R[1:].double(), sc.t[1:].double())
        cams = ViewCameras(sc.K[:1], sc.K[1:][None], R[None].float(), t[None].float()).to(device)
        d_min, d_max = sc.depth_ranges[0]
        out = estimate_depth(model, sc.images[:1].to(device), sc.images[1:][None].to(device), cams,
                             d_min[None].to(device), d_max[None].to(device), ITERATIONS, return_history=trace,
                             coarse_start=coarse_start, fine_end=fine_end)
        if trace:
            traces.append(decision_trace(out.history, sc.depths[0].to(device), float(d_min), float(d_max),
                                         model.cfg.fusion))
        preds.append(out.depth[0, 0].float().cpu().numpy().ravel())
        gts.append(sc.depths[0].numpy().ravel())
    m = depth_metrics(np.concatenate(preds)[None], np.concatenate(gts)[None])
    result = {"under_1": m["under"]["1%"], "under_2": m["under"]["2%"], "under_5": m["under"]["5%"],
              "abs_rel": m["abs_rel"],
              "under_1_per_scene": [round(depth_metrics(p[None], g[None])["under"]["1%"], 5) for p, g in zip(preds, gts)]}
    if trace:
        result["trace"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                           for r in pool_traces(traces)]
    return result


def sharpen_update_masks(k: float) -> None:
    """Make :func:`ibmvs.ops.hypothesis_update` (as the network calls it) use sharpened masks."""
    update = ibmvs.ops.hypothesis_update

    def sharpened(inv_depth, masks, weights_logit, step, *args, **kwargs):
        m = masks.to(torch.promote_types(masks.dtype, torch.float32))
        b = (m > 0.5).float() if math.isinf(k) else torch.sigmoid(k * torch.logit(m, eps=1e-6))
        return update(inv_depth, b.to(masks.dtype), weights_logit, step, *args, **kwargs)

    ibmvs.ops.hypothesis_update = sharpened


if __name__ == "__main__":
    main()
