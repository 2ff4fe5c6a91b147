"""Quick depth accuracy of a checkpoint on held-out synthetic validation scenes (CPU-sized).

    python benchmarks/validate_weights.py CKPT [--fusion mean|wnet] [--size WxH] [--trace] [--sharpen K]

Seeds 500-502 per kind lie in the validation range (0-999) that training never uses. Each scene
has 5 views at 128x96 (``--size``); view 0 is the reference, views 1-4 the sources (S = 4), T = 8, depth range
[0.95 min, 1.05 max] of the valid GT depths. Prints one JSON object (pixel-pooled per kind).
With ``--trace`` it adds, per kind and iteration, :func:`ibmvs.eval.decisions.decision_trace`
(share of right decisions and of pixels still within reach of their GT). ``--sharpen K`` is an
experiment, not an inference option: the update (Eq. 2) uses ``sigmoid(K logit(B))`` instead of the
masks ``B`` (``K = inf``: hard decisions, ``B > 0.5``); the W-Net still sees the entropy of ``B``.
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
from ibmvs.model import ViewCameras, estimate_depth, load_model

SEEDS = (500, 501, 502)


@click.command()
@click.argument("checkpoint")
@click.option("--fusion", type=click.Choice(["checkpoint", "mean", "wnet"]), default="checkpoint", show_default=True)
@click.option("--size", default="128x96", show_default=True, help="WIDTHxHEIGHT of the validation scenes.")
@click.option("--trace", is_flag=True, help="Also report the decisions of every iteration against the GT.")
@click.option("--sharpen", type=float, default=None, help="Experiment: masks in the update sharpened by this factor.")
def main(checkpoint, fusion, size, trace, sharpen):
    torch.set_num_threads(1)
    if sharpen is not None:
        sharpen_update_masks(sharpen)
    keep_freed_host_memory()  # as the ibmvs command: CPU inference reuses freed buffers
    width, height = (int(x) for x in size.lower().split("x"))
    model = load_model(checkpoint)
    if fusion != "checkpoint":
        model.cfg.fusion = fusion
    result = {}
    for kind in ("object", "room"):
        preds, gts, traces = [], [], []
        for seed in SEEDS:
            sc = generate_scene(SynthConfig(kind=kind, num_views=5, width=width, height=height, seed=seed))
            R, t = relative_pose(sc.R[0].double(), sc.t[0].double(), sc.R[1:].double(), sc.t[1:].double())
            cams = ViewCameras(sc.K[:1], sc.K[1:][None], R[None].float(), t[None].float())
            d_min, d_max = sc.depth_ranges[0]
            out = estimate_depth(model, sc.images[:1], sc.images[1:][None], cams, d_min[None], d_max[None], 8,
                                 return_history=trace)
            if trace:
                traces.append(decision_trace(out.history, sc.depths[0], float(d_min), float(d_max), model.cfg.fusion))
            preds.append(out.depth[0, 0].numpy().ravel())
            gts.append(sc.depths[0].numpy().ravel())
        m = depth_metrics(np.concatenate(preds)[None], np.concatenate(gts)[None])
        result[kind] = {"under_1": m["under"]["1%"], "under_2": m["under"]["2%"], "under_5": m["under"]["5%"],
                        "abs_rel": m["abs_rel"]}
        if trace:
            result[kind]["trace"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                                     for r in pool_traces(traces)]
    result["setting"] = (f"seeds {SEEDS[0]}-{SEEDS[-1]} per kind (validation range), {width}x{height}, reference view 0, "
                         "S=4 (views 1-4), T=8, GT depth range [0.95 min, 1.05 max]"
                         + ("" if sharpen is None else f"; update masks sharpened, K = {sharpen}"))
    click.echo(json.dumps(result))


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
