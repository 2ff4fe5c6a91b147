"""Point-cloud accuracy against a ground-truth cloud: ETH3D-style shares and DTU-style distances.

ETH3D-style (after the ``multi-view-evaluation`` tool of the ETH3D benchmark), per tolerance ``t``:

* **accuracy**: a reconstructed point is accurate when its nearest GT point is at distance
  ``<= t``. The share of accurate points is computed per voxel and averaged over voxels, so that
  densely reconstructed regions do not dominate.
* **completeness**: a GT point is complete when its nearest reconstructed point is at distance
  ``<= t``; the share is averaged per voxel of the GT points in the same way.
* Voxels: two grids of cubic cells of side ``voxel_size``, the second shifted by half a cell on
  every axis; cell of point ``p`` = ``floor(p / voxel_size + s)`` with ``s = 0`` or ``0.5``. The
  average is taken over all non-empty cells of both grids together (each cell weighs the same).
* **f1** = ``2 P R / (P + R)`` with P = accuracy, R = completeness; 0 when both are 0.

Differences from ETH3D, on purpose:

* ETH3D counts a reconstructed point for accuracy only where the laser scan observed the space
  around it (points in unobserved space are ignored). We have no scanner rays, so **every**
  reconstructed point counts; accuracy is therefore lower or equal to ETH3D's where the GT does
  not cover the whole scene. Crop the reconstruction to the GT's extent before comparing numbers.
* ETH3D's default voxel is 1 cm (its smallest tolerance) for scenes in metres. Our scenes may be
  scale-free (synthetic), so ``voxel_size=None`` means **the smallest tolerance**, which gives
  ETH3D's 1 cm for its tolerance set 1, 2, 5, ... cm. Pass ``voxel_size=0.01`` to copy ETH3D exactly.
* Distances and cell indices are computed in float64 (ETH3D: float32).

DTU-style (as in the DTU MVS benchmark's evaluation): ``mean_accuracy_distance`` = mean distance
from each reconstructed point to its nearest GT point, ``mean_completeness_distance`` = mean
distance from each GT point to its nearest reconstructed point, ``overall_distance`` = their mean.
With ``max_dist`` set (DTU uses 20 mm), distances ``>= max_dist`` are *left out* of the means, as
DTU does, and the shares left out are reported. DTU's observation masks and its downsampling of
the reconstruction to 0.2 mm are not done here.

Nearest neighbours come from :class:`scipy.spatial.cKDTree` (one k=1 query each way, bounded by
the largest distance that matters), and the voxel averages from ``np.unique`` / ``np.bincount``;
a million points each way take seconds.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from ibmvs.errors import InputError

#: Default tolerances (in scene units; ETH3D uses metres and reports 1, 2, 5, 10, 20, 50 cm).
DEFAULT_TOLERANCES = (0.01, 0.02, 0.05)

#: Offsets of the two voxel grids, in cells.
GRID_SHIFTS = (0.0, 0.5)


@dataclasses.dataclass
class CloudEvalConfig:
    """Settings of a point-cloud evaluation (``ibmvs eval cloud``)."""

    tolerances: tuple[float, ...] = DEFAULT_TOLERANCES
    """Distance tolerances for accuracy / completeness / F1, in scene units."""

    voxel_size: float | None = None
    """Side of the averaging voxels; None = the smallest tolerance (ETH3D: 0.01 m)."""

    max_dist: float | None = None
    """DTU-style outlier cap: distances ``>= max_dist`` are left out of the mean distances
    (DTU: 20 mm); None = keep every distance."""

    def validate(self) -> None:
        """Raises :class:`InputError` (one line) for an impossible setting."""
        ts = tuple(self.tolerances)
        if not ts or any(not _positive(t) for t in ts):
            raise InputError(f"tolerances must be positive finite numbers, got {list(ts)}")
        if self.voxel_size is not None and not _positive(self.voxel_size):
            raise InputError(f"voxel size must be a positive finite number, got {self.voxel_size}")
        if self.max_dist is not None and not _positive(self.max_dist):
            raise InputError(f"max distance must be a positive finite number, got {self.max_dist}")


def _positive(x) -> bool:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return False
    return math.isfinite(x) and x > 0


def _as_points(xyz, what: str) -> np.ndarray:
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{what}: expected points [N, 3], got shape {list(a.shape)} ({a.dtype})")
    a = a.astype(np.float64, copy=False)
    bad = int((~np.isfinite(a).all(axis=1)).sum())
    if bad:
        raise InputError(f"{what}: {bad} of {len(a)} points have non-finite coordinates")
    return a


def voxel_cells(xyz: np.ndarray, voxel_size: float, shift: float) -> tuple[np.ndarray, int]:
    """Cell of every point in a grid of side ``voxel_size`` shifted by ``shift`` cells.

    Args:
        xyz: ``[N, 3]`` float64.
        voxel_size: cell side.
        shift: grid offset in cells (0 or 0.5).
    Returns:
        ``(cell [N] int64 in [0, n_cells), n_cells)``: points with equal ``cell`` share a voxel.
    """
    c = np.floor(xyz / voxel_size + shift)
    if c.size and np.abs(c).max() >= 2.0**62:
        raise InputError(f"voxel size {voxel_size} is too small for a cloud of this extent")
    c = c.astype(np.int64)
    if len(c) == 0:
        return np.zeros(0, np.int64), 0
    c -= c.min(axis=0)
    extent = c.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2.0**62:
        key = (c[:, 0] * extent[1] + c[:, 1]) * extent[2] + c[:, 2]
        _, cell = np.unique(key, return_inverse=True)
    else:  # extent too large to pack three indices into one int64
        _, cell = np.unique(c, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    return cell, int(cell.max()) + 1


def voxel_averaged_share(xyz: np.ndarray, hit: np.ndarray, voxel_size: float) -> np.ndarray:
    """Share of points with ``hit``, averaged per voxel over the two half-shifted grids.

    Args:
        xyz: ``[N, 3]`` float64 points.
        hit: ``[T, N]`` bool, one row per tolerance.
        voxel_size: cell side.
    Returns:
        ``[T]`` float64: sum over the non-empty cells of both grids of (hits / points in the
        cell), divided by the number of those cells; 0 when there are no points.
    """
    hit = np.asarray(hit, dtype=np.float64)
    if hit.ndim != 2 or hit.shape[1] != len(xyz):
        raise ValueError(f"hit must be [T, {len(xyz)}], got {list(hit.shape)}")
    if len(xyz) == 0:
        return np.zeros(len(hit))
    total, n_cells = np.zeros(len(hit)), 0
    for shift in GRID_SHIFTS:
        cell, n = voxel_cells(xyz, voxel_size, shift)
        count = np.bincount(cell, minlength=n)
        for k, h in enumerate(hit):
            total[k] += (np.bincount(cell, weights=h, minlength=n) / count).sum()
        n_cells += n
    return total / n_cells


def _nearest_distances(points: np.ndarray, tree: cKDTree | None, bound: float, workers: int) -> np.ndarray:
    """Distance of each point to its nearest neighbour in ``tree``; inf beyond ``bound``."""
    if tree is None or len(points) == 0:
        return np.full(len(points), np.inf)
    # Pad the bound by a few ulps so that a distance equal to a tolerance is still returned.
    d, _ = tree.query(points, k=1, distance_upper_bound=bound * (1 + 1e-12) + 1e-300, workers=workers)
    return np.asarray(d, dtype=np.float64)


def _mean_below(d: np.ndarray, max_dist: float | None) -> tuple[float, float]:
    """(mean of the kept distances, share left out); kept = all, or ``d < max_dist``."""
    if len(d) == 0:
        return math.nan, math.nan
    keep = np.isfinite(d) if max_dist is None else d < max_dist
    n = int(keep.sum())
    return (float(d[keep].mean()) if n else math.nan), 1.0 - n / len(d)


def evaluate_cloud(
    recon_xyz,
    gt_xyz,
    tolerances=DEFAULT_TOLERANCES,
    voxel_size: float | None = None,
    max_dist: float | None = None,
    workers: int = -1,
) -> dict:
    """ETH3D-style accuracy / completeness / F1 and DTU-style mean distances of a point cloud.

    Args:
        recon_xyz: ``[N, 3]`` reconstructed points (N may be 0).
        gt_xyz: ``[M, 3]`` ground-truth points (M >= 1).
        tolerances: distance tolerances (scene units); evaluated in increasing order.
        voxel_size: side of the averaging voxels; None = the smallest tolerance.
        max_dist: DTU outlier cap for the mean distances (distances ``>= max_dist`` left out);
            None = no cap.
        workers: threads for the KD-tree queries (-1 = all cores).

    Returns:
        ``{"num_recon", "num_gt", "voxel_size", "max_dist",
        "per_tolerance": [{"tolerance", "accuracy", "completeness", "f1",
        "accuracy_unweighted", "completeness_unweighted"}, ...],
        "mean_accuracy_distance", "mean_completeness_distance", "overall_distance",
        "accuracy_outlier_share", "completeness_outlier_share"}``. ``*_unweighted`` are plain point
        shares without the voxel averaging. Mean distances are NaN when nothing is left to
        average (e.g. an empty reconstruction).

    Raises:
        InputError: arrays that are not ``[N, 3]``, non-finite points, an empty GT cloud, or a bad
            setting.
    """
    cfg = CloudEvalConfig(tuple(tolerances), voxel_size, max_dist)
    cfg.validate()
    ts = sorted(float(t) for t in cfg.tolerances)
    voxel = float(voxel_size) if voxel_size is not None else ts[0]
    recon = _as_points(recon_xyz, "reconstruction")
    gt = _as_points(gt_xyz, "ground truth")
    if len(gt) == 0:
        raise InputError("ground truth: the cloud has no points")

    # One nearest-neighbour query each way, bounded by the largest distance any metric needs.
    bound = math.inf if max_dist is None else max(ts[-1], float(max_dist))
    gt_tree = cKDTree(gt)
    recon_tree = cKDTree(recon) if len(recon) else None
    d_acc = _nearest_distances(recon, gt_tree, bound, workers)  # [N] recon -> GT
    d_comp = _nearest_distances(gt, recon_tree, bound, workers)  # [M] GT -> recon

    t_col = np.asarray(ts)[:, None]
    acc_hit = d_acc[None, :] <= t_col  # [T, N]
    comp_hit = d_comp[None, :] <= t_col  # [T, M]
    accuracy = voxel_averaged_share(recon, acc_hit, voxel)
    completeness = voxel_averaged_share(gt, comp_hit, voxel)

    per_tol = []
    for k, t in enumerate(ts):
        p, r = float(accuracy[k]), float(completeness[k])
        per_tol.append(
            {
                "tolerance": t,
                "accuracy": p,
                "completeness": r,
                "f1": 0.0 if p <= 0 and r <= 0 else 2 * p * r / (p + r),
                "accuracy_unweighted": float(acc_hit[k].mean()) if len(recon) else 0.0,
                "completeness_unweighted": float(comp_hit[k].mean()),
            }
        )

    mean_acc, acc_out = _mean_below(d_acc, max_dist)
    mean_comp, comp_out = _mean_below(d_comp, max_dist)
    return {
        "num_recon": int(len(recon)),
        "num_gt": int(len(gt)),
        "voxel_size": voxel,
        "max_dist": None if max_dist is None else float(max_dist),
        "per_tolerance": per_tol,
        "mean_accuracy_distance": mean_acc,
        "mean_completeness_distance": mean_comp,
        "overall_distance": (mean_acc + mean_comp) / 2,
        "accuracy_outlier_share": acc_out,
        "completeness_outlier_share": comp_out,
    }
