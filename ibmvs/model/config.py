"""The one typed configuration of the IB-MVS network, saved inside every checkpoint."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass
class ModelConfig:
    """Hyper-parameters of IB-MVS (defaults: the paper's, Sec. 3 and supplementary Tables 1-2)."""

    features: tuple[int, int, int] = (32, 16, 8)
    """Feature channels ``F_l`` of the FPN output at quarter, half and full resolution (levels 0, 1, 2)."""

    fpn_base_channels: int = 8
    """Channels of the FPN's full-resolution stage (doubled at half and quarter resolution)."""

    leaky_slope: float = 0.1
    """Negative slope of every leaky ReLU (the paper does not state it)."""

    iterations: int = 9
    """Default number of iterations ``T`` of the depth inference (8 on DTU, 9 elsewhere in the paper)."""

    num_sources: int = 4
    """Default number of source views ``S``."""

    fusion: str = "wnet"
    """How per-source hypotheses are fused: ``'wnet'`` (learned weights, Eq. 3) or ``'mean'`` (ablation)."""

    kernel_taps: int = 25
    """Samples of the epipolar deformable kernel (k x k with k = 5), one pixel apart."""

    entropy_eps: float = 1e-6
    """Clamp of the masks before the logarithms of the entropy (keeps gradients finite)."""

    def validate(self) -> "ModelConfig":
        if len(self.features) != 3 or any(int(f) <= 0 for f in self.features):
            raise ValueError(f"features must be three positive channel counts, got {self.features}")
        if any(f % 2 for f in self.features):
            raise ValueError(f"features must be even (W-Net uses F_l / 2 channels), got {self.features}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.num_sources < 1:
            raise ValueError(f"num_sources must be >= 1, got {self.num_sources}")
        if self.fusion not in ("wnet", "mean"):
            raise ValueError(f"fusion must be 'wnet' or 'mean', got {self.fusion!r}")
        if self.kernel_taps != 25:
            raise ValueError("only the paper's 5x5 kernel (25 taps) is implemented")
        if not 0.0 <= self.leaky_slope < 1.0:
            raise ValueError(f"leaky_slope must be in [0, 1), got {self.leaky_slope}")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = list(self.features)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        d = dict(d)
        if "features" in d:
            d["features"] = tuple(int(f) for f in d["features"])
        return cls(**d).validate()

    @property
    def stride(self) -> int:
        """Image sizes must be multiples of this: quarter-resolution level, two more halvings."""
        return 16
