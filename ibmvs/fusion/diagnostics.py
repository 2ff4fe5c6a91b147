"""Counts of what the geometric-consistency filter kept and why it rejected the rest."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import List


@dataclass
class FusionDiagnostics:
    """Pixel and pixel-pair counts of one view, or summed over views (``per_view`` then holds each).

    Every reference pixel falls in exactly one of ``invalid_depth``, ``low_confidence``,
    ``not_visible``, ``reproj_error``, ``depth_error``, ``reproj_and_depth_error`` and ``kept``
    (they sum to ``total_pixels``). The four middle-to-last rejection reasons split the pixels with
    fewer than ``S_g`` agreeing source views (``too_few_views``) by which threshold is binding.
    """

    #: Reference pixels examined.
    total_pixels: int = 0
    #: Pixels whose own depth is invalid (non-finite or ``<= 0``).
    invalid_depth: int = 0
    #: Valid pixels whose confidence is below ``confidence_threshold``.
    low_confidence: int = 0
    #: Valid, confident pixels seen (in front, inside the image, valid source depth) by fewer than
    #: ``S_g`` source views: no threshold setting could keep them.
    not_visible: int = 0
    #: ... that the relative-depth test alone would keep (>= ``S_g`` views pass it) but that fail
    #: for lack of views within ``g`` pixels: the reprojection threshold rejected them.
    reproj_error: int = 0
    #: ... that the reprojection test alone would keep: the relative-depth threshold rejected them.
    depth_error: int = 0
    #: ... that neither test alone would keep (both thresholds reject them).
    reproj_and_depth_error: int = 0
    #: Pixels kept.
    kept: int = 0
    #: (reference pixel, source view) pairs tested, over valid, confident reference pixels.
    pairs_tested: int = 0
    #: ... where the point is not visible in the source view.
    pairs_not_visible: int = 0
    #: ... visible, but farther than ``g`` pixels after reprojection (independently of depth).
    pairs_reproj_fail: int = 0
    #: ... visible, but off by ``rel_depth_error`` or more in depth (independently of reprojection).
    pairs_depth_fail: int = 0
    #: ... that agree (both tests pass).
    pairs_agree: int = 0
    #: Views that have fewer source views than ``S_g`` (none of their pixels can be kept).
    views_with_too_few_sources: int = 0
    #: Per-view counts (only on the total over views).
    per_view: List["FusionDiagnostics"] = field(default_factory=list)

    @property
    def too_few_views(self) -> int:
        """Valid, confident pixels with fewer than ``S_g`` agreeing source views."""
        return self.not_visible + self.reproj_error + self.depth_error + self.reproj_and_depth_error

    @property
    def valid_pixels(self) -> int:
        """Pixels with a valid depth."""
        return self.total_pixels - self.invalid_depth

    def __add__(self, other: "FusionDiagnostics") -> "FusionDiagnostics":
        kw = {f.name: getattr(self, f.name) + getattr(other, f.name)
              for f in dataclasses.fields(self) if f.name != "per_view"}
        return FusionDiagnostics(**kw)

    @classmethod
    def total(cls, views: List["FusionDiagnostics"]) -> "FusionDiagnostics":
        """Sum of per-view counts, keeping them in ``per_view``."""
        out = cls()
        for v in views:
            out = out + v
        out.per_view = list(views)
        return out

    def to_dict(self) -> dict:
        """JSON-ready counts (without ``per_view``), including ``too_few_views``."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "per_view"}
        d["too_few_views"] = self.too_few_views
        return d

    def main_rejection(self) -> str:
        """Name of the field that rejected the most pixels (excluding ``kept``), or ``""`` if none."""
        reasons = ("invalid_depth", "low_confidence", "not_visible", "reproj_error", "depth_error",
                   "reproj_and_depth_error")
        best = max(reasons, key=lambda r: getattr(self, r))
        return best if getattr(self, best) > 0 else ""

    def explain(self, cfg=None) -> str:
        """One line saying how much was kept and which criterion rejected most of the rest.

        Args:
            cfg: the :class:`~ibmvs.fusion.config.FusionConfig` used, to name threshold values.
        """
        valid = max(self.valid_pixels, 1)
        head = f"fusion kept {self.kept} of {self.valid_pixels} valid pixels ({100.0 * self.kept / valid:.1f}%)"
        reason = self.main_rejection()
        if not reason:
            return head
        g = f" g={cfg.reproj_error} px" if cfg is not None else ""
        rel = f" {cfg.rel_depth_error}" if cfg is not None else ""
        s_g = f" S_g={cfg.min_consistent_views}" if cfg is not None else " S_g"
        conf = f" {cfg.confidence_threshold}" if cfg is not None else ""
        hint = {
            "invalid_depth": "have no depth (invalid in the depth maps)",
            "low_confidence": f"are below the confidence threshold{conf} (lower or disable it)",
            "not_visible": f"are seen by fewer source views than{s_g} (lower S_g or use more source views)",
            "reproj_error": f"fail the reprojection-error threshold{g} (raise g)",
            "depth_error": f"fail the relative depth-error threshold{rel} (raise it)",
            "reproj_and_depth_error": f"fail both the reprojection threshold{g} and the depth threshold{rel} "
                                      f"(the depth maps disagree across views)",
        }[reason]
        line = f"{head}; most rejected pixels ({getattr(self, reason)}) {hint}"
        if self.views_with_too_few_sources:
            line += f"; {self.views_with_too_few_sources} view(s) have fewer source views than{s_g}"
        return line
