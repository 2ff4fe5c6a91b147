"""A resumable training recipe from scratch: stages 1, 2, 3 on synthetic scenes, one GPU.

(The shipped weights were not trained with it: they come from ``benchmarks/gpu_session.sh``'s
``train`` job, continuing earlier weights; ``ibmvs/weights/ibmvs_default.json`` records how.)

``python -m ibmvs.train.recipe --out DIR --minutes M`` trains for at most ``M`` minutes and can be
called again and again (e.g. in separate 10-minute commands): each call continues the first
unfinished stage from its ``last.pt`` (same step, same data stream), starts the next stage from
the previous stage's ``final.pt`` when one is done, and stops when the time is up. When all
stages are done it writes ``DIR/final.pt`` (the weights) and ``DIR/training.json`` (how they were
trained: stages, steps, seeds, image sizes, final validation, device and wall time per stage).

Layout: ``DIR/stage1``, ``DIR/stage2``, ``DIR/stage3`` are ordinary ``ibmvs train`` run folders.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import click
import torch

from ibmvs.errors import IbmvsError
from ibmvs.io.atomic import atomic_write_text
from ibmvs.model.checkpoint import read_checkpoint
from ibmvs.train.config import TrainConfig
from ibmvs.train.loop import FINAL, LAST, Trainer

#: Seconds kept free at the end of a call for the final validation and checkpoint of a stage.
RESERVE_S = 45.0


@dataclass
class RecipeStage:
    """One stage of the recipe: its number and the :class:`TrainConfig` fields it sets."""

    stage: int
    settings: dict = field(default_factory=dict)

    def config(self, **extra) -> TrainConfig:
        return TrainConfig.for_stage(self.stage, **{**self.settings, **extra})


#: The default recipe, aimed at about 15 minutes on one H100: stage 1 about 6,
#: stage 2 about 5, stage 3 about 3 minutes, plus validation. The step counts were set before any
#: GPU timing; measured since, at these batch sizes and 320x256 on an H200 (benchmarks/README.md,
#: "Training throughput"): stage 1 0.154, stage 2 0.23, stage 3 0.127 s per step, i.e. about 4.6,
#: 3.1 and 1.1 minutes. Continuing trained weights, stage 2 gave the accuracy and short stage-3 runs
#: lost it (``ibmvs/weights/ibmvs_default.json``); the progress bar's ETA of a first call shows the
#: real rate; adjust ``max_steps`` before a stage starts (with the cosine schedule a started
#: stage refuses to resume with another ``max_steps``).
#: Batches of 4 (2 in stage 3, with S = 4) instead of the paper's 1 keep the GPU busy; the
#: learning rates are the paper's scaled with the batch, and the short budget replaces the
#: paper's long constant-rate schedule by a cosine decay per stage.
DEFAULT_RECIPE = (
    RecipeStage(1, dict(max_steps=1800, width=320, height=256, batch_size=4, lr=4e-4, lr_schedule="cosine",
                        grad_clip=1.0, seed=1, checkpoint_every=200, log_every=25, val_scenes=4)),
    RecipeStage(2, dict(max_steps=800, width=320, height=256, batch_size=4, lr=2e-4, lr_schedule="cosine",
                        grad_clip=1.0, seed=2, checkpoint_every=100, log_every=25, val_scenes=4)),
    RecipeStage(3, dict(max_steps=500, width=320, height=256, batch_size=2, lr=5e-5, lr_schedule="cosine",
                        grad_clip=1.0, seed=3, checkpoint_every=100, log_every=25, val_scenes=4)),
)


def _device_name(device: str) -> str:
    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        return torch.cuda.get_device_name(torch.device("cuda" if device == "auto" else device))
    return "cpu"


def run_recipe(out, minutes: float, device: str = "auto", recipe=DEFAULT_RECIPE, log=None, **overrides) -> dict:
    """Continue the recipe in ``out`` for at most ``minutes`` minutes.

    Args:
        out: the recipe folder.
        minutes: wall-clock budget of this call.
        device: ``auto``, ``cpu`` or ``cuda[:N]``.
        recipe: the stages (default :data:`DEFAULT_RECIPE`).
        log: one-line message sink (default stderr).
        **overrides: :class:`TrainConfig` fields applied to every stage (e.g. tiny settings in tests).
    Returns:
        ``{"status": "done" | "paused", "stage": the current stage, "step": its step}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.monotonic()
    init = None
    for rs in recipe:
        run_dir = out / f"stage{rs.stage}"
        if (run_dir / FINAL).is_file():
            init = str(run_dir / FINAL)
            continue
        left = minutes * 60.0 - (time.monotonic() - t0) - RESERVE_S
        if left <= 0:
            return {"status": "paused", "stage": rs.stage, "step": _step(run_dir)}
        cfg = rs.config(device=device, init=init, max_minutes=left / 60.0, **overrides)
        result = Trainer(cfg, run_dir, resume=True, log=log).run()
        if result["status"] != "done":
            return {"status": "paused", "stage": rs.stage, "step": result["step"]}
        init = result["final"]
    shutil.copyfile(init, out / FINAL)
    record = training_record(out, recipe, device)
    atomic_write_text(out / "training.json", json.dumps(record, indent=2) + "\n")
    log(f"recipe done: {out / FINAL}")
    return {"status": "done", "stage": recipe[-1].stage, "step": record["stages"][-1]["steps"]}


def _step(run_dir: Path) -> int:
    return int(read_checkpoint(run_dir / LAST)["step"]) if (run_dir / LAST).is_file() else 0


def training_record(out: Path, recipe=DEFAULT_RECIPE, device: str = "auto") -> dict:
    """What ``training.json`` holds: per stage its settings, steps, seconds and final validation."""
    stages = []
    for rs in recipe:
        payload = read_checkpoint(out / f"stage{rs.stage}" / FINAL)
        cfg = payload["train_config"]
        stages.append({
            "stage": rs.stage, "steps": int(payload["step"]), "train_seconds": round(float(payload["elapsed"]), 1),
            "data": cfg["data"], "kinds": cfg["kinds"], "kind_weights": cfg["kind_weights"], "seed": cfg["seed"],
            "size": [cfg["width"], cfg["height"]], "batch_size": cfg["batch_size"], "num_sources": cfg["num_sources"],
            "iterations": cfg["iterations"], "lr": cfg["lr"], "lr_schedule": cfg["lr_schedule"],
            "grad_clip": cfg["grad_clip"], "validation": payload.get("validation"),
            "validation_step": payload.get("validation_step"),
        })
    return {
        "recipe": "ibmvs.train.recipe.DEFAULT_RECIPE" if recipe is DEFAULT_RECIPE else "custom",
        "stages": stages,
        "train_seconds_total": round(sum(s["train_seconds"] for s in stages), 1),
        "device": _device_name(device),
        "torch": torch.__version__,
        "synthetic_training_seeds": "10^6 + seed * 10^9 + sample index (ibmvs.data.datasets.synthetic_seed)",
        "validation_seeds": "0 .. val_scenes - 1 per kind (never used for training)",
    }


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Recipe folder.")
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), required=True, help="Budget of this call.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda[:N].")
def main(out, minutes, device):
    """Train (or continue training) the default IB-MVS weights on synthetic scenes."""
    try:
        result = run_recipe(out, minutes, device)
    except IbmvsError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    click.echo(json.dumps(result))


if __name__ == "__main__":
    main()
