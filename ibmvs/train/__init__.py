"""Training of IB-MVS (Sec. 4.1 of the paper): losses, the three stages, the loop, the recipe.

* :mod:`ibmvs.train.config` — :class:`TrainConfig`, one typed config per stage (paper defaults).
* :mod:`ibmvs.train.losses` — GT masks per level and the masked multi-level BCE.
* :mod:`ibmvs.train.stages` — one loss function per stage, and :class:`TrainingStep`.
* :mod:`ibmvs.train.loop` — :class:`Trainer`: checkpoints, resume, metrics, validation.
* :mod:`ibmvs.train.validation` — held-out synthetic validation with depth accuracy.
* :mod:`ibmvs.train.recipe` — a resumable three-stage recipe from scratch (``python -m ibmvs.train.recipe``).
"""
from ibmvs.train.config import STAGE_DEFAULTS, TrainConfig
from ibmvs.train.loop import Trainer
from ibmvs.train.stages import STAGE_LOSSES, TrainingStep, stage1_loss, stage2_loss, stage3_loss

__all__ = [
    "STAGE_DEFAULTS", "TrainConfig", "Trainer", "STAGE_LOSSES", "TrainingStep", "stage1_loss", "stage2_loss",
    "stage3_loss",
]
