"""Depth-map accuracy against ground truth: relative error, threshold shares, completeness.

Definitions (per view, and pixel-weighted over a set of views):

* A pixel is **valid** when its ground-truth depth ``g`` is finite and ``> 0`` (and the optional
  mask is set). Only valid pixels are evaluated.
* A valid pixel is **predicted** when the predicted depth ``d`` is finite and ``> 0``; otherwise it
  is **missing** (COLMAP writes 0 for "no estimate").
* ``abs_rel`` = mean of ``|d - g| / g`` over the *predicted* pixels only; ``completeness`` =
  predicted / valid and ``missing`` = 1 - completeness say how many pixels that mean left out.
  (A mean over an infinite error would be meaningless, so missing pixels are reported as a share
  instead of being folded into the mean.)
* ``under[t]`` = share of the *valid* pixels with relative error strictly below ``t``; a missing
  pixel counts as an infinite error, i.e. it never counts as under any threshold. So a method
  cannot gain on these shares by leaving pixels out.
* The inverse-depth variant uses ``|1/d - 1/g| / (1/g)`` (= ``|d - g| / d``) in place of
  ``|d - g| / g``: ``inv_abs_rel`` and ``inv_under[t]``.

Predicted and ground-truth maps of different sizes: by default the prediction is resized to the
ground-truth size by nearest neighbour, sampling for each ground-truth pixel centre
``(j + 0.5, i + 0.5)`` the prediction pixel that contains the same point in normalised image
coordinates (the pixel convention of :mod:`ibmvs.geometry`). This matches maps that COLMAP
(``max_image_size``) or our pipeline computed at a lower resolution. Sizes that no single scale
factor explains (each side within one pixel of rounding) are refused with an :class:`~ibmvs.errors.InputError`, as is any size
mismatch when ``resize="refuse"``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np

from ibmvs.errors import FormatError, InputError

#: Default relative-error thresholds (1 %, 2 %, 5 %).
DEFAULT_THRESHOLDS = (0.01, 0.02, 0.05)

#: File endings that hold one depth map, per format; COLMAP dense maps by ``kind``.
_COLMAP_SUFFIXES = {"geometric": ".geometric.bin", "photometric": ".photometric.bin"}
_OTHER_SUFFIXES = (".pfm", ".npy")

#: Image extensions that may sit inside a map name (COLMAP: ``<image name>.geometric.bin``).
_IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")


@dataclasses.dataclass
class DepthEvalConfig:
    """Settings of a depth-map evaluation (``ibmvs eval depth``)."""

    kind: str = "geometric"
    """Which COLMAP dense map to read where both exist: ``geometric`` or ``photometric``."""

    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    """Relative-error thresholds for the ``under`` shares, e.g. ``(0.01, 0.02, 0.05)``."""

    resize: str = "nearest"
    """Prediction of another size than the GT: ``nearest`` (resize it) or ``refuse`` (error)."""

    def validate(self) -> None:
        """Raises :class:`InputError` (one line) for an impossible setting."""
        if self.kind not in _COLMAP_SUFFIXES:
            raise InputError(f"--kind: expected geometric or photometric, got {self.kind!r}")
        if self.resize not in ("nearest", "refuse"):
            raise InputError(f"--resize: expected nearest or refuse, got {self.resize!r}")
        _check_thresholds(self.thresholds)


def _check_thresholds(thresholds) -> tuple[float, ...]:
    ts = tuple(float(t) for t in thresholds)
    if not ts or any(not math.isfinite(t) or t <= 0 for t in ts):
        raise InputError(f"thresholds must be positive finite numbers, got {list(thresholds)}")
    return ts


def threshold_label(t: float) -> str:
    """``0.01 -> "1%"``: the key of a threshold in ``under`` / ``inv_under``."""
    return f"{t * 100:g}%"


# --------------------------------------------------------------------------------------------
# Metrics of one pair of maps


def _as_map(a, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise InputError(f"{what}: expected a depth map [H, W], got shape {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise InputError(f"{what}: expected real numbers, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _depth_sums(pred, gt, mask, thresholds) -> dict:
    """Counts and sums from which the metrics of one map (or of many, added up) follow."""
    pred = _as_map(pred, "prediction")
    gt = _as_map(gt, "ground truth")
    if pred.shape != gt.shape:
        raise InputError(f"prediction {list(pred.shape)} and ground truth {list(gt.shape)} differ in size")
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gt.shape:
            raise InputError(f"mask {list(mask.shape)} and ground truth {list(gt.shape)} differ in size")
        valid &= mask.astype(bool)
    g = gt[valid]
    d = pred[valid]
    have = np.isfinite(d) & (d > 0)
    g, d = g[have], d[have]
    err = np.abs(d - g)
    rel = err / g  # |d - g| / g
    inv_rel = err / d  # |1/d - 1/g| / (1/g) = |g - d| / d
    return {
        "num_valid": int(valid.sum()),
        "num_predicted": int(have.sum()),
        "sum_rel": float(rel.sum()),
        "sum_inv_rel": float(inv_rel.sum()),
        "count_under": [int((rel < t).sum()) for t in thresholds],
        "count_inv_under": [int((inv_rel < t).sum()) for t in thresholds],
    }


def _add_sums(a: dict, b: dict) -> dict:
    return {
        k: [x + y for x, y in zip(a[k], b[k])] if isinstance(a[k], list) else a[k] + b[k] for k in a
    }


def _finish(s: dict, thresholds) -> dict:
    nv, npred = s["num_valid"], s["num_predicted"]

    def share(n, total):
        return n / total if total else math.nan

    return {
        "num_valid": nv,
        "num_predicted": npred,
        "completeness": share(npred, nv),
        "missing": share(nv - npred, nv),
        "abs_rel": share(s["sum_rel"], npred),
        "under": {threshold_label(t): share(c, nv) for t, c in zip(thresholds, s["count_under"])},
        "inv_abs_rel": share(s["sum_inv_rel"], npred),
        "inv_under": {threshold_label(t): share(c, nv) for t, c in zip(thresholds, s["count_inv_under"])},
    }


def depth_metrics(pred, gt, mask=None, thresholds=DEFAULT_THRESHOLDS) -> dict:
    """Relative-error metrics of one predicted depth map against its ground truth.

    Args:
        pred: ``[H, W]`` (or ``[H, W, 1]``) predicted z-depth; ``<= 0`` or non-finite = missing.
        gt: ``[H, W]`` (or ``[H, W, 1]``) ground-truth z-depth; ``<= 0`` or non-finite = no GT.
        mask: optional ``[H, W]`` boolean map; pixels where it is False are ignored.
        thresholds: relative-error thresholds, e.g. ``(0.01, 0.02, 0.05)``.

    Returns:
        ``{"num_valid", "num_predicted", "completeness", "missing", "abs_rel",
        "under": {"1%": share, ...}, "inv_abs_rel", "inv_under": {...}}`` (floats; NaN where the
        denominator is 0). See the module docstring for the exact definitions.

    Raises:
        InputError: shapes that are not ``[H, W]`` or that differ.

    Example:
        >>> g = np.full((2, 2), 10.0)
        >>> depth_metrics(g * 1.015, g)["under"]
        {'1%': 0.0, '2%': 1.0, '5%': 1.0}
    """
    thresholds = _check_thresholds(thresholds)
    return _finish(_depth_sums(pred, gt, mask, thresholds), thresholds)


def pooled_depth_metrics(preds, gts, masks=None, thresholds=DEFAULT_THRESHOLDS) -> tuple[dict, list[dict]]:
    """:func:`depth_metrics` of several views, per view and pooled over all their pixels.

    The pooled metrics add the counts and error sums of the views, so they equal
    :func:`depth_metrics` of all pixels at once (shares weighted by each view's valid GT pixels,
    ``abs_rel`` by its predicted pixels).

    Args:
        preds, gts: sequences of ``[H_i, W_i]`` depth maps (as for :func:`depth_metrics`).
        masks: optional sequence of ``[H_i, W_i]`` boolean maps (or None).
        thresholds: relative-error thresholds.

    Returns:
        ``(pooled, per_view)``: metrics dicts as from :func:`depth_metrics`.
    """
    ts = _check_thresholds(thresholds)
    masks = [None] * len(preds) if masks is None else list(masks)
    if not len(preds) == len(gts) == len(masks) or not len(preds):
        raise ValueError(f"pooled depth metrics need as many predictions as GT maps (and masks), at least one; "
                         f"got {len(preds)}, {len(gts)}, {len(masks)}")
    sums = [_depth_sums(p, g, m, ts) for p, g, m in zip(preds, gts, masks)]
    return _finish(functools.reduce(_add_sums, sums), ts), [_finish(s, ts) for s in sums]


def resize_nearest(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of ``[h, w]`` to ``[height, width]`` by pixel centres.

    Output pixel ``(i, j)`` takes input pixel ``(floor((i + 0.5) h / height),
    floor((j + 0.5) w / width))``: the one containing the same point of the image (corner
    convention of :mod:`ibmvs.geometry`). Invalid values stay invalid (no interpolation).
    """
    h, w = depth.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return depth[rows[:, None], cols[None, :]]


def _same_aspect(h: int, w: int, ref_h: int, ref_w: int) -> bool:
    """Whether ``h x w`` can be ``ref_h x ref_w`` scaled by one factor, each side rounded or
    truncated to whole pixels (within one pixel)."""
    lo = max((h - 1) / ref_h, (w - 1) / ref_w)
    hi = min((h + 1) / ref_h, (w + 1) / ref_w)
    return lo <= hi


def _match_size(pred: np.ndarray, gt_shape, resize: str, name: str) -> np.ndarray:
    (hp, wp), (hg, wg) = pred.shape[:2], gt_shape[:2]
    if (hp, wp) == (hg, wg):
        return pred
    if resize == "refuse":
        raise InputError(f"view {name}: prediction is {wp}x{hp} but ground truth is {wg}x{hg} (resize refused)")
    if not (_same_aspect(hp, wp, hg, wg) or _same_aspect(hg, wg, hp, wp)):
        raise InputError(
            f"view {name}: prediction {wp}x{hp} and ground truth {wg}x{hg} have different aspect ratios"
        )
    return resize_nearest(pred, hg, wg)


# --------------------------------------------------------------------------------------------
# Folders of maps


def _read_map(path: Path) -> np.ndarray:
    """One depth map as float64 ``[H, W]`` from a COLMAP ``.bin``, ``.pfm`` or ``.npy`` file."""
    name = path.name
    if name.endswith(".bin"):
        from ibmvs.io.dense import read_dense_map

        a = np.asarray(read_dense_map(path))
    elif name.endswith(".pfm"):
        from ibmvs.io.pfm import read_pfm

        a = np.asarray(read_pfm(path))
    else:
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise FormatError(path, f"not a readable .npy array ({type(exc).__name__})") from None
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise FormatError(path, f"expected a one-channel depth map, got shape {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise FormatError(path, f"expected a numeric depth map, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _view_key(name: str, kind: str) -> str | None:
    """The view a file holds (``DSC_1.JPG.geometric.bin`` -> ``DSC_1``), or None if not a map."""
    stem = None
    for suffix in (_COLMAP_SUFFIXES[kind],) + _OTHER_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            stem = name[: -len(suffix)]
            break
    if stem is None:
        return None
    lower = stem.lower()
    for ext in _IMAGE_EXTENSIONS:
        if lower.endswith(ext) and len(stem) > len(ext):
            return stem[: -len(ext)]
    return stem


def _list_maps(folder, kind: str, what: str) -> dict[str, Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: {what} folder does not exist")
    # A COLMAP dense workspace: use its depth maps.
    for sub in ("stereo/depth_maps", "depth_maps"):
        if (folder / sub).is_dir():
            folder = folder / sub
            break
    # one map per view: a COLMAP map before .pfm before .npy (``ibmvs synth`` writes both of the
    # latter with the same content); two maps of the same format for one view are an error
    suffixes = (_COLMAP_SUFFIXES[kind],) + _OTHER_SUFFIXES
    rank = lambda p: next(i for i, s in enumerate(suffixes) if p.name.endswith(s))  # noqa: E731
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        key = _view_key(path.name, kind) if path.is_file() else None
        if key is None:
            continue
        if key in found:
            if rank(found[key]) == rank(path):
                raise InputError(f"{folder}: two {what} maps for view {key!r}: {found[key].name} and {path.name}")
            if rank(path) > rank(found[key]):
                continue
        found[key] = path
    return found


def evaluate_depth_dirs(
    pred_dir,
    gt_dir,
    kind: str = "geometric",
    thresholds=DEFAULT_THRESHOLDS,
    resize: str = "nearest",
) -> dict:
    """Evaluates every predicted depth map in a folder against the ground truth of the same view.

    Files are matched by view name across formats: ``<view>[.<image ext>].geometric.bin`` (or
    ``.photometric.bin`` with ``kind="photometric"``; COLMAP dense maps), ``<view>.pfm`` and
    ``<view>.npy``; so ``DSC_1.JPG.geometric.bin`` matches ``DSC_1.pfm``. A folder that is a COLMAP
    dense workspace (has ``stereo/depth_maps/``) is read from there. Views found on one side only
    are listed, not evaluated.

    Args:
        pred_dir: folder of predicted maps.
        gt_dir: folder of ground-truth maps.
        kind: ``geometric`` or ``photometric`` (which COLMAP map to read).
        thresholds: relative-error thresholds.
        resize: ``nearest`` (predictions of another size are resized to the GT size, see the module
            docstring) or ``refuse``.

    Returns:
        ``{"pred_dir", "gt_dir", "kind", "thresholds", "views": {view: metrics},
        "overall": metrics, "unmatched_pred": [views], "unmatched_gt": [views],
        "resized": [views]}``; each ``metrics`` as from :func:`depth_metrics`; ``overall`` is
        pixel-weighted (counts and error sums added over the views).

    Raises:
        InputError: a missing folder, no view in common, an unreadable map, a size mismatch that
            cannot be resized.
    """
    cfg = DepthEvalConfig(kind=kind, thresholds=tuple(thresholds), resize=resize)
    cfg.validate()
    ts = _check_thresholds(cfg.thresholds)
    preds = _list_maps(pred_dir, kind, "prediction")
    gts = _list_maps(gt_dir, kind, "ground-truth")
    for found, folder in ((preds, pred_dir), (gts, gt_dir)):
        if not found:
            endings = ", ".join((_COLMAP_SUFFIXES[kind],) + _OTHER_SUFFIXES)
            raise InputError(f"{folder}: no depth maps found (looked for {endings}; see --kind)")
    common = sorted(set(preds) & set(gts))
    if not common:
        raise InputError(
            f"{pred_dir}: no depth map whose view matches one in {gt_dir} "
            f"({len(preds)} predicted, {len(gts)} ground-truth maps found)"
        )
    views, resized, sums = {}, [], []
    for view in common:
        gt = _read_map(gts[view])
        pred = _read_map(preds[view])
        if pred.shape != gt.shape:
            pred = _match_size(pred, gt.shape, resize, view)
            resized.append(view)
        sums.append(_depth_sums(pred, gt, None, ts))
        views[view] = _finish(sums[-1], ts)
    return {
        "pred_dir": str(pred_dir),
        "gt_dir": str(gt_dir),
        "kind": kind,
        "thresholds": list(ts),
        "views": views,
        "overall": _finish(functools.reduce(_add_sums, sums), ts),
        "unmatched_pred": sorted(set(preds) - set(gts)),
        "unmatched_gt": sorted(set(gts) - set(preds)),
        "resized": resized,
    }
