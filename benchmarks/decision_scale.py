"""At what scale can the binary decisions be made? A diagnostic of one synthetic training sample.

    python benchmarks/decision_scale.py [--weights CKPT] [--kind object] [--seed 12345] [--size 160x128]
                                        [--fit-steps 300] [--json OUT]

For one sample (reference + one source, as stage 2 trains):

- ``step_px``, per iteration ``t`` of T = 8: the median length, on the source image, of the
  hypothesis step ``|R| / 2^(t+1)`` (the move of Eq. 2): the displacement the decision of
  iteration ``t`` is about;
- ``one_percent_px``: the median displacement on the source of a 1 % inverse-depth error at the
  GT, the scale the "under 1 %" share asks the decisions to resolve;
- ``oracle_zncc``: where a classical matcher finds the match. For every valid pixel, the 7x7 grey
  NCC (:func:`ibmvs.baselines.windowed_ncc`) of reference and source at 49 candidates 0.25 px
  apart along the epipolar line, within +-6 px of the GT match; the share of pixels whose best
  candidate lies within 0.5 / 1 / 2 px of the GT match, a measure of how much the images say;
- ``network``: depth accuracy and, per iteration, :func:`ibmvs.eval.decisions.decision_trace`
  (``right``, ``in_reach``) of the network on the sample.

``--fit-steps N``: then trains stage 2 (Sec. 4.1: T = 8, the loss over the iterations, no
back-propagation across them) on this one sample alone, from the weights, batch 2, lr 1e-4, and
reports ``network`` again every 50 steps: which decisions the network can fit when nothing has
to generalise. CPU, float32.
"""
from __future__ import annotations

import json
import time

import click
import torch
import torch.nn.functional as F

from ibmvs.baselines.plane_sweep import to_grey, windowed_ncc
from ibmvs.data.datasets import synthetic_sample
from ibmvs.eval.decisions import decision_trace
from ibmvs.eval.depth import depth_metrics
from ibmvs.geometry import epipolar_sample_points, to_grid_coords
from ibmvs.model import ViewCameras, estimate_depth, load_model
from ibmvs.model.checkpoint import DEFAULT_WEIGHTS
from ibmvs.train.config import TrainConfig
from ibmvs.train.loop import Trainer

T = 8


class OneSample(torch.utils.data.Dataset):
    """The same sample at every index (an 'infinite' dataset, as the synthetic one)."""

    infinite = True

    def __init__(self, sample: dict):
        self.sample = sample

    def __len__(self) -> int:
        return 2**40

    def __getitem__(self, index: int) -> dict:
        return self.sample

    def set_epoch(self, epoch: int) -> None:
        """No-op."""


def source_points(sample: dict, inv_depth: torch.Tensor, offsets=(0.0,)) -> torch.Tensor:
    """``[H, W, K, 2]`` source pixels of the reference pixels at ``inv_depth [H, W]``, each moved
    by ``offsets`` px along its epipolar line (towards increasing depth), float64."""
    K_inv = torch.linalg.inv(sample["ref_K"].double())[None]
    src_cam = [sample[k].double() for k in ("src_K", "rel_R", "rel_t")]
    points, _ = epipolar_sample_points(inv_depth.double()[None, None], K_inv, *src_cam, offsets=offsets)
    return points[0]


def oracle_shares(sample: dict, gt_inv: torch.Tensor, valid: torch.Tensor) -> dict:
    """Share of valid pixels whose best 7x7 NCC along the epipolar line (+-6 px around the GT match,
    0.25 px apart) lies within 0.5 / 1 / 2 px of the GT match."""
    offsets = tuple(0.25 * k for k in range(-24, 25))
    ref = to_grey(sample["ref_image"])[None]  # [1, 1, H, W]
    src = to_grey(sample["src_images"][0])[None]  # [1, 1, Hs, Ws]
    grid = to_grid_coords(source_points(sample, gt_inv, offsets), *src.shape[-2:]).permute(2, 0, 1, 3)
    warped = F.grid_sample(src.expand(len(offsets), -1, -1, -1), grid.float(), padding_mode="border",
                           align_corners=False)  # [K, 1, H, W]
    best = torch.tensor(offsets)[windowed_ncc(ref, warped, 7)[:, 0].argmax(0)][valid].abs()
    return {f"within_{d}px": round(float((best <= d).double().mean()), 4) for d in (0.5, 1, 2)}


def trace(model, sample: dict) -> dict:
    """Depth accuracy and the per-iteration decisions of ``model`` on ``sample`` (S = 1, T = 8)."""
    was_training = model.training
    model.eval()
    s = sample
    cams = ViewCameras(s["ref_K"][None], s["src_K"][None], s["rel_R"][None], s["rel_t"][None])
    with torch.no_grad():
        out = estimate_depth(model, s["ref_image"][None], s["src_images"][None], cams, s["depth_min"][None],
                             s["depth_max"][None], T, return_history=True)
    gt = s["ref_depth"]
    rows = decision_trace(out.history, gt, float(s["depth_min"]), float(s["depth_max"]), model.cfg.fusion)
    m = depth_metrics(out.depth[0, 0].numpy(), gt.numpy())
    model.train(was_training)
    return {"under_1": round(m["under"]["1%"], 4), "under_5": round(m["under"]["5%"], 4), "abs_rel": round(m["abs_rel"], 4),
            "right": [round(r["fused_correct"], 3) for r in rows], "in_reach": [round(r["in_reach"], 3) for r in rows]}


@click.command()
@click.option("--weights", default=None, help="Checkpoint (default: the shipped weights).")
@click.option("--kind", type=click.Choice(["object", "room"]), default="object", show_default=True)
@click.option("--seed", type=int, default=12345, show_default=True, help="Scene seed (not a training seed).")
@click.option("--size", default="160x128", show_default=True, help="WIDTHxHEIGHT (multiples of 16).")
@click.option("--fit-steps", type=int, default=0, show_default=True, help="Stage-2 steps on this one sample.")
@click.option("--run-dir", default="/tmp/ibmvs_decision_scale", show_default=True, help="Run folder of the fit.")
@click.option("--json", "json_out", default=None, help="Also write the result here.")
def main(weights, kind, seed, size, fit_steps, run_dir, json_out):
    width, height = (int(x) for x in size.lower().split("x"))
    weights = weights or str(DEFAULT_WEIGHTS)
    sample = synthetic_sample(kind, seed, 1, width, height)
    gt = sample["ref_depth"].double()
    valid = gt > 0
    gt_inv = torch.where(valid, 1 / gt.clamp_min(1e-12), torch.ones_like(gt))
    lo, hi = float(sample["depth_min"]), float(sample["depth_max"])

    def shift_px(inv_a, inv_b):  # median distance on the source between the projections at two inverse depths
        return float((source_points(sample, inv_a) - source_points(sample, inv_b)).norm(dim=-1)[..., 0][valid].median())

    full = shift_px(torch.full_like(gt, 1 / lo), torch.full_like(gt, 1 / hi))
    result = {"setting": f"{kind} seed {seed}, {width}x{height}, one source, T={T}, CPU float32",
              "weights": weights, "depth_range": [lo, hi], "range_px_median": round(full, 2),
              "one_percent_px": round(shift_px(gt_inv * 1.01, gt_inv), 3),
              "step_px": [round(full / 2 ** (t + 1), 3) for t in range(T)],
              "oracle_zncc": oracle_shares(sample, gt_inv, valid)}
    click.echo(json.dumps({k: result[k] for k in ("setting", "range_px_median", "one_percent_px", "step_px", "oracle_zncc")}))
    model = load_model(weights)
    result["network"] = trace(model, sample)
    click.echo("network " + json.dumps(result["network"]))
    if fit_steps > 0:
        cfg = TrainConfig.for_stage(2, device="cpu", width=width, height=height, batch_size=2, lr=1e-4,
                                    max_steps=fit_steps, init=weights, val_scenes=0, log_every=10,
                                    checkpoint_every=10**6, grad_clip=1.0, lr_schedule="constant")
        trainer = Trainer(cfg, run_dir, progress=False, dataset=OneSample(sample), log=lambda msg: None)
        result["fit"], t0 = [], time.monotonic()
        while trainer.step < fit_steps:
            trainer.run(stop_at=min(fit_steps, trainer.step + 50))
            row = {"step": trainer.step, "seconds": round(time.monotonic() - t0), **trace(trainer.model, sample)}
            result["fit"].append(row)
            click.echo("fit " + json.dumps(row))
    if json_out:
        with open(json_out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
