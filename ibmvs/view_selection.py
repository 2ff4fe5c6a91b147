"""Source-view selection and per-view depth ranges from a sparse model.

* View score (MVSNet, ``colmap2mvsnet.py``): for views ``i, j`` the sum over their shared sparse
  points ``p`` of ``exp(-(θ - θ0)^2 / (2 σ^2))``, where ``θ`` is the angle in degrees between
  ``c_i - p`` and ``c_j - p`` and ``σ = σ1`` when ``θ <= θ0``, else ``σ2``.
* Depth range (COLMAP, ``mvs/model.cc``): from the z-depths of a view's observed points in front
  of the camera, ``[m_lo * percentile(1), m_hi * percentile(99)]`` with ``m = (0.75, 1.25)``.
  Percentiles use linear interpolation between order statistics (``numpy.percentile``'s default);
  COLMAP takes the nearest order statistic below, which differs by less than one sample.
  Each sparse point counts once per view (COLMAP counts a point that an image observes through
  two keypoints twice; on lund_door the ranges differ by less than 0.1 %).

Everything here is plain numpy on float64 arrays; :func:`plan_views` runs the whole step on a
:class:`ibmvs.scene.Scene`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from ibmvs.errors import IbmvsError, InputError
from ibmvs.geometry import camera_center, transform

if TYPE_CHECKING:  # pragma: no cover
    from ibmvs.scene import Scene


@dataclass
class ViewSelectionConfig:
    """Settings of source-view selection and depth ranges."""

    theta0: float = 5.0
    """Preferred triangulation angle θ0 of the view score, in degrees."""
    sigma1: float = 1.0
    """Width σ1 (degrees) of the score's Gaussian for angles ``θ <= θ0``."""
    sigma2: float = 10.0
    """Width σ2 (degrees) of the score's Gaussian for angles ``θ > θ0``."""
    num_src: int = 4
    """Number of source views chosen per reference view (fewer when not enough views overlap)."""
    percentiles: tuple[float, float] = (1.0, 99.0)
    """Percentiles (0-100) of the observed point depths that bound the depth range."""
    margins: tuple[float, float] = (0.75, 1.25)
    """Factors applied to the low and high percentile (COLMAP's 25 % stretch)."""
    min_points: int = 10
    """A view with fewer valid observations takes its range from its source views instead."""
    min_depth_ratio: float = 1e-3
    """``d_min`` is never below this fraction of ``d_max`` (clamped, with a warning)."""

    def validate(self) -> "ViewSelectionConfig":
        """Raise :class:`IbmvsError` naming the first invalid field; returns ``self``."""
        for name in ("theta0", "sigma1", "sigma2", "min_depth_ratio"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise IbmvsError(f"view selection: {name} must be finite, got {value}")
        if self.theta0 < 0 or self.theta0 > 180:
            raise IbmvsError(f"view selection: theta0 must be in [0, 180] degrees, got {self.theta0}")
        if self.sigma1 <= 0 or self.sigma2 <= 0:
            raise IbmvsError(f"view selection: sigma1 and sigma2 must be > 0, got {self.sigma1}, {self.sigma2}")
        if isinstance(self.num_src, bool) or not isinstance(self.num_src, int) or self.num_src < 1:
            raise IbmvsError(f"view selection: num_src must be an integer >= 1, got {self.num_src!r}")
        lo, hi = self.percentiles
        if not (0.0 <= lo < hi <= 100.0):
            raise IbmvsError(f"view selection: percentiles must satisfy 0 <= low < high <= 100, got {self.percentiles}")
        m_lo, m_hi = self.margins
        if not (math.isfinite(m_lo) and math.isfinite(m_hi) and 0.0 < m_lo <= 1.0 <= m_hi and m_lo < m_hi):
            raise IbmvsError(
                f"view selection: margins must satisfy 0 < low <= 1 <= high and low < high, got {self.margins}"
            )
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 1:
            raise IbmvsError(f"view selection: min_points must be an integer >= 1, got {self.min_points!r}")
        if not 0.0 < self.min_depth_ratio < 1.0:
            raise IbmvsError(f"view selection: min_depth_ratio must be in (0, 1), got {self.min_depth_ratio}")
        return self


def parse_depth_range(text: str) -> tuple[float, float]:
    """Parse and check a ``--depth-range MIN,MAX`` value.

    Args:
        text: ``"MIN,MAX"``, two finite numbers with ``0 < MIN < MAX``.
    Returns:
        ``(MIN, MAX)`` as floats.
    Raises:
        InputError: one line naming the option and the problem.
    """
    parts = str(text).split(",")
    if len(parts) != 2:
        raise InputError(f"--depth-range: expected MIN,MAX (two numbers separated by a comma), got {text!r}")
    try:
        d_min, d_max = (float(p.strip()) for p in parts)
    except ValueError:
        raise InputError(f"--depth-range: expected two numbers MIN,MAX, got {text!r}") from None
    if not (math.isfinite(d_min) and math.isfinite(d_max)):
        raise InputError(f"--depth-range: MIN and MAX must be finite, got {text!r}")
    if d_min <= 0:
        raise InputError(f"--depth-range: MIN must be > 0, got {d_min:g}")
    if d_max <= d_min:
        raise InputError(f"--depth-range: MAX must be greater than MIN, got {d_min:g},{d_max:g}")
    return d_min, d_max


def _observation_pairs(observations: Sequence[np.ndarray], num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique ``(view, point)`` incidences, sorted by point then view: ``([M], [M])``."""
    views = np.concatenate([np.full(len(o), i, np.int64) for i, o in enumerate(observations)] + [np.zeros(0, np.int64)])
    points = np.concatenate([np.asarray(o, np.int64).reshape(-1) for o in observations] + [np.zeros(0, np.int64)])
    if points.size and (points.min() < 0 or points.max() >= num_points):
        raise InputError(f"view selection: observed point index out of range [0, {num_points})")
    keys = np.unique(points * len(observations) + views)  # sorted by point, then view
    return keys % max(len(observations), 1), keys // max(len(observations), 1)


def view_scores(
    centers: np.ndarray,
    points: np.ndarray,
    observations: Sequence[np.ndarray],
    config: ViewSelectionConfig | None = None,
) -> np.ndarray:
    """MVSNet view-pair scores from shared sparse points.

    ``score[i, j] = Σ_p exp(-(θ_ij(p) - θ0)^2 / (2 σ^2))`` over the points ``p`` seen by both
    views, with ``θ_ij(p)`` the angle (degrees) between ``c_i - p`` and ``c_j - p`` and
    ``σ = σ1`` if ``θ <= θ0`` else ``σ2``. Vectorised over all point tracks at once: memory is
    ``O(Σ_p L_p^2)`` for track lengths ``L_p``.

    Args:
        centers: ``[N, 3]`` camera centres (world frame).
        points: ``[P, 3]`` sparse points (world frame).
        observations: ``N`` integer arrays: indices into ``points`` observed by each view
            (duplicates are counted once).
        config: θ0, σ1, σ2 (defaults: 5°, 1, 10).
    Returns:
        ``[N, N]`` float64, symmetric, zero diagonal.
    Views with a non-finite centre and non-finite points contribute nothing (scene validation
    reports them).

    Raises:
        InputError: inconsistent shapes or point indices out of range.
    """
    cfg = (config or ViewSelectionConfig()).validate()
    centers = np.asarray(centers, np.float64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if centers.ndim != 2 or centers.shape[1] != 3:
        raise InputError(f"view selection: centers must be [N, 3], got {list(centers.shape)}")
    n = centers.shape[0]
    if len(observations) != n:
        raise InputError(f"view selection: {len(observations)} observation lists for {n} views")
    scores = np.zeros((n, n), np.float64)
    view_idx, point_idx = _observation_pairs(observations, points.shape[0])
    if view_idx.size == 0:
        return scores
    # Non-finite poses or points (reported by scene validation) contribute nothing.
    keep = np.isfinite(centers).all(axis=1)[view_idx] & np.isfinite(points[point_idx]).all(axis=1)
    view_idx, point_idx = view_idx[keep], point_idx[keep]
    # Group the incidences (sorted by point) into tracks; handle tracks of equal length together.
    uniq_points, starts, lengths = np.unique(point_idx, return_index=True, return_counts=True)
    for length in np.unique(lengths):
        if length < 2:
            continue
        sel = starts[lengths == length]
        tracks = view_idx[sel[:, None] + np.arange(length)[None, :]]  # [T, L] views per track
        p = points[point_idx[sel]]  # [T, 3]
        rays = centers[tracks] - p[:, None, :]  # [T, L, 3]  c_v - p
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True).clip(min=1e-300)
        cos = np.einsum("tad,tbd->tab", rays, rays).clip(-1.0, 1.0)  # [T, L, L]
        theta = np.degrees(np.arccos(cos))
        sigma = np.where(theta <= cfg.theta0, cfg.sigma1, cfg.sigma2)
        w = np.exp(-((theta - cfg.theta0) ** 2) / (2.0 * sigma**2))
        a = np.broadcast_to(tracks[:, :, None], w.shape)
        b = np.broadcast_to(tracks[:, None, :], w.shape)
        off = a != b
        np.add.at(scores, (a[off], b[off]), w[off])
    return scores


def select_source_views(scores: np.ndarray, num_src: int) -> list[list[int]]:
    """Top-``num_src`` source views per reference view.

    Views with a zero (or non-finite) score and the reference itself are never chosen, so a
    reference may get fewer than ``num_src`` sources. Ties go to the lower index.

    Args:
        scores: ``[N, N]`` pair scores (row = reference).
        num_src: maximum number of sources per reference (>= 1).
    Returns:
        ``N`` lists of view indices, best first.
    """
    scores = np.asarray(scores, np.float64)
    if scores.ndim != 2 or scores.shape[0] != scores.shape[1]:
        raise InputError(f"view selection: scores must be [N, N], got {list(scores.shape)}")
    if num_src < 1:
        raise IbmvsError(f"view selection: num_src must be >= 1, got {num_src}")
    n = scores.shape[0]
    out = []
    for i in range(n):
        row = np.where(np.isfinite(scores[i]), scores[i], 0.0)
        order = np.lexsort((np.arange(n), -row))  # descending score, then ascending index
        out.append([int(j) for j in order if j != i and row[j] > 0][:num_src])
    return out


@dataclass
class DepthRanges:
    """Per-view depth ranges and how each was obtained."""

    ranges: np.ndarray
    """``[N, 2]`` float64 ``(d_min, d_max)``; NaN where no range could be found (non-strict)."""
    origins: list[str]
    """Per view: ``"points"``, ``"neighbours"``, ``"override"`` or ``"none"``."""
    num_valid: list[int]
    """Per view: number of observed points in front of the camera."""
    warnings: list[str] = field(default_factory=list)
    """One-line notes (fallbacks, clamping)."""
    errors: list[str] = field(default_factory=list)
    """One-line errors (views without any range); only filled when not strict."""


def _clamp(d_min: float, d_max: float, cfg: ViewSelectionConfig, name: str, warnings: list[str]) -> float:
    floor = cfg.min_depth_ratio * d_max
    if d_min < floor:
        warnings.append(
            f"{name}: depth_min {d_min:.6g} is below {cfg.min_depth_ratio:g} x depth_max; clamped to {floor:.6g}"
        )
        return floor
    return d_min


def depth_ranges(
    depths: Sequence[np.ndarray],
    sources: Sequence[Sequence[int]] | None = None,
    config: ViewSelectionConfig | None = None,
    names: Sequence[str] | None = None,
    override: tuple[float, float] | None = None,
    strict: bool = True,
) -> DepthRanges:
    """Per-view depth ranges from the z-depths of the observed sparse points.

    Depths ``<= 0`` (points behind the camera) and non-finite depths are ignored. A view with at
    least ``config.min_points`` valid depths gets ``[m_lo * P_lo, m_hi * P_hi]``; a view with fewer
    gets the union of its source views' point-based ranges (with a warning), or, when none of its
    sources has one, an :class:`InputError` naming the image (``strict``) / an entry in
    ``errors`` and a NaN range (not ``strict``). ``d_min`` is never ``<= 0``: it is clamped to
    ``config.min_depth_ratio * d_max`` with a warning.

    Args:
        depths: ``N`` float arrays of the z-depths of each view's observed points.
        sources: ``N`` lists of source-view indices (from :func:`select_source_views`) for the
            fallback; ``None`` disables the fallback.
        config: percentiles, margins, ``min_points``, ``min_depth_ratio``.
        names: ``N`` image names for the messages (default: view indices).
        override: ``(d_min, d_max)`` for every view (``--depth-range``), checked like
            :func:`parse_depth_range`.
        strict: raise instead of reporting views without a range.
    Returns:
        :class:`DepthRanges`.
    """
    cfg = (config or ViewSelectionConfig()).validate()
    n = len(depths)
    names = [str(i) for i in range(n)] if names is None else [str(s) for s in names]
    if len(names) != n or (sources is not None and len(sources) != n):
        raise InputError(f"depth ranges: {n} views but {len(names)} names / sources of another length")
    valid = [np.asarray(d, np.float64).reshape(-1) for d in depths]
    valid = [d[np.isfinite(d) & (d > 0)] for d in valid]
    num_valid = [int(d.size) for d in valid]
    ranges = np.full((n, 2), np.nan)
    if override is not None:
        d_min, d_max = parse_depth_range(f"{override[0]!r},{override[1]!r}")
        ranges[:] = (d_min, d_max)
        return DepthRanges(ranges, ["override"] * n, num_valid)
    origins = ["none"] * n
    warnings: list[str] = []
    errors: list[str] = []
    lo_pct, hi_pct = cfg.percentiles
    m_lo, m_hi = cfg.margins
    for i, d in enumerate(valid):
        if d.size >= cfg.min_points:
            lo, hi = np.percentile(d, [lo_pct, hi_pct])
            d_max = m_hi * hi
            d_min = _clamp(m_lo * lo, d_max, cfg, names[i], warnings)
            if math.isfinite(d_max) and 0.0 < d_min < d_max:
                ranges[i] = (d_min, d_max)
                origins[i] = "points"
            else:  # degenerate (e.g. under/overflowing depths): treat like a view without points
                warnings.append(f"{names[i]}: degenerate depth range [{d_min:.6g}, {d_max:.6g}] ignored")
    for i in range(n):
        if origins[i] == "points":
            continue
        donors = [j for j in (sources[i] if sources is not None else []) if origins[j] == "points"]
        if donors:
            ranges[i] = (ranges[donors, 0].min(), ranges[donors, 1].max())
            origins[i] = "neighbours"
            warnings.append(
                f"{names[i]}: only {num_valid[i]} observed points in front of the camera (< {cfg.min_points}); "
                f"depth range taken from source views {', '.join(names[j] for j in donors)}"
            )
            continue
        msg = (
            f"{names[i]}: only {num_valid[i]} observed points in front of the camera (< {cfg.min_points}) "
            "and no source view with a depth range; give --depth-range MIN,MAX"
        )
        if strict:
            raise InputError(msg)
        errors.append(msg)
    return DepthRanges(ranges, origins, num_valid, warnings, errors)


def observed_depths(scene: "Scene") -> list[np.ndarray]:
    """z-depths of each view's observed points: ``N`` arrays ``[M_i]`` float64."""
    out = []
    for view in scene.views:
        X = torch.from_numpy(np.ascontiguousarray(scene.points[view.point_indices], np.float64)).reshape(1, -1, 3)
        R = torch.from_numpy(np.asarray(view.R, np.float64)).reshape(1, 3, 3)
        t = torch.from_numpy(np.asarray(view.t, np.float64)).reshape(1, 3)
        out.append(transform(X, R, t)[0, :, 2].numpy())
    return out


def camera_centers(scene: "Scene") -> np.ndarray:
    """``[N, 3]`` float64 camera centres of the scene's views."""
    if not scene.views:
        return np.zeros((0, 3))
    R = torch.from_numpy(np.stack([np.asarray(v.R, np.float64) for v in scene.views]))
    t = torch.from_numpy(np.stack([np.asarray(v.t, np.float64) for v in scene.views]))
    return camera_center(R, t).numpy()


@dataclass
class ViewPlan:
    """Source views and depth ranges of every view of a scene (indices into ``scene.views``)."""

    scores: np.ndarray
    """``[N, N]`` float64 pair scores."""
    sources: list[list[int]]
    """Per reference view: its source views, best first."""
    depth: DepthRanges
    """Per-view depth ranges."""


def plan_views(
    scene: "Scene",
    config: ViewSelectionConfig | None = None,
    depth_range: tuple[float, float] | None = None,
    strict: bool = True,
) -> ViewPlan:
    """Scores, source views and depth ranges for every view of ``scene``.

    Args:
        scene: an :class:`ibmvs.scene.Scene`.
        config: selection settings.
        depth_range: ``(d_min, d_max)`` override for every view.
        strict: raise :class:`InputError` for a view without any depth range (else report it in
            ``plan.depth.errors``).
    """
    cfg = (config or ViewSelectionConfig()).validate()
    obs = [v.point_indices for v in scene.views]
    scores = view_scores(camera_centers(scene), scene.points, obs, cfg)
    sources = select_source_views(scores, cfg.num_src)
    ranges = depth_ranges(
        observed_depths(scene), sources, cfg, [v.name for v in scene.views], override=depth_range, strict=strict
    )
    return ViewPlan(scores, sources, ranges)


def geometric_sources(centers: np.ndarray, axes: np.ndarray, num_src: int, max_angle_deg: float = 60.0) -> list[list[int]]:
    """Source views from the camera poses alone, for scenes without shared sparse points.

    Candidates are the views whose optical axis is within ``max_angle_deg`` of the reference's;
    they are ranked by the distance between the camera centres (nearest first), which on rings and
    sweeps picks the neighbouring views.

    Args:
        centers: ``[N, 3]`` camera centres.
        axes: ``[N, 3]`` unit optical axes (third row of each rotation, in world coordinates).
        num_src: sources per view.
    Returns:
        Per view, up to ``num_src`` source indices.
    """
    centers = np.asarray(centers, np.float64)
    axes = np.asarray(axes, np.float64)
    cos_max = math.cos(math.radians(max_angle_deg))
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    out = []
    for i in range(len(centers)):
        ok = [j for j in np.argsort(dist[i], kind="stable") if j != i and axes[i] @ axes[j] >= cos_max and dist[i, j] > 0]
        out.append([int(j) for j in ok[:num_src]])
    return out
