"""Settings of one ``ibmvs bench`` run."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ibmvs import ops
from ibmvs.errors import InputError
from ibmvs.model.coarse_start import CoarseStart, FineEndSpec, check_coarse_start, resolve_coarse_start, resolve_fine_end

DTYPES = ("auto", "float32", "bfloat16")
SCENE_KINDS = ("room", "object")


@dataclass
class BenchConfig:
    """Settings of one benchmark run (``ibmvs bench``)."""

    resolution: tuple[int, int] = (1984, 1312)
    """``(W, H)`` of the rendered images and depth maps (padded to a multiple of 16 internally)."""

    sources: int = 4
    """Source views ``S`` per reference view."""

    iters: int = 9
    """Iterations ``T`` of the depth inference."""

    coarse_start: CoarseStart = "auto"
    """The first iterations on downscaled images (``--coarse-start 2:3``, :mod:`ibmvs.model.coarse_start`),
    as ``ibmvs reconstruct --coarse-start`` (same default, ``auto``: by the resolution, replaced by the
    schedule in :meth:`validate`); ``()`` is the paper's algorithm."""

    fine_end: FineEndSpec = "auto"
    """The last iterations on magnified images (``--fine-end 2:3``), as ``ibmvs reconstruct --fine-end``
    (same default, ``auto``: by the resolution, replaced by the fine end in :meth:`validate`); ``()``: none."""

    dtype: str = "auto"
    """``float32``, ``bfloat16`` (autocast) or ``auto`` (:func:`ibmvs.model.default_dtype`: bfloat16 on
    CUDA), as ``ibmvs reconstruct --dtype`` (same default)."""

    backend: str = "auto"
    """Op backend: ``auto``, ``torch`` or ``ext`` (the one that really ran is reported)."""

    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``."""

    warmup: int = 2
    """Untimed views before the timed ones."""

    repeats: int = 5
    """Timed views (different reference views while ``repeats <= views``); the median is reported."""

    views: int = 10
    """Views rendered; must be at least ``sources + 1``."""

    seed: int = 0
    """Seed of the synthetic scene (and of a randomly initialised network)."""

    weights: str | None = None
    """Checkpoint path; None = the shipped default weights (random init with a warning if absent)."""

    scene_kind: str = "room"
    """Synthetic scene: ``room`` (ETH3D-like, wide baselines) or ``object`` (DTU-like ring)."""

    cudnn_benchmark: bool = True
    """Set ``torch.backends.cudnn.benchmark`` (autotuned convolutions; shapes are fixed per run)."""

    channels_last: bool | None = None
    """Run the network with channels-last (NHWC) weights and inputs; None = as ``reconstruct``
    does (:func:`ibmvs.model.use_channels_last`: on CUDA and the CPU)."""

    source_chunk: int | None = None
    """Sources per D-Net/W-Net batch (:attr:`IBMVS.source_chunk`, 0 = all); None = as
    ``reconstruct`` does (:func:`ibmvs.model.auto_source_chunk`)."""

    cuda_graphs: bool = False
    """Replay each view's inference from a CUDA graph (:attr:`IBMVS.cuda_graphs`; captured at the
    second view of the size, so use ``warmup >= 2``). CUDA only; ignored elsewhere."""

    compile: bool | None = None
    """``torch.compile`` the FPN, D-Nets and W-Nets (:func:`ibmvs.model.compile.compile_networks`);
    the compilation happens during the warm-up views. None = as ``reconstruct`` does
    (:func:`ibmvs.model.use_compile`: on CUDA)."""

    profile: bool = True
    """Profile one extra view for the per-stage breakdown."""

    top_kernels: int = 0
    """With ``profile``: also list this many kernels that took the most device time (on the CPU:
    the operators with the most CPU self time), to see where a view's time goes."""

    fusion: bool = True
    """Time the fusion of the timed views' depth maps."""

    def validate(self) -> "BenchConfig":
        """Raise :class:`InputError` (one line, naming the setting) for a bad value; returns ``self``."""
        W, H = self.resolution
        if not all(isinstance(x, int) and 16 <= x <= 8192 for x in (W, H)):
            raise InputError(f"--resolution: width and height must be integers in [16, 8192], got {W}x{H}")
        if self.sources < 1:
            raise InputError(f"--sources must be >= 1, got {self.sources}")
        if self.iters < 1:
            raise InputError(f"--iters must be >= 1, got {self.iters}")
        self.coarse_start = resolve_coarse_start(self.coarse_start, W, H, self.iters)
        self.fine_end = resolve_fine_end(self.fine_end, W, H, self.iters)
        check_coarse_start(self.coarse_start, self.iters, self.fine_end)
        if self.dtype not in DTYPES:
            raise InputError(f"--dtype must be auto, float32 or bfloat16, got {self.dtype!r}")
        if self.backend not in ops.BACKENDS:
            raise InputError(f"--backend must be auto, torch or ext, got {self.backend!r}")
        if self.warmup < 0:
            raise InputError(f"--warmup must be >= 0, got {self.warmup}")
        if self.repeats < 1:
            raise InputError(f"--repeats must be >= 1, got {self.repeats}")
        if self.views < self.sources + 1:
            raise InputError(f"--views must be at least sources + 1 = {self.sources + 1}, got {self.views}")
        if self.scene_kind not in SCENE_KINDS:
            raise InputError(f"--scene must be room or object, got {self.scene_kind!r}")
        if not 0 <= self.seed < 2**63:
            raise InputError(f"--seed must be in [0, 2^63), got {self.seed}")
        if self.top_kernels < 0:
            raise InputError(f"--kernels must be >= 0, got {self.top_kernels}")
        if self.source_chunk is not None and self.source_chunk < 0:
            raise InputError(f"--source-chunk must be >= 0, got {self.source_chunk}")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["resolution"] = list(self.resolution)
        return d


def parse_resolution(text: str) -> tuple[int, int]:
    """``"1984x1312"`` -> ``(1984, 1312)`` (width, height); :class:`InputError` otherwise."""
    parts = str(text).lower().split("x")
    try:
        W, H = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--resolution: expected WIDTHxHEIGHT such as 1984x1312, got {text!r}") from None
    return W, H
