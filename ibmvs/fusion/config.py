"""Settings of the geometric-consistency fusion, with the paper's values as presets."""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Optional

from ibmvs.errors import IbmvsError

#: The paper's fusion settings per benchmark (Sec. 4): ``(S_g, g)``, i.e. the minimum number of
#: agreeing source views and the reprojection-error threshold in pixels.
PAPER_PRESETS = {
    "eth3d_high": (1, 1.0),
    "eth3d_low": (3, 0.1),
    "dtu": (3, 0.25),
    "tnt_intermediate": (4, 0.5),
    "tnt_advanced": (3, 0.5),
}

#: Preset used for scenes of unknown type (``FusionConfig()`` and ``preset("default")``):
#: Tanks and Temples advanced, ``S_g = 3, g = 0.5``. Its ``S_g = 3`` is the paper's most common
#: choice (three of five settings) and works with the default of 4 source views; ``g = 0.5`` px
#: is the middle of the paper's range (0.1 ... 1.0) and the value it uses on both Tanks and
#: Temples subsets, whose hand-held captures of objects and open scenes are the closest to
#: typical user photo collections. ETH3D high-res (``S_g = 1``) keeps single-view-confirmed
#: outliers; ETH3D low-res and DTU (``g <= 0.25``) assume very precise depths at their
#: resolution; T&T intermediate (``S_g = 4``) needs every one of 4 source views to agree.
DEFAULT_PRESET = "tnt_advanced"

#: Interpolation of the source depth map at the projected position (see ``FusionConfig``).
INTERPOLATIONS = ("inverse_depth", "depth", "nearest")


@dataclass
class FusionConfig:
    """MVSNet-style fusion of depth maps by geometric consistency across views.

    A reference pixel is consistent with a source view when its 3D point, projected into the
    source view, back-projected with the source depth there and reprojected into the reference
    view, lands within ``reproj_error`` pixels of where it started with a relative depth
    difference below ``rel_depth_error``. It is kept when at least ``min_consistent_views`` of
    its source views agree (and its confidence passes ``confidence_threshold``, when set).
    """

    #: ``S_g``: minimum number of agreeing source views (the reference itself is not counted).
    min_consistent_views: int = PAPER_PRESETS[DEFAULT_PRESET][0]
    #: ``g``: maximum reprojection distance in reference pixels (strict ``<``).
    reproj_error: float = PAPER_PRESETS[DEFAULT_PRESET][1]
    #: Maximum relative depth difference ``|d_reproj - d_ref| / d_ref`` (strict ``<``); 0.01 in
    #: MVSNet and in the paper.
    rel_depth_error: float = 0.01
    #: When set, reference pixels whose confidence is below it are dropped (``conf >= thr``
    #: passes). Only the reference's own confidence is used, as in MVSNet's photometric mask.
    confidence_threshold: Optional[float] = None
    #: How the source depth map is read at the projected (sub-pixel) position:
    #: ``"inverse_depth"`` (default) interpolates ``1/d`` bilinearly, which is exact on planes
    #: (inverse depth is affine in the pixel coordinates there); ``"depth"`` interpolates ``d``
    #: bilinearly as MVSNet does; ``"nearest"`` takes the pixel the position falls in. Bilinear
    #: modes need all four taps valid (``d > 0``) and on one surface (``edge_angle_deg``).
    interpolation: str = "inverse_depth"
    #: Depth edges: two neighbouring pixels lie on one surface unless their depth step implies a
    #: surface more oblique to the viewing ray than this angle, in degrees
    #: (``|d_a - d_b| / min(d_a, d_b) > tan(angle) / f``). Normals are not differenced across an
    #: edge, and a bilinear reading whose taps straddle one is invalid (mixing them would invent
    #: depths between the two surfaces and keep points floating between them); MVSNet has no
    #: such test.
    edge_angle_deg: float = 80.0

    @classmethod
    def preset(cls, name: str, **overrides) -> "FusionConfig":
        """The paper's setting for a benchmark, optionally with fields overridden.

        Args:
            name: one of ``eth3d_high, eth3d_low, dtu, tnt_intermediate, tnt_advanced`` or
                ``default`` (= ``DEFAULT_PRESET``).
            **overrides: fields to set instead of the preset's (e.g. from command-line flags);
                ``None`` values are ignored so that unset flags keep the preset.
        Returns:
            A validated config.
        """
        key = DEFAULT_PRESET if name == "default" else name
        if key not in PAPER_PRESETS:
            raise IbmvsError(f"unknown fusion preset {name!r}; choose one of: default, {', '.join(PAPER_PRESETS)}")
        s_g, g = PAPER_PRESETS[key]
        cfg = cls(min_consistent_views=s_g, reproj_error=g)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise IbmvsError(f"unknown fusion setting(s): {', '.join(unknown)}")
        # confidence_threshold=None is a legitimate explicit value, but it is also the preset's.
        cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
        cfg.validate()
        return cfg

    def validate(self) -> "FusionConfig":
        """Raises :class:`IbmvsError` (one line naming the setting) when a value is unusable."""
        if isinstance(self.min_consistent_views, bool) or not isinstance(self.min_consistent_views, numbers.Integral) \
                or self.min_consistent_views < 1:
            raise IbmvsError("fusion min_consistent_views (S_g) must be an integer >= 1, "
                             f"got {self.min_consistent_views!r}")
        for name in ("reproj_error", "rel_depth_error"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value) or value <= 0:
                raise IbmvsError(f"fusion {name} must be a finite number > 0, got {value!r}")
        thr = self.confidence_threshold
        if thr is not None and (not _is_number(thr) or not math.isfinite(thr)):
            raise IbmvsError(f"fusion confidence_threshold must be a finite number or None, got {thr!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise IbmvsError(f"fusion interpolation must be one of {', '.join(INTERPOLATIONS)}, "
                             f"got {self.interpolation!r}")
        a = self.edge_angle_deg
        if not _is_number(a) or not 0 < a < 90:
            raise IbmvsError(f"fusion edge_angle_deg must be in (0, 90), got {a!r}")
        return self


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)
