"""Ray intersections with the implicit primitives (height fields, blobs): bracket, then refine.

Along each ray the signed function ``g(s)`` of the surface is sampled at ``steps + 1`` points inside
the primitive's bounding volume; the first sign change is refined by the Illinois variant of
regula falsi (bracketing, superlinear). With the smooth, low-frequency surfaces that the layouts
draw, the root is exact to float rounding (residual < 1e-9 relative in float64). A ray grazing a
silhouette can cross the surface between two samples and miss it. Same interface as
:mod:`.intersect`.
"""
from __future__ import annotations

import torch

from .intersect import _safe, spherical_uv
from .primitives import Blobs, HeightFields

HEIGHTFIELD_STEPS = 40
BLOB_STEPS = 48
REFINEMENTS = 8


def first_root(g_grid, g_point, s0: torch.Tensor, s1: torch.Tensor, steps: int, iters: int = REFINEMENTS) -> torch.Tensor:
    """First root of ``g`` on each ray's interval ``[s0, s1]``.

    Args:
        g_grid: maps ray parameters ``[n, m]`` to ``g`` values ``[n, m]`` (the bracketing samples).
        g_point: maps ``[n]`` parameters to ``[n]`` values (the refinement).
        s0, s1: ``[n]`` interval per ray.
    Returns:
        ``[n]`` root (inf where ``g`` does not change sign on the samples).
    """
    frac = torch.linspace(0.0, 1.0, steps + 1, device=s0.device, dtype=s0.dtype)
    s = s0[:, None] + (s1 - s0)[:, None] * frac  # [n, steps + 1]
    gv = g_grid(s)
    change = (gv[:, :-1] * gv[:, 1:]) <= 0
    has = change.any(dim=1)
    k = change.to(torch.uint8).argmax(dim=1, keepdim=True)  # first sign change
    a, b = s.gather(1, k)[:, 0], s.gather(1, k + 1)[:, 0]
    ga, gb = gv.gather(1, k)[:, 0], gv.gather(1, k + 1)[:, 0]
    for _ in range(iters):
        # Illinois: c = regula-falsi point; the end point kept twice has its value halved
        den = gb - ga
        ok = den != 0
        c = torch.where(ok, (a * gb - b * ga) / torch.where(ok, den, torch.ones_like(den)), 0.5 * (a + b))
        gc = g_point(c)
        flip = gc * gb < 0  # root between c and b: b becomes the other end
        a, ga = torch.where(flip, b, a), torch.where(flip, gb, 0.5 * ga)
        b, gb = c, gc
    return torch.where(has, b, torch.full_like(b, float("inf")))


def _slab(ol, dl, half, t_min):
    """Ray segment inside the box ``|x_local| <= half`` (``half [3]``): ``(s0, s1)`` ``[N]``."""
    dl = _safe(dl)
    t1 = (-half - ol) / dl
    t2 = (half - ol) / dl
    s0 = torch.minimum(t1, t2).max(dim=1).values.clamp_min(t_min)
    s1 = torch.maximum(t1, t2).min(dim=1).values
    return s0, s1


def _nearest_each(n_rays, count, device, dtype, hit_fn):
    """Loop over the ``count`` primitives; ``hit_fn(k) -> t [n_rays]``; nearest ``(t, index)``."""
    best = torch.full((n_rays,), float("inf"), device=device, dtype=dtype)
    best_idx = torch.zeros(n_rays, dtype=torch.long, device=device)
    for k in range(count):
        t = hit_fn(k)
        closer = t < best
        best = torch.where(closer, t, best)
        best_idx = torch.where(closer, torch.full_like(best_idx, k), best_idx)
    return best, best_idx


# ---------------------------------------------------------------- height fields
def heightfields_nearest(hf: HeightFields, o, d, t_min: float):
    def hit(k):
        ol = (o - hf.center[k]) @ hf.frame[k]
        dl = d @ hf.frame[k]
        bound = hf.amp[k].abs().sum() * 1.001 + 1e-9
        half = torch.stack([hf.half[k, 0], hf.half[k, 1], bound])
        s0, s1 = _slab(ol, dl, half, t_min)
        t = torch.full_like(s0, float("inf"))
        sel = torch.nonzero(s0 < s1)[:, 0]
        if sel.numel() == 0:
            return t
        o_s, d_s = ol[sel], dl[sel]
        # along the ray the j-th term's argument is a_j + s b_j: precompute a, b [n, K]
        wave = hf.wave[k]  # [K, 2]
        a = o_s[:, :2] @ wave.T + hf.phase[k]
        b = d_s[:, :2] @ wave.T
        amp = hf.amp[k]
        oz, dz = o_s[:, 2], d_s[:, 2]

        def g_grid(s):  # [n, m]; a loop over the K terms keeps the memory at [n, m]
            f = torch.zeros_like(s)
            for j in range(amp.shape[0]):
                f = f + amp[j] * torch.sin(a[:, j : j + 1] + s * b[:, j : j + 1])
            return oz[:, None] + s * dz[:, None] - f

        def g_point(s):  # [n]
            return oz + s * dz - torch.sin(a + s[:, None] * b) @ amp

        return t.index_copy(0, sel, first_root(g_grid, g_point, s0[sel], s1[sel], HEIGHTFIELD_STEPS))

    return _nearest_each(o.shape[0], len(hf), o.device, o.dtype, hit)


def heightfields_surface(hf: HeightFields, x, idx):
    normal = torch.zeros_like(x)
    uv = torch.zeros_like(x[:, :2])
    for k in range(len(hf)):
        sel = torch.nonzero(idx == k)[:, 0]
        if sel.numel() == 0:
            continue
        xl = (x[sel] - hf.center[k]) @ hf.frame[k]
        c = torch.cos(xl[:, :2] @ hf.wave[k].T + hf.phase[k]) * hf.amp[k]  # [n, K]
        grad = c @ hf.wave[k]  # (f_x, f_y)
        nl = torch.cat([-grad, torch.ones_like(grad[:, :1])], dim=1)
        nl = nl / nl.norm(dim=1, keepdim=True)
        normal[sel] = nl @ hf.frame[k].T
        uv[sel] = xl[:, :2]
    return normal, uv, hf.material[idx]


# ---------------------------------------------------------------- blobs
def blobs_nearest(b: Blobs, o, d, t_min: float):
    def hit(k):
        oc = o - b.center[k]
        bound = b.radius[k] * (1 + b.amp[k].abs().sum()) * 1.001
        a = (d * d).sum(1)
        bq = (oc * d).sum(1)
        disc = a * bound**2 - torch.linalg.cross(oc, d).pow(2).sum(1)
        sq = disc.clamp_min(0).sqrt()
        s0 = ((-bq - sq) / a).clamp_min(t_min)
        s1 = (-bq + sq) / a
        t = torch.full_like(s0, float("inf"))
        sel = torch.nonzero((disc > 0) & (s0 < s1))[:, 0]
        if sel.numel() == 0:
            return t
        o_s, d_s = oc[sel], d[sel]
        # |p(s)|^2 = oo + 2 s od + s^2 dd and w_j . p(s) = ow_j + s dw_j: scalars per ray
        oo = (o_s * o_s).sum(1)
        od = (o_s * d_s).sum(1)
        dd = (d_s * d_s).sum(1)
        ow = o_s @ b.wave[k].T  # [n, K]
        dw = d_s @ b.wave[k].T
        amp, phase, r0 = b.amp[k], b.phase[k], b.radius[k]

        def g_grid(s):  # [n, m]
            rho = (oo[:, None] + s * (2 * od[:, None] + s * dd[:, None])).clamp_min(1e-30).sqrt()
            inv = 1.0 / rho
            r = torch.ones_like(s)
            for j in range(amp.shape[0]):
                r = r + amp[j] * torch.sin((ow[:, j : j + 1] + s * dw[:, j : j + 1]) * inv + phase[j])
            return rho - r0 * r

        def g_point(s):  # [n]
            rho = (oo + s * (2 * od + s * dd)).clamp_min(1e-30).sqrt()
            r = 1.0 + torch.sin((ow + s[:, None] * dw) / rho[:, None] + phase) @ amp
            return rho - r0 * r

        return t.index_copy(0, sel, first_root(g_grid, g_point, s0[sel], s1[sel], BLOB_STEPS))

    return _nearest_each(o.shape[0], len(b), o.device, o.dtype, hit)


def blobs_surface(b: Blobs, x, idx):
    normal = torch.zeros_like(x)
    uv = torch.zeros_like(x[:, :2])
    for k in range(len(b)):
        sel = torch.nonzero(idx == k)[:, 0]
        if sel.numel() == 0:
            continue
        p = x[sel] - b.center[k]
        rho = p.norm(dim=1, keepdim=True).clamp_min(1e-30)
        n = p / rho
        # grad g = n - (r0 / rho) sum_j amp_j cos(w_j . n + phi_j) (w_j - (w_j . n) n)
        w = b.wave[k]  # [K, 3]
        wn = n @ w.T  # [n, K]
        c = torch.cos(wn + b.phase[k]) * b.amp[k]
        acc = c @ w - (c * wn).sum(1, keepdim=True) * n
        grad = n - b.radius[k] / rho * acc
        normal[sel] = grad / grad.norm(dim=1, keepdim=True)
        uv[sel] = spherical_uv(n, b.radius[k].expand(n.shape[0]))
    return normal, uv, b.material[idx]
