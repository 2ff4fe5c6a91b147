"""The typed configuration of one training stage (Sec. 4.1 of the paper), saved as ``config.json``.

:meth:`TrainConfig.for_stage` fills the stage's defaults from the paper: learning rates
``(1e-4, 1e-4, 1e-5)`` and ``S = (1, 1, 4)`` source views for stages 1, 2, 3. Everything else
that the paper states is a default here too (``T = 8``, ``lambda = (0.25, 0.5, 1.0)``, Adam,
batch size 1); what it does not state (image size, step counts, clipping) is chosen by the caller
or by :mod:`ibmvs.train.recipe`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import NamedTuple

from ibmvs.errors import InputError
from ibmvs.model.config import ModelConfig

#: Paper defaults per stage: learning rate and number of source views.
STAGE_DEFAULTS: dict[int, dict] = {
    1: {"lr": 1e-4, "num_sources": 1},
    2: {"lr": 1e-4, "num_sources": 1},
    3: {"lr": 1e-5, "num_sources": 4},
}

SYNTHETIC_KINDS = ("object", "room")

#: Choices of :attr:`TrainConfig.stage1_hypothesis`.
STAGE1_HYPOTHESES = ("constant", "pixel", "near_gt", "mixed")

#: Choices of :attr:`TrainConfig.loss_pixels`.
LOSS_PIXELS = ("valid", "seen")

#: Fields that decide the data stream and the optimisation: a resumed run must not change them.
STREAM_FIELDS = (
    "stage", "data", "kinds", "kind_weights", "width", "height", "batch_size", "num_sources", "src_pool",
    "iterations", "level_weights", "stage1_hypothesis", "fusion", "prob_eps", "lr", "lr_schedule",
    "warmup_steps", "adam_betas", "grad_clip", "seed", "scene_reuse", "scene_pool", "wnet_only", "loss_pixels",
    "synthetic_grain", "synthetic_narrow", "synthetic_finer",
)


class ValidationSetting(NamedTuple):
    """Scenes per kind, source views ``S``, image size and iterations ``T`` of the held-out validation."""
    scenes: int
    sources: int
    width: int
    height: int
    iterations: int


@dataclass
class TrainConfig:
    """Settings of one training stage. Build with :meth:`for_stage`; check with :meth:`validate`."""

    stage: int = 1
    """Training stage: 1 (D-Net on random constant hypotheses), 2 (T iterations, one source,
    no fusion) or 3 (W-Net jointly with D-Net, fused masks at one random iteration)."""

    data: str = "synthetic"
    """``"synthetic"`` (scenes generated on the fly) or a dataset folder (DTU training layout,
    BlendedMVS, or COLMAP scenes with ``gt/depth``; see :func:`ibmvs.data.datasets.open_dataset`)."""

    kinds: tuple[str, ...] = SYNTHETIC_KINDS
    """Synthetic scene kinds to train on (``object``: DTU-like ring, ``room``: wide baseline)."""

    kind_weights: tuple[float, ...] = (1.0, 1.0)
    """Relative frequency of each entry of ``kinds`` in the training stream."""

    width: int = 320
    """Training image width in pixels (multiple of 16); real data is cropped to it."""

    height: int = 256
    """Training image height in pixels (multiple of 16)."""

    batch_size: int = 1
    """Reference views per optimisation step (paper: 1)."""

    num_sources: int | None = None
    """Source views per reference ``S`` (paper: 1 in stages 1 and 2, 4 in stage 3)."""

    src_pool: int = 10
    """Real data: the sources are drawn at random among the ``src_pool`` best of the view list."""

    iterations: int = 8
    """Iterations ``T`` of the depth inference in stages 2 and 3 (paper: 8)."""

    level_weights: tuple[float, float, float] = (0.25, 0.5, 1.0)
    """Loss weights ``lambda_k`` of the quarter, half and full resolution levels."""

    stage1_hypothesis: str = "constant"
    """Stage 1 hypotheses: ``"constant"`` (one ``D_rand`` per sample, as in the paper and Bi3D),
    ``"pixel"`` (an independent uniform draw per pixel), ``"near_gt"`` (the GT plus a smooth
    offset of the size of a late iteration's search interval, ``|R| / 2^k`` with
    ``k ~ U{1, ..., T-1}``: the decisions that stage 2 has to make, at stage 1's cost of one pass)
    or ``"mixed"`` (each sample ``"constant"`` or ``"near_gt"`` with probability 1/2). The last two
    are ours, not the paper's."""

    fusion: str = "wnet"
    """Stage 3 fusion of masks and hypotheses: ``"wnet"`` (the paper) or ``"mean"`` (ablation)."""

    wnet_only: bool = False
    """Stage 3 only: optimise the W-Net alone, the D-Net frozen (ours, not the paper's). Refits the
    fusion weights to a D-Net trained further in stage 2 since its W-Net was. No gradient flows
    through the D-Net: the step skips its and the FPN's backward pass; the forward passes of the
    ``t`` gradient-free iterations before the loss remain."""

    prob_eps: float = 1e-6
    """Masks are clamped to ``[eps, 1 - eps]`` before the logarithms of the BCE."""

    loss_pixels: str = "valid"
    """The reference pixels on which a source's masks are trained: ``"valid"`` (every pixel with a
    valid GT depth, the paper) or ``"seen"`` (ours; synthetic data, which has the exact GT depth of
    every view): only the pixels whose GT point that source sees
    (:func:`ibmvs.geometry.source_visibility`). Stage 3's W-Net-fused mask keeps every valid pixel.
    In the room scenes more than half the valid pixels of a training pair are hidden from its
    source (occluded or outside its image; ``benchmarks/pair_visibility.py``), and ``"valid"`` asks
    the D-Net to decide those from a comparison with another surface. Measured at 640x480,
    ``"seen"`` made the rooms worse (benchmarks/README.md): the paper's ``"valid"`` stays the default."""

    lr: float | None = None
    """Adam learning rate (paper: 1e-4, 1e-4, 1e-5 for stages 1, 2, 3)."""

    lr_schedule: str = "constant"
    """``"constant"`` (the paper states no schedule) or ``"cosine"`` (to 1 % of ``lr`` at ``max_steps``)."""

    warmup_steps: int = 0
    """Linear learning-rate warm-up over the first ``warmup_steps`` steps of the stage (from
    ``lr / warmup_steps`` at step 0 to the schedule's value at step ``warmup_steps - 1``); 0 = none,
    the paper's. Adam starts without moment estimates, so its first steps move every weight by
    about ``lr`` whatever its gradient: a warm-up keeps a fine-tuning run (``init``, a fresh
    optimiser) from first undoing what the checkpoint had learned."""

    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam's ``(beta1, beta2)`` (PyTorch defaults)."""

    grad_clip: float = 0.0
    """Clip the global gradient norm to this value; 0 disables clipping (the paper does not clip)."""

    amp: bool = True
    """bfloat16 autocast of the network on CUDA (losses stay float32); ignored on the CPU."""

    max_steps: int = 10000
    """Optimisation steps of the stage in total (a resumed run continues up to this count)."""

    max_minutes: float = 0.0
    """Wall-clock budget of one invocation in minutes (0 = none); on expiry a checkpoint is
    written and the run can be resumed."""

    checkpoint_every: int = 500
    """Write ``last.pt`` every this many steps (and always at the end of an invocation)."""

    validate_every: int = 0
    """Run the held-out validation every this many steps (0 = only at the end of the stage)."""

    log_every: int = 10
    """Append a line to ``metrics.jsonl`` every this many steps."""

    val_scenes: int = 4
    """Held-out synthetic scenes per kind in the validation (seeds 0, 1, ...; never trained on)."""

    val_width: int | None = None
    """Validation image width (default: ``width``)."""

    val_height: int | None = None
    """Validation image height (default: ``height``)."""

    val_iterations: int | None = None
    """Iterations ``T`` of the validation inference (default: ``iterations``)."""

    val_sources: int | None = None
    """Source views ``S`` of the validation scenes (default: ``num_sources``). Stage 2 trains with one
    source; validating with 4 measures the weights as inference uses them (W-Net or mean fusion)."""

    seed: int = 0
    """Seed of the network initialisation and of the training data stream (different seeds give
    disjoint synthetic training scenes)."""

    device: str = "auto"
    """``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""

    init: str | None = None
    """Checkpoint whose weights initialise the network (e.g. stage 1's ``final.pt`` for stage 2)."""

    model: dict = field(default_factory=dict)
    """:class:`ibmvs.model.ModelConfig` fields of a freshly initialised network (e.g.
    ``{"features": [16, 8, 4]}``); ignored with ``init`` (the checkpoint's own config is used)."""

    num_workers: int = 0
    """Data-loading worker processes for real datasets (synthetic data is rendered in-process)."""

    scene_reuse: int = 1
    """Synthetic data: training samples served by each rendered scene (1 = a new scene every
    sample). Rendering costs more than a step at small sizes; see :class:`ibmvs.data.datasets.SyntheticDataset`."""

    scene_pool: int = 64
    """Synthetic data with ``scene_reuse > 1``: scenes rendered (and cached) per block."""

    synthetic_grain: float = 0.0
    """Synthetic data: share of each training scene's materials that get a low-contrast grain of
    2 to 8 pixels per cycle (:func:`ibmvs.data.synthetic.textures.with_grain`; ours, not the
    paper's). 0 renders the scenes as they always were; validation scenes never have it."""

    synthetic_narrow: float = 0.0
    """Synthetic data: share of the training samples whose sources are moved towards the reference by
    a factor of 0.2 to 1 (:func:`ibmvs.data.synthetic.cameras.shrink_baselines`; ours, not the paper's):
    depth ranges that span fewer pixels along the epipolar lines, as on a narrow-baseline pair. 0 renders
    the samples as they always were; validation scenes never have it."""

    synthetic_finer: float = 0.0
    """Synthetic data: share of each training scene's materials whose patterns are made 1.5 to 4 times
    finer (:func:`ibmvs.data.synthetic.textures.with_finer_patterns`; ours, not the paper's). 0 renders
    the scenes as they always were; validation scenes never have it."""

    # ------------------------------------------------------------------------------------
    @classmethod
    def for_stage(cls, stage: int, **overrides) -> "TrainConfig":
        """A configuration of ``stage`` with the paper's defaults; ``overrides`` set fields
        (``None`` values are ignored, so Click options can be passed straight through)."""
        if stage not in STAGE_DEFAULTS:
            raise InputError(f"--stage: expected 1, 2 or 3, got {stage}")
        known = {f.name for f in fields(cls)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown training config fields: {sorted(unknown)}")
        values = dict(STAGE_DEFAULTS[stage])
        values.update({k: v for k, v in overrides.items() if v is not None})
        values["stage"] = stage
        return cls(**values).validate()

    def validate(self) -> "TrainConfig":
        """Raise :class:`InputError` naming the first invalid field; returns ``self``."""

        def bad(name, problem):
            raise InputError(f"training config: {name} {problem}")

        if self.stage not in STAGE_DEFAULTS:
            bad("stage", f"must be 1, 2 or 3, got {self.stage}")
        for name in ("lr", "num_sources"):
            if getattr(self, name) is None:
                bad(name, "is not set (build the config with TrainConfig.for_stage)")
        if not self.kinds or any(k not in SYNTHETIC_KINDS for k in self.kinds):
            bad("kinds", f"must be a non-empty subset of {SYNTHETIC_KINDS}, got {self.kinds}")
        if len(self.kind_weights) != len(self.kinds) \
                or any(not (0 <= w < math.inf) for w in self.kind_weights) or sum(self.kind_weights) <= 0:
            bad("kind_weights", f"must be one finite non-negative weight per kind (not all 0), got {self.kind_weights}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v < 16 or v % 16:
                bad(name, f"must be a positive multiple of 16, got {v}")
        for name in ("val_width", "val_height"):
            v = getattr(self, name)
            if v is not None and (v < 16 or v % 16):
                bad(name, f"must be a positive multiple of 16, got {v}")
        for name in ("batch_size", "num_sources", "src_pool", "iterations", "max_steps", "checkpoint_every", "log_every",
                     "scene_reuse", "scene_pool"):
            if int(getattr(self, name)) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.synthetic_grain <= 1.0:
            bad("synthetic_grain", f"must be in [0, 1], got {self.synthetic_grain}")
        if not 0.0 <= self.synthetic_narrow <= 1.0:
            bad("synthetic_narrow", f"must be in [0, 1], got {self.synthetic_narrow}")
        if not 0.0 <= self.synthetic_finer <= 1.0:
            bad("synthetic_finer", f"must be in [0, 1], got {self.synthetic_finer}")
        if self.src_pool < self.num_sources:
            bad("src_pool", f"must be >= num_sources ({self.num_sources}), got {self.src_pool}")
        for name in ("val_iterations", "val_sources"):
            v = getattr(self, name)
            if v is not None and v < 1:
                bad(name, f"must be >= 1, got {v}")
        for name in ("validate_every", "val_scenes", "num_workers", "seed", "warmup_steps"):
            if int(getattr(self, name)) < 0:
                bad(name, f"must be >= 0, got {getattr(self, name)}")
        if len(self.level_weights) != 3 or any(not (math.isfinite(w) and w >= 0) for w in self.level_weights):
            bad("level_weights", f"must be three non-negative numbers, got {self.level_weights}")
        if self.stage1_hypothesis not in STAGE1_HYPOTHESES:
            bad("stage1_hypothesis", f"must be one of {', '.join(STAGE1_HYPOTHESES)}, got {self.stage1_hypothesis!r}")
        if self.loss_pixels not in LOSS_PIXELS:
            bad("loss_pixels", f"must be one of {', '.join(LOSS_PIXELS)}, got {self.loss_pixels!r}")
        if self.loss_pixels == "seen" and self.data != "synthetic":
            bad("loss_pixels", "'seen' needs the GT depth of every view: synthetic data only")
        if self.fusion not in ("wnet", "mean"):
            bad("fusion", f"must be 'wnet' or 'mean', got {self.fusion!r}")
        if self.wnet_only and (self.stage != 3 or self.fusion != "wnet"):
            bad("wnet_only", "needs stage 3 with W-Net fusion (stages 1 and 2 do not train the W-Net)")
        if not 0.0 < self.prob_eps < 0.5:
            bad("prob_eps", f"must be in (0, 0.5), got {self.prob_eps}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            bad("lr", f"must be a positive number, got {self.lr}")
        if self.lr_schedule not in ("constant", "cosine"):
            bad("lr_schedule", f"must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if len(self.adam_betas) != 2 or any(not 0.0 <= b < 1.0 for b in self.adam_betas):
            bad("adam_betas", f"must be two numbers in [0, 1), got {self.adam_betas}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            bad("grad_clip", f"must be >= 0, got {self.grad_clip}")
        if not (math.isfinite(self.max_minutes) and self.max_minutes >= 0):
            bad("max_minutes", f"must be >= 0, got {self.max_minutes}")
        try:
            ModelConfig.from_dict(dict(self.model))
        except (TypeError, ValueError) as e:
            bad("model", f"is not a valid network config ({e})")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            bad("device", f"must be auto, cpu or cuda[:N], got {self.device!r}")
        return self

    # ------------------------------------------------------------------------------------
    @property
    def validation_setting(self) -> ValidationSetting:
        """The validation as it runs (defaults resolved): what a validation score depends on besides the
        weights and the kinds."""
        return ValidationSetting(self.val_scenes, self.val_sources or self.num_sources, self.val_width or self.width,
                                 self.val_height or self.height, self.val_iterations or self.iterations)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        known = {f.name: f for f in fields(cls)}
        unknown = set(d) - set(known)
        if unknown:
            raise InputError(f"training config: unknown keys {sorted(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**values).validate()

    def stream_differences(self, other: "TrainConfig") -> list[str]:
        """Names of :data:`STREAM_FIELDS` in which ``self`` and ``other`` differ."""
        a, b = self.to_dict(), other.to_dict()
        keys = STREAM_FIELDS + (("max_steps",) if "cosine" in (self.lr_schedule, other.lr_schedule) else ())
        return [k for k in keys if a[k] != b[k]]
