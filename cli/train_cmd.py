"""``ibmvs train``: one training stage of IB-MVS (Sec. 4.1 of the paper) in a run folder.

``ibmvs train --stage 1|2|3 --data synthetic|PATH --out RUN_DIR [--init CKPT] [--resume] ...``
writes ``RUN_DIR/config.json``, ``metrics.jsonl``, ``last.pt`` and, when the stage's steps are
done, ``final.pt``; with ``--val-every``, ``best.pt`` (the best-validated weights; see
:mod:`ibmvs.train.loop`). With ``--resume`` the settings saved in
``RUN_DIR/config.json`` are used, and only the options given on the command line change them
(budget options such as ``--steps`` or ``--max-minutes`` may; stream settings may not).
"""
from __future__ import annotations

import json
from pathlib import Path

import click
from click.core import ParameterSource

from ibmvs import distributed
from ibmvs.errors import InputError
from ibmvs.train.config import LOSS_PIXELS, STAGE1_HYPOTHESES, TrainConfig
from ibmvs.train.loop import CONFIG, Trainer
from ibmvs.train.validation import format_validation


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: expected WxH such as 320x256, got {text!r}") from None
    return w, h


# option name -> TrainConfig field
_FIELDS = {
    "data": "data", "init": "init", "steps": "max_steps", "max_minutes": "max_minutes", "batch": "batch_size",
    "device": "device", "val_every": "validate_every", "ckpt_every": "checkpoint_every", "val_scenes": "val_scenes",
    "val_sources": "val_sources", "lr": "lr", "sources": "num_sources", "iterations": "iterations", "seed": "seed",
    "grad_clip": "grad_clip",
    "amp": "amp", "log_every": "log_every", "workers": "num_workers", "lr_schedule": "lr_schedule",
    "warmup": "warmup_steps", "scene_reuse": "scene_reuse", "hypotheses": "stage1_hypothesis",
    "wnet_only": "wnet_only", "loss_pixels": "loss_pixels", "grain": "synthetic_grain",
    "narrow": "synthetic_narrow", "finer": "synthetic_finer",
}


def _overrides(ctx: click.Context, params: dict, explicit_only: bool) -> dict:
    out = {}
    for opt, field in _FIELDS.items():
        value = params[opt]
        if value is None or (explicit_only and ctx.get_parameter_source(opt) != ParameterSource.COMMANDLINE):
            continue
        out[field] = str(value) if isinstance(value, Path) else value
    if params["size"] is not None and (not explicit_only or ctx.get_parameter_source("size") == ParameterSource.COMMANDLINE):
        out["width"], out["height"] = _size(params["size"])
    if params["features"] is not None and (not explicit_only or ctx.get_parameter_source("features") == ParameterSource.COMMANDLINE):
        try:
            out["model"] = {"features": [int(x) for x in params["features"].split(",")]}
        except ValueError:
            raise InputError(f"--features: expected three integers such as 32,16,8, got {params['features']!r}") from None
    if params["kinds"] is not None and (not explicit_only or ctx.get_parameter_source("kinds") == ParameterSource.COMMANDLINE):
        out["kinds"], out["kind_weights"] = _kinds(params["kinds"])
    return out


def _kinds(text: str) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """``"object,room"`` (equal shares) or ``"object:1,room:2"`` -> the kinds and their relative weights."""
    kinds, weights = [], []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        name, sep, weight = item.partition(":")
        try:
            w = float(weight) if sep else 1.0
        except ValueError:
            raise InputError(f"--kinds: expected KIND or KIND:WEIGHT such as room:2, got {item!r}") from None
        kinds.append(name.strip())
        weights.append(w)
    return tuple(kinds), tuple(weights)


def resolve_config(ctx: click.Context, params: dict) -> TrainConfig:
    """The stage's config: paper defaults + options, or (``--resume``) the saved one + given options."""
    stage, out = params["stage"], params["out"]
    saved_path = out / CONFIG
    if params["resume"] and saved_path.is_file():
        try:
            saved = json.loads(saved_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"{saved_path}: not a readable training config ({e})") from None
        if saved.get("stage") != stage:
            raise InputError(f"{saved_path}: the run folder holds stage {saved.get('stage')}, not stage {stage}")
        merged = {**saved, **{k: list(v) if isinstance(v, tuple) else v for k, v in _overrides(ctx, params, True).items()}}
        return TrainConfig.from_dict(merged)
    return TrainConfig.for_stage(stage, **_overrides(ctx, params, False))


@click.command("train")
@click.option("--stage", type=click.IntRange(1, 3), required=True, help="Training stage (Sec. 4.1): 1, 2 or 3.")
@click.option("--data", default=None, help="'synthetic' (default) or a dataset folder (DTU, BlendedMVS, COLMAP + gt/depth).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Run folder.")
@click.option("--init", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Initialise the weights from this checkpoint (e.g. the previous stage's final.pt).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR/last.pt (same step, same data stream).")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Total optimisation steps of the stage.")
@click.option("--max-minutes", type=click.FloatRange(min=0), default=None, help="Stop (resumably) after this many minutes.")
@click.option("--size", default=None, help="Training image size WxH (multiples of 16), default 320x256.")
@click.option("--batch", type=click.IntRange(min=1), default=None, help="Batch size (paper: 1).")
@click.option("--device", default=None, help="auto (default), cpu, cuda or cuda:N.")
@click.option("--val-every", type=click.IntRange(min=0), default=None, help="Validate every K steps (0: at the end only).")
@click.option("--ckpt-every", type=click.IntRange(min=1), default=None, help="Write last.pt every K steps.")
@click.option("--val-scenes", type=click.IntRange(min=0), default=None, help="Held-out synthetic scenes per kind.")
@click.option("--val-sources", type=click.IntRange(min=1), default=None,
              help="Source views S of the validation (default: --sources; 4 validates as inference runs).")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None, help="Learning rate (paper: 1e-4, 1e-4, 1e-5).")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default=None, help="Learning-rate schedule.")
@click.option("--warmup", type=click.IntRange(min=0), default=None,
              help="Linear learning-rate warm-up over the first K steps (default 0: none, the paper's).")
@click.option("--sources", type=click.IntRange(min=1), default=None, help="Source views S (paper: 1, 1, 4).")
@click.option("--iterations", type=click.IntRange(min=1), default=None, help="Iterations T of stages 2 and 3 (paper: 8).")
@click.option("--kinds", default=None, help="Synthetic scene kinds, e.g. object,room; KIND:WEIGHT sets their shares, e.g. object:1,room:2.")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed of the initialisation and the data stream.")
@click.option("--grad-clip", type=click.FloatRange(min=0), default=None, help="Clip the gradient norm (0: off).")
@click.option("--amp/--no-amp", default=None, help="bfloat16 autocast on CUDA (default on).")
@click.option("--log-every", type=click.IntRange(min=1), default=None, help="Write metrics every K steps.")
@click.option("--workers", type=click.IntRange(min=0), default=None, help="Loader processes for real datasets.")
@click.option("--scene-reuse", type=click.IntRange(min=1), default=None,
              help="Synthetic data: samples per rendered scene (default 1: a new scene every sample).")
@click.option("--hypotheses", type=click.Choice(STAGE1_HYPOTHESES), default=None,
              help="Stage 1 hypotheses (default constant, the paper's; near_gt/mixed: ours, see TrainConfig).")
@click.option("--wnet-only/--joint", default=None,
              help="Stage 3: train the W-Net alone, the D-Net frozen (refits the fusion to a D-Net trained further).")
@click.option("--loss-pixels", type=click.Choice(LOSS_PIXELS), default=None,
              help="Pixels each source's masks are trained on: valid (default, the paper's) or seen "
                   "(synthetic data: only those the source sees; ours, see TrainConfig).")
@click.option("--grain", type=click.FloatRange(0, 1), default=None,
              help="Synthetic data: share of the materials with a pixel-scale grain (default 0; ours, see TrainConfig).")
@click.option("--narrow", type=click.FloatRange(0, 1), default=None,
              help="Synthetic data: share of the samples with sources moved towards the reference by 0.2-1x "
                   "(default 0; ours, see TrainConfig).")
@click.option("--finer", type=click.FloatRange(0, 1), default=None,
              help="Synthetic data: share of the materials with 1.5-4x finer patterns (default 0; ours, see TrainConfig).")
@click.option("--features", default=None, help="FPN feature channels F0,F1,F2 of a fresh network (default 32,16,8).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.pass_context
def command(ctx, **params):
    """Train one stage of IB-MVS (synthetic scenes by default) with checkpoints and validation."""
    cfg = resolve_config(ctx, params)
    with distributed.session(cfg.device) as dist:  # under torchrun: DDP over the ranks, rank 0 writes
        trainer = Trainer(cfg, params["out"], resume=params["resume"], progress=not params["no_progress"],
                          log=lambda msg: click.echo(msg, err=True))
        result = trainer.run()
    if not dist.is_main:
        return
    click.echo(f"stage {cfg.stage}: {result['status']} at step {result['step']}/{cfg.max_steps}")
    if result["validation"]:
        click.echo(f"validation at step {result['validation_step']}: {format_validation(result['validation'])}")
    if result["final"]:
        click.echo(f"final model: {result['final']}")
