"""Settings of ``ibmvs reconstruct``: one dataclass, validated, saved next to every output."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from ibmvs.errors import InputError
from ibmvs.model.coarse_start import CoarseStart, FineEndSpec, check_coarse_start

#: Default longest image side when ``max_size`` is not given, per device type. Chosen so that a
#: run completes in reasonable time: on a 2-core CPU a 640-pixel view takes tens of seconds, on a
#: GPU 1600 pixels fit in a few GB (see benchmarks/).
DEFAULT_MAX_SIZE = {"cpu": 640, "cuda": 1600}


@dataclass
class ReconstructConfig:
    """Everything ``ibmvs reconstruct`` needs; Click maps its flags onto these fields."""

    images: Path
    """Folder of the input images; the model's image names are paths relative to it."""
    sparse: Path
    """COLMAP sparse model folder (``sparse/`` or ``sparse/0/``, ``.bin`` or ``.txt``)."""
    out: Path
    """The fused point cloud to write (binary PLY; ``<out>.vis`` beside it)."""
    workspace: Path | None = None
    """COLMAP-style dense workspace; default ``<out without suffix>_workspace`` beside the cloud."""
    max_size: int | None = None
    """Longest side of the depth maps in pixels; None = ``DEFAULT_MAX_SIZE`` of the device."""
    num_src: int = 4
    """Source views per reference (top by the view-selection score)."""
    iters: int = 9
    """IB-MVS iterations T."""
    coarse_start: CoarseStart = "auto"
    """The first iterations on downscaled images (:mod:`ibmvs.model.coarse_start`, ``--coarse-start 2:3``:
    three at half size); ``"auto"``, the default: by the depth-map size
    (:func:`ibmvs.model.coarse_start.auto_coarse_start`); ``()`` is the paper's algorithm."""
    fine_end: FineEndSpec = "auto"
    """The last iterations on magnified images (:mod:`ibmvs.model.coarse_start`, ``--fine-end 2:3``:
    three at twice the size); ``"auto"``, the default: by the depth-map size
    (:func:`ibmvs.model.coarse_start.auto_fine_end`); ``()``: none."""
    depth_range: tuple[float, float] | None = None
    """Override of every view's depth range (MIN, MAX); default from the sparse points."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``."""
    dtype: str = "auto"
    """``float32``, ``bfloat16`` (autocast of the network; the hypothesis stays float32) or ``auto``
    (:func:`ibmvs.model.default_dtype`: bfloat16 on CUDA, float32 elsewhere)."""
    compile: bool | None = None
    """``torch.compile`` the networks (:mod:`ibmvs.model.compile`); None = :func:`ibmvs.model.use_compile` (on CUDA)."""
    weights: Path | None = None
    """Checkpoint to use; None = the shipped default weights."""
    backend: str = "auto"
    """Op backend: ``auto``, ``torch`` or ``ext``."""
    preset: str = "default"
    """Fusion preset (see ``ibmvs.fusion.FusionConfig.preset``)."""
    min_consistent_views: int | None = None
    """Override of the preset's S_g."""
    reproj_error: float | None = None
    """Override of the preset's g (pixels)."""
    rel_depth_error: float | None = None
    """Override of the relative depth tolerance (0.01)."""
    min_confidence: float | None = None
    """Drop pixels whose confidence is below this before fusion (None = keep all)."""
    resume: bool = False
    """Reuse finished per-view results in the workspace."""
    feature_cache: int = 16
    """How many images' features to keep on the device (LRU)."""
    previews: bool = True
    """Write colour-mapped PNG previews of depth and confidence."""
    extra: dict = field(default_factory=dict)

    def validate(self) -> "ReconstructConfig":
        self.images, self.sparse, self.out = Path(self.images), Path(self.sparse), Path(self.out)
        if self.workspace is None:
            self.workspace = self.out.with_name(self.out.stem + "_workspace")
        self.workspace = Path(self.workspace)
        if self.num_src < 1:
            raise InputError(f"--num-src must be >= 1, got {self.num_src}")
        if self.iters < 1:
            raise InputError(f"--iters must be >= 1, got {self.iters}")
        # "auto" resolves to what leaves full-size iterations; check what is given
        check_coarse_start(() if self.coarse_start == "auto" else self.coarse_start, self.iters,
                           () if self.fine_end == "auto" else self.fine_end)
        if self.max_size is not None and self.max_size < 32:
            raise InputError(f"--max-size must be >= 32 pixels, got {self.max_size}")
        if self.dtype not in ("auto", "float32", "bfloat16"):
            raise InputError(f"--dtype must be auto, float32 or bfloat16, got {self.dtype!r}")
        if self.backend not in ("auto", "torch", "ext"):
            raise InputError(f"--backend must be auto, torch or ext, got {self.backend!r}")
        if self.depth_range is not None:
            lo, hi = self.depth_range
            if not (lo > 0 and hi > lo and hi < float("inf")):
                raise InputError(f"--depth-range must be MIN,MAX with 0 < MIN < MAX, got {lo},{hi}")
        if self.min_confidence is not None and not 0.0 <= self.min_confidence <= 1.0:
            raise InputError(f"--min-confidence must be in [0, 1], got {self.min_confidence}")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
