"""Experiment: the first iterations on downscaled images, the rest at full size.

    PYTHONPATH=. python benchmarks/coarse_start.py [CKPT] [--size 640x480] [--schedules ";2:1;2:3;4:1,2:3"]
        [--scenes 3] [--first-seed 500] [--iterations 8] [--device cpu]

At 640x480 the shipped weights' first decisions put more room pixels out of reach than at 320x240,
and their late decisions are better at 640x480 (benchmarks/README.md). This measures whether a search
that begins on downscaled images (area-averaged, intrinsics scaled alike) and goes on at full size
from the bilinearly upsampled hypothesis does better (:mod:`ibmvs.model.coarse_start`). A schedule
``"2:3"`` runs iterations 0-2 at half size and 3 .. T-1 at full size; ``"4:1,2:3"`` runs one at quarter size first; ``""`` is the plain algorithm.
Scenes, sources, depth ranges and metrics are those of ``validate_weights.py`` (seeds 500-502 per
kind, S = 4, T = 8, W-Net fusion). Prints one JSON object per schedule.
"""
from __future__ import annotations

import json

import click
import numpy as np
import torch

from ibmvs.data.synthetic import SynthConfig, generate_scene
from ibmvs.device import keep_freed_host_memory
from ibmvs.errors import InputError
from ibmvs.eval.depth import depth_metrics
from ibmvs.geometry import relative_pose
from ibmvs.model import ViewCameras, estimate_depth, load_model
from ibmvs.model.coarse_start import parse_coarse_start

DEFAULT_WEIGHTS = "ibmvs/weights/ibmvs_default.pt"


@click.command()
@click.argument("checkpoint", default=DEFAULT_WEIGHTS)
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT of the validation scenes.")
@click.option("--schedules", default=";2:1;2:2;2:3;2:4", show_default=True,
              help="Semicolon-separated schedules, each FACTOR:ITERATIONS[,...] ('' = the plain algorithm).")
@click.option("--scenes", type=click.IntRange(1, 500), default=3, show_default=True, help="Scenes per kind.")
@click.option("--first-seed", type=click.IntRange(0, 999), default=500, show_default=True)
@click.option("--iterations", type=click.IntRange(1, 16), default=8, show_default=True, help="T.")
@click.option("--device", default="cpu", show_default=True)
def main(checkpoint, size, schedules, scenes, first_seed, iterations, device):
    if device == "cpu":
        torch.set_num_threads(1)
    keep_freed_host_memory()
    width, height = (int(x) for x in size.lower().split("x"))
    try:
        plans = [(text, parse_coarse_start(text)) for text in schedules.split(";")]
    except InputError as e:
        raise click.UsageError(str(e).replace("--coarse-start", "--schedules"))
    if any(sum(n for _, n in plan) >= iterations for _, plan in plans):
        raise click.UsageError(f"--schedules: more iterations than T = {iterations}")
    model = load_model(checkpoint, device)
    model.cfg.fusion = "wnet"
    seeds = range(first_seed, first_seed + scenes)
    rendered = {kind: [generate_scene(SynthConfig(kind=kind, num_views=5, width=width, height=height, seed=seed))
                       for seed in seeds] for kind in ("object", "room")}
    for text, plan in plans:
        result = {"schedule": text, "checkpoint": checkpoint}
        for kind, kind_scenes in rendered.items():
            preds, gts, per_scene = [], [], []
            for sc in kind_scenes:
                R, t = relative_pose(sc.R[0].double(), sc.t[0].double(), sc.R[1:].double(), sc.t[1:].double())
                cams = ViewCameras(sc.K[:1], sc.K[1:][None], R[None].float(), t[None].float()).to(device)
                d_min, d_max = sc.depth_ranges[0]
                depth = estimate_depth(model, sc.images[:1].to(device), sc.images[1:][None].to(device), cams,
                                       d_min[None].to(device), d_max[None].to(device), iterations,
                                       coarse_start=plan).depth
                preds.append(depth[0, 0].float().cpu().numpy().ravel())
                gts.append(sc.depths[0].numpy().ravel())
                per_scene.append(round(depth_metrics(preds[-1][None], gts[-1][None])["under"]["1%"], 5))
            m = depth_metrics(np.concatenate(preds)[None], np.concatenate(gts)[None])
            result[kind] = {"under_1": m["under"]["1%"], "under_2": m["under"]["2%"], "under_5": m["under"]["5%"],
                            "abs_rel": m["abs_rel"], "under_1_per_scene": per_scene}
        result["setting"] = (f"seeds {seeds[0]}-{seeds[-1]} per kind, {width}x{height}, reference view 0, S=4, "
                             f"T={iterations}, W-Net fusion, schedule {text!r} (FACTOR:ITERATIONS on downscaled images first)")
        click.echo(json.dumps(result), nl=True)


if __name__ == "__main__":
    main()
