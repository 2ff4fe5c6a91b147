"""Geometric consistency of depth maps across views (the filter of MVSNet's fusion), batched torch.

For a reference view ``r`` and each of its source views ``s`` (every reference pixel at once):

1. back-project the pixel ``x_r`` with its depth ``d_r``: ``X_r = d_r K_r^-1 [x_r, 1]``;
2. move it into ``s`` and project: ``x_s = pi(K_s (R_sr X_r + t_sr))``;
3. read the source depth there, ``d_s = D_s(x_s)`` (see ``FusionConfig.interpolation``);
4. back-project ``x_s`` with ``d_s``, move it back into ``r`` and project:
   ``X' = R_rs d_s K_s^-1 [x_s, 1] + t_rs``, ``x' = pi(K_r X')``, ``d' = z(X')``;
5. ``s`` agrees when ``|x' - x_r| < g`` and ``|d' - d_r| / d_r < rel_depth_error``.

The pixel is kept when at least ``S_g`` source views agree; its fused depth is the mean of
``d_r`` and the ``d'`` of the agreeing views (as in MVSNet).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import torch

from ibmvs.fusion.config import FusionConfig
from ibmvs.fusion.diagnostics import FusionDiagnostics
from ibmvs.geometry import backproject, pixel_centers, project, relative_pose, transform


@dataclass
class ViewConsistency:
    """Result of the consistency check of one reference view (``N = H * W`` pixels, row-major)."""

    #: ``[H, W]`` bool: pixel kept.
    mask: torch.Tensor
    #: ``[H, W]``: fused depth of kept pixels, 0 elsewhere.
    fused_depth: torch.Tensor
    #: ``[H, W]`` int32: number of agreeing source views (every pixel, kept or not).
    n_consistent: torch.Tensor
    #: ``[S, H, W]`` bool: source ``sources[k]`` agrees with the pixel.
    agree: torch.Tensor
    #: Source view indices, in the order of ``agree``.
    sources: List[int]
    #: Counts of this view.
    diagnostics: FusionDiagnostics


def check_geometric_consistency(
    depths: torch.Tensor,
    Ks: torch.Tensor,
    Rs: torch.Tensor,
    ts: torch.Tensor,
    neighbours: Sequence[Sequence[int]],
    cfg: FusionConfig,
    confidences: Optional[torch.Tensor] = None,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, FusionDiagnostics]:
    """MVSNet-style geometric-consistency filter of every view's depth map.

    Runs on the device of ``depths``, in its dtype (float32 unless float64 is given); poses are
    combined in float64 first.

    Args:
        depths: ``[V, H, W]`` z-depth maps; values ``<= 0`` or non-finite are invalid.
        Ks: ``[V, 3, 3]`` intrinsics of the depth-map pixel grids (COLMAP convention).
        Rs: ``[V, 3, 3]``, ts: ``[V, 3]``: cam_from_world poses.
        neighbours: per view, the source view indices to check it against (not itself, no repeats).
        cfg: thresholds; validated here.
        confidences: optional ``[V, H, W]``; with ``cfg.confidence_threshold`` set, reference
            pixels below it are dropped.
    Returns:
        ``(mask [V, H, W] bool, fused_depth [V, H, W] (0 where rejected), n_consistent
        [V, H, W] int32 (agreeing source views), diagnostics)`` where ``diagnostics`` is the sum
        over views with the per-view counts in ``diagnostics.per_view``.
    """
    views = consistency_views(depths, Ks, Rs, ts, neighbours, cfg, confidences)
    masks, fused, counts, diags = [], [], [], []
    for v in views:
        masks.append(v.mask)
        fused.append(v.fused_depth)
        counts.append(v.n_consistent)
        diags.append(v.diagnostics)
    return torch.stack(masks), torch.stack(fused), torch.stack(counts), FusionDiagnostics.total(diags)


def consistency_views(depths, Ks, Rs, ts, neighbours, cfg: FusionConfig, confidences=None):
    """Generator of :class:`ViewConsistency`, one per reference view in order (same arguments as
    :func:`check_geometric_consistency`); holds only one view's per-source masks at a time."""
    cfg.validate()
    depths, Ks, Rs, ts, confidences = _check_inputs(depths, Ks, Rs, ts, neighbours, confidences)
    if cfg.confidence_threshold is not None and confidences is None:
        raise ValueError("check_geometric_consistency: cfg.confidence_threshold is set but no confidences were given")
    device, dtype = depths.device, depths.dtype
    K64 = Ks.to(device="cpu", dtype=torch.float64)
    R64 = Rs.to(device="cpu", dtype=torch.float64)
    t64 = ts.to(device="cpu", dtype=torch.float64)
    K = K64.to(device=device, dtype=dtype)
    K_inv = torch.linalg.inv(K64).to(device=device, dtype=dtype)
    return _iter_views(depths, K, K_inv, R64, t64, neighbours, cfg, confidences)


def _iter_views(depths, K, K_inv, R64, t64, neighbours, cfg, confidences):
    V, H, W = depths.shape
    device, dtype = depths.device, depths.dtype
    uv = pixel_centers(H, W, device=device, dtype=dtype).reshape(1, H * W, 2)
    # largest relative depth spread of the four bilinear taps on one surface (a step along x plus
    # one along y, each at most tan(edge_angle) / f)
    tan = math.tan(math.radians(cfg.edge_angle_deg))
    edge_step = [tan * (1.0 / float(k[0, 0]) + 1.0 / float(k[1, 1])) for k in K.cpu()]
    for r in range(V):
        srcs = [int(s) for s in neighbours[r]]
        d_r = depths[r].reshape(-1)
        valid = torch.isfinite(d_r) & (d_r > 0)
        d_r = torch.where(valid, d_r, torch.ones_like(d_r))  # placeholder where invalid (never used)
        tested = valid
        if cfg.confidence_threshold is not None:
            tested = valid & (confidences[r].reshape(-1) >= cfg.confidence_threshold)
        X_r = backproject(uv, d_r.unsqueeze(0), K_inv[r : r + 1])  # [1, N, 3]  step 1

        zeros = torch.zeros(H * W, dtype=torch.int32, device=device)
        n_vis, n_rep, n_dep, n_agree = zeros.clone(), zeros.clone(), zeros.clone(), zeros.clone()
        depth_sum = d_r.clone()
        agree = torch.zeros((len(srcs), H * W), dtype=torch.bool, device=device)
        pair_counts = torch.zeros(4, dtype=torch.int64, device=device)  # not visible, reproj, depth, agree
        for k, s in enumerate(srcs):
            pose = _pair_poses(R64, t64, r, s, device, dtype)
            z_back, visible, reproj_ok, depth_ok = _check_pair(X_r, uv[0], d_r, tested, depths[s], K[r : r + 1],
                                                               K[s : s + 1], K_inv[s : s + 1], pose, cfg,
                                                               edge_step[s])
            a = reproj_ok & depth_ok
            agree[k] = a
            n_vis += visible.int()
            n_rep += reproj_ok.int()
            n_dep += depth_ok.int()
            n_agree += a.int()
            depth_sum = depth_sum + torch.where(a, z_back, torch.zeros_like(z_back))
            pair_counts += torch.stack([(tested & ~visible).sum(), (visible & ~reproj_ok).sum(),
                                        (visible & ~depth_ok).sum(), a.sum()])

        mask = tested & (n_agree >= cfg.min_consistent_views)
        fused = torch.where(mask, depth_sum / (1 + n_agree).to(dtype), torch.zeros_like(d_r))
        diag = _view_diagnostics(valid, tested, mask, n_vis, n_rep, n_dep, pair_counts, len(srcs),
                                 cfg.min_consistent_views)
        yield ViewConsistency(mask=mask.reshape(H, W), fused_depth=fused.reshape(H, W),
                              n_consistent=n_agree.reshape(H, W), agree=agree.reshape(len(srcs), H, W),
                              sources=srcs, diagnostics=diag)


def _pair_poses(R64, t64, r: int, s: int, device, dtype):
    """``(R_sr, t_sr, R_rs, t_rs)`` between views ``r`` and ``s``, combined in float64 and then cast,
    each with a leading batch dimension of 1."""
    R_sr, t_sr = relative_pose(R64[r], t64[r], R64[s], t64[s])
    R_rs, t_rs = relative_pose(R64[s], t64[s], R64[r], t64[r])
    return tuple(a.to(device=device, dtype=dtype).unsqueeze(0) for a in (R_sr, t_sr, R_rs, t_rs))


def _check_pair(X_r, uv_r, d_r, tested, depth_s, K_r, K_s, K_inv_s, pose, cfg: FusionConfig,
                edge_step_s: float):
    """Steps 2-5 of the module docstring for a reference view ``r`` against a source ``s``, every pixel.

    ``X_r`` is ``[1, N, 3]``, ``uv_r`` ``[N, 2]``, ``d_r`` and ``tested`` ``[N]``, ``depth_s``
    ``[H, W]``; ``K_r``, ``K_s`` and ``K_inv_s`` are ``[1, 3, 3]``. Returns
    ``(z_back, visible, reproj_ok, depth_ok)``, each ``[N]``: the depth of the round trip in ``r``
    and the three per-pixel tests (``reproj_ok`` and ``depth_ok`` imply ``visible``).
    """
    R_sr, t_sr, R_rs, t_rs = pose
    uv_s, z_s = project(transform(X_r, R_sr, t_sr), K_s)  # step 2
    d_s, ok_s = sample_depth(depth_s, uv_s[0], cfg.interpolation, edge_step_s)  # step 3
    X_back = transform(backproject(uv_s, d_s.unsqueeze(0), K_inv_s), R_rs, t_rs)  # step 4
    uv_back, z_back = project(X_back, K_r)
    uv_back, z_back = uv_back[0], z_back[0]
    visible = tested & (z_s[0] > 0) & ok_s & (z_back > 0)
    reproj_ok = visible & ((uv_back - uv_r).norm(dim=-1) < cfg.reproj_error)  # step 5
    depth_ok = visible & ((z_back - d_r).abs() < cfg.rel_depth_error * d_r)
    return z_back, visible, reproj_ok, depth_ok


def _view_diagnostics(valid, tested, mask, n_vis, n_rep, n_dep, pair_counts, n_sources: int,
                      S_g: int) -> FusionDiagnostics:
    """One view's counts: every pixel lands in exactly one reason (the first that applies), and
    ``pair_counts`` (not visible, reprojection fail, depth fail, agree) are over source pairs."""
    rejected = tested & ~mask
    not_visible = rejected & (n_vis < S_g)
    rest = rejected & ~not_visible
    reproj_binding = rest & (n_dep >= S_g) & (n_rep < S_g)
    depth_binding = rest & (n_rep >= S_g) & (n_dep < S_g)
    c = torch.stack([
        (~valid).sum(), (valid & ~tested).sum(), not_visible.sum(), reproj_binding.sum(),
        depth_binding.sum(), (rest & ~reproj_binding & ~depth_binding).sum(), mask.sum(),
    ]).tolist()
    p = pair_counts.tolist()
    return FusionDiagnostics(
        total_pixels=valid.numel(), invalid_depth=c[0], low_confidence=c[1], not_visible=c[2], reproj_error=c[3],
        depth_error=c[4], reproj_and_depth_error=c[5], kept=c[6],
        pairs_tested=n_sources * int(tested.sum()), pairs_not_visible=p[0], pairs_reproj_fail=p[1],
        pairs_depth_fail=p[2], pairs_agree=p[3], views_with_too_few_sources=int(n_sources < S_g),
    )


def sample_depth(depth: torch.Tensor, uv: torch.Tensor, interpolation: str = "inverse_depth",
                 max_step: Optional[float] = None):
    """Read a depth map at sub-pixel positions.

    Positions outside the image (``u`` not in ``[0, W)`` or ``v`` not in ``[0, H)``) are invalid.
    Bilinear modes use the four pixel centres around the position (extrapolating linearly in the
    outer half pixel) and need all four valid; ``"inverse_depth"`` interpolates ``1/d``,
    ``"depth"`` interpolates ``d``; ``"nearest"`` reads the pixel the position lies in. With
    ``max_step``, four taps that span more than it (``max / min > 1 + max_step``) straddle a depth
    edge and the reading is invalid: interpolating there would invent depths between the two
    surfaces, which agree with points floating between them.

    Args:
        depth: ``[H, W]``; values ``<= 0`` or non-finite are invalid.
        uv: ``[N, 2]`` pixel coordinates (COLMAP convention: pixel centres at ``j + 0.5``).
        interpolation: ``"inverse_depth"``, ``"depth"`` or ``"nearest"``.
        max_step: relative depth spread of the taps beyond which they count as an edge.
    Returns:
        ``(d [N], ok [N] bool)``; ``d`` is 0 where not ``ok``.
    """
    H, W = depth.shape
    u = torch.nan_to_num(uv[:, 0], nan=-1.0, posinf=-1.0, neginf=-1.0)
    v = torch.nan_to_num(uv[:, 1], nan=-1.0, posinf=-1.0, neginf=-1.0)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    flat = depth.reshape(-1)
    valid = torch.isfinite(flat) & (flat > 0)
    if interpolation == "nearest":
        idx = v.floor().clamp(0, H - 1).long() * W + u.floor().clamp(0, W - 1).long()
        ok = inside & valid[idx]
        d = flat[idx]
    elif interpolation in ("inverse_depth", "depth"):
        x, y = u - 0.5, v - 0.5
        x0 = x.floor().clamp(0, max(W - 2, 0))
        y0 = y.floor().clamp(0, max(H - 2, 0))
        wx, wy = x - x0, y - y0
        x0, y0 = x0.long(), y0.long()
        x1, y1 = (x0 + 1).clamp(max=W - 1), (y0 + 1).clamp(max=H - 1)
        taps = [y0 * W + x0, y0 * W + x1, y1 * W + x0, y1 * W + x1]
        ok = inside
        for idx in taps:
            ok = ok & valid[idx]
        safe = torch.where(valid, flat, torch.ones_like(flat))
        values = 1.0 / safe if interpolation == "inverse_depth" else safe
        q00, q01, q10, q11 = (values[idx] for idx in taps)
        q = (1 - wy) * ((1 - wx) * q00 + wx * q01) + wy * ((1 - wx) * q10 + wx * q11)
        ok = ok & (q > 0)
        d = 1.0 / torch.where(ok, q, torch.ones_like(q)) if interpolation == "inverse_depth" else q
        if max_step is not None:
            spread = torch.stack([safe[idx] for idx in taps])
            ok = ok & (spread.max(0).values <= (1 + max_step) * spread.min(0).values)
    else:
        raise ValueError(f"sample_depth: unknown interpolation {interpolation!r}")
    return torch.where(ok, d, torch.zeros_like(d)), ok


def _check_inputs(depths, Ks, Rs, ts, neighbours, confidences):
    """Shape checks at the public boundary; returns the tensors on the device of ``depths``."""
    depths = torch.as_tensor(depths)
    if depths.dim() != 3:
        raise ValueError(f"fusion: depths must be [V, H, W], got {tuple(depths.shape)}")
    if depths.dtype not in (torch.float32, torch.float64):
        depths = depths.float()
    V, H, W = depths.shape
    if V < 1 or H < 1 or W < 1:
        raise ValueError(f"fusion: depths must be a non-empty [V, H, W], got {tuple(depths.shape)}")
    Ks, Rs, ts = (torch.as_tensor(a) for a in (Ks, Rs, ts))
    for name, a, shape in (("Ks", Ks, (V, 3, 3)), ("Rs", Rs, (V, 3, 3)), ("ts", ts, (V, 3))):
        if tuple(a.shape) != shape:
            raise ValueError(f"fusion: {name} must be {list(shape)}, got {tuple(a.shape)}")
    if confidences is not None:
        confidences = torch.as_tensor(confidences).to(depths.device)
        if tuple(confidences.shape) != (V, H, W):
            raise ValueError(f"fusion: confidences must be [{V}, {H}, {W}], got {tuple(confidences.shape)}")
    if len(neighbours) != V:
        raise ValueError(f"fusion: neighbours must have one list per view ({V}), got {len(neighbours)}")
    for r, srcs in enumerate(neighbours):
        srcs = [int(s) for s in srcs]
        if any(s < 0 or s >= V or s == r for s in srcs) or len(set(srcs)) != len(srcs):
            raise ValueError(f"fusion: neighbours[{r}] = {srcs} must be distinct view indices in [0, {V}) "
                             f"other than {r}")
    return depths, Ks, Rs, ts, confidences
