"""The training loop: model and optimizer construction, the data stream, one step, the run.

The pieces are separate so that a distributed driver can wrap them: :func:`build_model`,
:func:`build_optimizer`, :func:`build_dataset`, :class:`BatchStream` (which batch is used at
which step) and :meth:`Trainer.train_step` (one optimisation step on one batch through
``Trainer.module``, a :class:`ibmvs.train.stages.TrainingStep` that can be replaced by its
``DistributedDataParallel`` wrapper).

Reproducibility. Step ``k`` uses the batch :meth:`BatchStream.batch` ``(k)`` and the random
draws of :func:`step_generator` ``(seed, k)``; model, optimizer and RNG states are saved in
``last.pt``. A resumed run therefore continues the same data stream from the same step and, on
the CPU, ends with exactly the parameters of an uninterrupted run.

Distributed (``torchrun``, see :mod:`ibmvs.distributed`): ``Trainer.module`` is wrapped in
``DistributedDataParallel``; rank ``k`` of ``N`` takes the ``k``-th contiguous slice of each
step's global batch (``batch_size / N`` samples), so that ``N`` ranks compute the step of one
process with the whole batch (gradients and logged numbers are averaged over the ranks). Only
rank 0 writes files and logs; every rank reads ``last.pt`` on resume.

Run folder: ``config.json`` (the resolved :class:`TrainConfig`), ``metrics.jsonl`` (one JSON
object per line: ``{"type": "train", "step", "loss", "levels", "lr", "time", ...}`` and
``{"type": "val", "step", "<kind>": {...}}``), ``last.pt`` (resumable checkpoint) and, once
``max_steps`` are done, ``final.pt`` (a normal checkpoint for :func:`ibmvs.model.load_model`).
With validation during the run (``validate_every``), ``best.pt`` holds the weights that scored
best so far (:func:`ibmvs.train.validation.validation_score`, the mean share under 1 %); a run
initialised from a checkpoint (``init``) validates it first, so ``best.pt`` is never worse on
the validation scenes than where the run started. A run resumed with other validation settings
(:attr:`TrainConfig.validation_setting`) does not compare against ``best.pt``'s score: its next
validation replaces it. A fresh (not resumed) run in the folder of an earlier one first removes
that run's ``best.pt``, ``final.pt`` and ``metrics.jsonl`` when it starts (:meth:`Trainer.run`).
"""
from __future__ import annotations

import json
import math
import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

import torch

from ibmvs import distributed
from ibmvs.device import resolve_device
from ibmvs.data.datasets import SyntheticDataset, collate, mix_seed, open_dataset
from ibmvs.errors import InputError
from ibmvs.io import strict_json
from ibmvs.io.atomic import atomic_write_text
from ibmvs.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from ibmvs.model.config import ModelConfig
from ibmvs.model.network import IBMVS
from ibmvs.train.config import TrainConfig
from ibmvs.train.stages import TrainingStep, trainable_parameters
from ibmvs.train.validation import format_validation, validate, validation_scenes, validation_score

LAST, FINAL, BEST, CONFIG, METRICS = "last.pt", "final.pt", "best.pt", "config.json", "metrics.jsonl"


# ------------------------------------------------------------------------------------ pieces
def build_model(cfg: TrainConfig) -> IBMVS:
    """A fresh network (initialised from ``cfg.seed``) or the weights of ``cfg.init``, in train mode.

    Stage 3 trains the W-Net for ``cfg.fusion``, so the network it produces infers with that
    fusion, whatever the initial checkpoint said (e.g. ``mean`` after stage 2).
    """
    if cfg.init:
        model = load_model(cfg.init)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = IBMVS(ModelConfig.from_dict(dict(cfg.model)))
    if cfg.stage == 3:
        model.cfg.fusion = cfg.fusion
    return model.train()


def build_optimizer(params, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam with the stage's learning rate (the paper's optimiser)."""
    return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.adam_betas))


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Learning rate of step ``step`` (0-based): constant, or cosine from ``lr`` to ``lr / 100``,
    times the linear warm-up factor ``min(1, (step + 1) / warmup_steps)``."""
    warmup = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps > 0 else 1.0
    if cfg.lr_schedule == "constant":
        return cfg.lr * warmup
    frac = min(step / max(cfg.max_steps, 1), 1.0)
    return cfg.lr * warmup * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def build_dataset(cfg: TrainConfig, device: torch.device):
    """The training dataset of ``cfg.data`` (synthetic: rendered on ``device``)."""
    if cfg.data == "synthetic":
        return SyntheticDataset(cfg.kinds, cfg.num_sources, cfg.width, cfg.height, cfg.seed, cfg.kind_weights, device,
                                reuse=cfg.scene_reuse, pool=cfg.scene_pool, src_depths=cfg.loss_pixels == "seen",
                                grain=cfg.synthetic_grain, narrow=cfg.synthetic_narrow, finer=cfg.synthetic_finer)
    return open_dataset(cfg.data, num_src=cfg.num_sources, src_pool=cfg.src_pool, width=cfg.width,
                        height=cfg.height, seed=cfg.seed)


def step_generator(seed: int, step: int) -> torch.Generator:
    """The CPU generator of the random draws of step ``step`` (hypotheses, sources, ``t``)."""
    return torch.Generator().manual_seed(mix_seed(seed, step, 7))


class BatchStream:
    """Which samples form the batch of each step.

    Infinite (synthetic) datasets are read in order: step ``k`` uses samples ``k B .. k B + B - 1``.
    Finite datasets are read in a random order per epoch (``seed``, epoch), dropping the last
    incomplete batch, and get :meth:`set_epoch` before each epoch.

    With ``world_size`` ranks, ``B`` is the global batch and rank ``rank`` loads only its slice
    :meth:`local_indices` (``B / world_size`` samples).
    """

    def __init__(self, dataset, batch_size: int, seed: int, device: torch.device, num_workers: int = 0,
                 rank: int = 0, world_size: int = 1):
        self.dataset, self.batch_size, self.seed, self.device = dataset, batch_size, seed, device
        self.num_workers = num_workers
        if batch_size % world_size:
            raise InputError(f"--batch {batch_size} is not divisible by the {world_size} ranks of the run")
        self.rank, self.world_size, self.local_batch = rank, world_size, batch_size // world_size
        self.infinite = bool(getattr(dataset, "infinite", False))
        if not self.infinite:
            self.steps_per_epoch = len(dataset) // batch_size
            if self.steps_per_epoch < 1:
                raise InputError(f"the dataset holds {len(dataset)} samples, fewer than the batch size {batch_size}")

    def indices(self, step: int) -> tuple[int, list[int]]:
        """``(epoch, sample indices)`` of step ``step``."""
        B = self.batch_size
        if self.infinite:
            return 0, list(range(step * B, step * B + B))
        epoch, k = divmod(step, self.steps_per_epoch)
        order = torch.randperm(len(self.dataset), generator=torch.Generator().manual_seed(mix_seed(self.seed, epoch, 3)))
        return epoch, order[k * B:(k + 1) * B].tolist()

    def local_indices(self, step: int) -> tuple[int, list[int]]:
        """``(epoch, sample indices)`` of this rank's slice of the batch of step ``step``."""
        epoch, idx = self.indices(step)
        return epoch, idx[self.rank * self.local_batch:(self.rank + 1) * self.local_batch]

    def _to(self, batch: dict) -> dict:
        return {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def batch(self, step: int) -> dict:
        """The collated batch (this rank's slice) of step ``step``, on the device."""
        epoch, idx = self.local_indices(step)
        self.dataset.set_epoch(epoch)
        return self._to(collate([self.dataset[i] for i in idx]))

    def iterate(self, start: int):
        """``(step, batch)`` from ``start`` on (with ``num_workers`` loader processes for finite data)."""
        if self.infinite or self.num_workers == 0:
            step = start
            while True:
                yield step, self.batch(step)
                step += 1
        step = start
        while True:
            epoch, k = divmod(step, self.steps_per_epoch)
            self.dataset.set_epoch(epoch)
            idx = [i for s in range(step, (epoch + 1) * self.steps_per_epoch) for i in self.local_indices(s)[1]]
            loader = torch.utils.data.DataLoader(self.dataset, batch_size=self.local_batch, sampler=idx,
                                                 num_workers=self.num_workers, collate_fn=collate)
            for batch in loader:
                yield step, self._to(batch)
                step += 1


class Progress:
    """A one-line progress bar with ETA on stderr (plain lines every 30 s when not a terminal)."""

    def __init__(self, total: int, start: int, label: str, stream=None):
        self.total, self.start, self.label = total, start, label
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.t0 = time.monotonic()
        self.last = -1e9

    def update(self, step: int, text: str = "", force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < (0.5 if self.tty else 30.0):
            return
        self.last = now
        done = step - self.start
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - step) / rate if rate > 0 else float("nan")
        frac = step / max(self.total, 1)
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        eta_s = "--:--" if not math.isfinite(eta) else f"{int(eta // 60):d}:{int(eta % 60):02d}"
        line = f"{self.label} [{bar}] {step}/{self.total} {100 * frac:5.1f}% {text} ETA {eta_s}"
        if self.tty:
            self.stream.write("\r" + line + "\033[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


# ------------------------------------------------------------------------------------ trainer
class Trainer:
    """One training stage in a run folder.

    Args:
        cfg: the stage's configuration.
        run_dir: the run folder (created).
        resume: continue from ``run_dir/last.pt`` when it exists (its stream settings must
            match ``cfg``); otherwise start from step 0.
        log: where one-line messages go (default: stderr).
        progress: show a progress bar on stderr.
        dataset: a dataset to use instead of :func:`build_dataset` (tests).
    """

    def __init__(self, cfg: TrainConfig, run_dir, resume: bool = False, log: Callable[[str], None] | None = None,
                 progress: bool = True, dataset=None):
        self.cfg = cfg.validate()
        self.run_dir = Path(run_dir)
        self.dist = distributed.init_from_env(cfg.device)  # single-process context without torchrun
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        if not self.dist.is_main:
            self.log = lambda msg: None
        self.show_progress = progress and self.dist.is_main
        self.device = self.dist.device if self.dist.distributed else resolve_device(cfg.device)
        self.step = 0
        self.elapsed = 0.0  # training seconds over all invocations
        self.last_validation: dict | None = None
        self.last_validation_step: int | None = None  # the step last_validation measured (a pause does not validate)
        self.best_score = -math.inf  # validation_score of best.pt
        self.skipped_steps = 0
        last = self.run_dir / LAST
        payload = read_checkpoint(last) if resume and last.is_file() else None
        best = self.run_dir / BEST
        if payload is not None and best.is_file():
            scored = read_checkpoint(best)
            if TrainConfig.from_dict(scored["train_config"]).validation_setting == cfg.validation_setting:
                self.best_score = float(scored.get("score", -math.inf))
            else:  # its score is not comparable: the next validation replaces it
                self.log(f"{best}: scored with other validation settings; the next validation replaces it")
        # a fresh run clears an earlier run's results when it starts, not here: bad input found
        # below (an unreadable --init, say) must leave them as they are
        self._clear_pending = payload is None and self.dist.is_main
        if payload is not None:
            saved = TrainConfig.from_dict(payload["train_config"])
            diff = cfg.stream_differences(saved)
            if diff:
                raise InputError(f"{last}: cannot resume with different settings: {', '.join(diff)} "
                                 f"(saved: {', '.join(f'{k}={saved.to_dict()[k]}' for k in diff)})")
            self.model = load_model(last).train()
        else:
            self.model = build_model(cfg)
        self.model.to(self.device)
        self.params = trainable_parameters(self.model, cfg.stage, cfg.wnet_only)
        self.module = TrainingStep(self.model, cfg)
        if self.dist.distributed:  # gradients averaged over the ranks in backward
            self.module = torch.nn.parallel.DistributedDataParallel(
                self.module, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.optimizer = build_optimizer(self.params, cfg)
        if payload is not None:
            self.optimizer.load_state_dict(payload["optimizer"])
            self.step = int(payload["step"])
            self.elapsed = float(payload.get("elapsed", 0.0))
            self.last_validation = payload.get("validation")
            self.last_validation_step = payload.get("validation_step")
            _set_rng_state(payload.get("rng", {}))
            if self.dist.is_main:
                self._truncate_metrics(self.step)
            self.log(f"resuming stage {cfg.stage} from {last} at step {self.step}")
        elif resume:
            self.log(f"no {last}; starting stage {cfg.stage} from step 0")
        steps = self.dist.gather(self.step)
        if len(set(steps)) > 1:
            raise InputError(f"{last}: the ranks resume from different steps {steps}; the run folder must be on "
                             f"a filesystem that every rank sees")
        self.dataset = dataset if dataset is not None else build_dataset(cfg, self.device)
        self.stream = BatchStream(self.dataset, cfg.batch_size, cfg.seed, self.device, cfg.num_workers,
                                  self.dist.rank, self.dist.world_size)
        self._val_scenes = None

    # -------------------------------------------------------------------- one step
    def train_step(self, batch: dict, step: int) -> dict:
        """One optimisation step on ``batch`` with the random draws of ``step``; returns log numbers."""
        cfg = self.cfg
        lr = learning_rate(cfg, step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        amp = cfg.amp and self.device.type == "cuda"
        # where this rank's samples sit in the global batch (random draws are made for all of it)
        batch = dict(batch, sample_offset=self.dist.rank * self.stream.local_batch, global_batch=cfg.batch_size)
        with torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext():
            out = self.module(batch, step_generator(cfg.seed, step))
        loss = out.loss.float()  # (the losses are float32 already; autocast does not reach them)
        per_iteration = list(out.info.get("per_iteration", []))
        # the numbers to log, averaged over the ranks: a non-finite loss on any rank skips the step everywhere
        numbers = self.dist.mean(torch.stack([x.detach().float() for x in [loss, *out.levels, *per_iteration]]))
        if not torch.isfinite(numbers[0]):
            self.skipped_steps += 1
            self.optimizer.zero_grad(set_to_none=True)
            return {"loss": float("nan"), "levels": [float("nan")] * 3, "lr": lr, "skipped": True}
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
        self.optimizer.step()
        numbers = numbers.tolist()
        rec = {"loss": numbers[0], "levels": numbers[1:4], "lr": lr}
        if "per_iteration" in out.info:
            rec["per_iteration"] = numbers[4:]
        if "t" in out.info:
            rec["t"] = out.info["t"]
        return rec

    # -------------------------------------------------------------------- files
    def _metrics(self, record: dict) -> None:
        if not self.dist.is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / METRICS, "a", encoding="utf-8") as f:
            f.write(strict_json.dumps(record) + "\n")

    def _clear_earlier_run(self) -> None:
        """A fresh run in a folder of an earlier one: drop that run's ``best.pt``, ``final.pt`` and
        ``metrics.jsonl``, so that its best weights, its end result and its log lines are not taken
        for this run's (``last.pt`` is replaced at this run's first checkpoint)."""
        stale = [self.run_dir / name for name in (BEST, FINAL, METRICS) if (self.run_dir / name).is_file()]
        for path in stale:
            path.unlink()
        if stale:
            self.log(f"{self.run_dir}: an earlier run's {', '.join(p.name for p in stale)} removed; this run starts "
                     f"afresh (--resume continues a run)")

    def _truncate_metrics(self, step: int) -> None:
        """Drop lines written after the checkpoint being resumed (they will be written again)."""
        path = self.run_dir / METRICS
        if not path.is_file():
            return
        keep = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("step", 0) <= step:
                keep.append(line)
        atomic_write_text(path, "".join(x + "\n" for x in keep))

    def save(self, name: str = LAST) -> Path:
        """Write a resumable checkpoint ``run_dir/name`` atomically (rank 0; every rank waits for it)."""
        path = self.run_dir / name
        if self.dist.is_main:
            save_checkpoint(path, self.model, optimizer=self.optimizer.state_dict(), step=self.step,
                            stage=self.cfg.stage, rng=_rng_state(), train_config=self.cfg.to_dict(),
                            elapsed=self.elapsed, validation=self.last_validation,
                            validation_step=self.last_validation_step)
        self.dist.barrier()
        return path

    def save_weights(self, name: str = FINAL, **extra) -> Path:
        """``run_dir/name`` (``final.pt``, ``best.pt``): the weights with how they were trained (no optimizer
        state; rank 0; every rank waits for it)."""
        path = self.run_dir / name
        if self.dist.is_main:
            save_checkpoint(path, self.model, step=self.step, stage=self.cfg.stage, train_config=self.cfg.to_dict(),
                            elapsed=self.elapsed, validation=self.last_validation,
                            validation_step=self.last_validation_step, **extra)
        self.dist.barrier()
        return path

    # -------------------------------------------------------------------- validation
    def validate(self) -> dict:
        """Held-out validation (full inference) at the current step; logged and returned.

        Every rank validates (the same scenes and weights) so that none waits for rank 0; only
        rank 0 logs the result."""
        cfg = self.cfg
        v = cfg.validation_setting
        if self._val_scenes is None:
            self._val_scenes = validation_scenes(cfg.kinds, v.scenes, v.sources, v.width, v.height, self.device)
        result = validate(self.model, self._val_scenes, v.iterations, cfg.amp)
        self.last_validation, self.last_validation_step = result, self.step
        self._metrics({"type": "val", "step": self.step, "stage": cfg.stage, **result})
        score = validation_score(result)
        better = score > self.best_score and self._validates_during_run  # (at the end only: final.pt is it)
        self.log(f"validation at step {self.step}: {format_validation(result)}" + (" (best so far)" if better else ""))
        if better:
            self.best_score = score
            self.save_weights(BEST, score=score)
        return result

    @property
    def _validates_during_run(self) -> bool:
        return self.cfg.validate_every > 0 and self.cfg.val_scenes > 0

    # -------------------------------------------------------------------- the run
    def run(self, stop_at: int | None = None) -> dict:
        """Train until ``max_steps`` (then validate and write ``final.pt``) or until the time budget.

        ``stop_at`` pauses the run after that step as if the time budget had run out (tests).

        Returns:
            ``{"status": "done" | "paused", "step", "final": path or None, "validation": dict or None,
            "validation_step": int or None}``: a paused run does not validate, so its validation may be
            of an earlier step than ``step``.
        """
        cfg = self.cfg
        if self._clear_pending:
            self._clear_earlier_run()
            self._clear_pending = False
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.run_dir / CONFIG, json.dumps(cfg.to_dict(), indent=2) + "\n")
        budget = cfg.max_minutes * 60.0 if cfg.max_minutes > 0 else math.inf
        t_start = time.monotonic()
        progress = Progress(cfg.max_steps, self.step, f"stage {cfg.stage}") if self.show_progress else None
        window: list[dict] = []
        t_window = time.monotonic()
        status = "done"
        if self._validates_during_run and cfg.init and self.step == 0 and cfg.max_steps > 0:
            self.validate()  # the starting point, for best.pt to beat
        if self.step < cfg.max_steps:
            stream = self.stream.iterate(self.step)
            while self.step < cfg.max_steps:
                # (the ranks agree on the time budget: one stopping alone would leave the others waiting)
                out_of_time = budget < math.inf and self.dist.any(time.monotonic() - t_start >= budget)
                if out_of_time or (stop_at is not None and self.step >= stop_at):
                    status = "paused"
                    break
                t0 = time.monotonic()
                step, batch = next(stream)
                rec = self.train_step(batch, step)
                self.step = step + 1
                self.elapsed += time.monotonic() - t0
                window.append(rec)
                if self.step % cfg.log_every == 0 or self.step == cfg.max_steps:
                    self._log_window(window, time.monotonic() - t_window)
                    window, t_window = [], time.monotonic()
                if progress is not None:
                    progress.update(self.step, f"loss {rec['loss']:.4f}", force=self.step == cfg.max_steps)
                if self._validates_during_run and self.step % cfg.validate_every == 0 and self.step < cfg.max_steps:
                    self.validate()
                if self.step % cfg.checkpoint_every == 0:
                    self.save()
            if window:
                self._log_window(window, time.monotonic() - t_window)
        if progress is not None:
            progress.close()
        final = None
        if status == "done":
            if cfg.val_scenes > 0 and (self.last_validation is None or not (self.run_dir / FINAL).is_file()):
                self.validate()
            self.save()
            final = self.save_weights()
            self.log(f"stage {cfg.stage} done at step {self.step}: {final}")
        else:
            self.save()
            self.log(f"stage {cfg.stage} paused at step {self.step}/{cfg.max_steps} (time budget); "
                     f"resume with --resume")
        if self.skipped_steps:
            self.log(f"warning: {self.skipped_steps} steps skipped for a non-finite loss")
        return {"status": status, "step": self.step, "final": str(final) if final else None,
                "validation": self.last_validation, "validation_step": self.last_validation_step}

    def _log_window(self, window: list[dict], seconds: float) -> None:
        good = [r for r in window if not r.get("skipped")]
        n = max(len(good), 1)
        rec = {
            "type": "train", "step": self.step, "stage": self.cfg.stage,
            "loss": sum(r["loss"] for r in good) / n if good else float("nan"),
            "levels": [sum(r["levels"][k] for r in good) / n for k in range(3)] if good else [float("nan")] * 3,
            "lr": window[-1]["lr"], "time": round(self.elapsed, 3), "sec_per_step": round(seconds / len(window), 4),
            "skipped": len(window) - len(good),
        }
        if good and "per_iteration" in good[0]:
            rec["per_iteration"] = [sum(r["per_iteration"][t] for r in good) / n for t in range(len(good[0]["per_iteration"]))]
        if "t" in window[-1]:
            rec["t"] = window[-1]["t"]
        self._metrics(rec)


__all__ = [
    "Trainer", "BatchStream", "Progress", "build_model", "build_optimizer", "build_dataset", "step_generator",
    "learning_rate", "LAST", "FINAL", "CONFIG", "METRICS",
]
