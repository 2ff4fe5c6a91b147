"""Ray intersections with the implicit primitives (height fields, blobs) by bracketing and bisection.

Along each ray the signed function ``g(s)`` of the surface is sampled at ``steps + 1`` points inside
the primitive's bounding volume; the first sign change is refined by bisection and a final secant
step. With the smooth, low-frequency surfaces that the layouts draw, the depth error is far below
``1e-5`` relative (float32 rounding dominates). Same interface as :mod:`.intersect`.
"""
from __future__ import annotations

import torch

from .intersect import _safe, spherical_uv
from .primitives import Blobs, HeightFields

HEIGHTFIELD_STEPS = 32
BLOB_STEPS = 32
BISECTIONS = 18


def first_root(g_fn, s0: torch.Tensor, s1: torch.Tensor, steps: int, iters: int = BISECTIONS) -> torch.Tensor:
    """First root of ``g`` on each ray's interval ``[s0, s1]``.

    Args:
        g_fn: maps ray parameters ``[n, m]`` to ``g`` values ``[n, m]``.
        s0, s1: ``[n]`` interval per ray.
    Returns:
        ``[n]`` root (inf where ``g`` does not change sign on the samples).
    """
    frac = torch.linspace(0.0, 1.0, steps + 1, device=s0.device, dtype=s0.dtype)
    s = s0[:, None] + (s1 - s0)[:, None] * frac  # [n, steps + 1]
    gv = g_fn(s)
    change = (gv[:, :-1] * gv[:, 1:]) <= 0
    has = change.any(dim=1)
    k = change.to(torch.uint8).argmax(dim=1, keepdim=True)  # first sign change
    lo, hi = s.gather(1, k)[:, 0], s.gather(1, k + 1)[:, 0]
    g_lo, g_hi = gv.gather(1, k)[:, 0], gv.gather(1, k + 1)[:, 0]
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        g_mid = g_fn(mid[:, None])[:, 0]
        keep_hi = g_mid * g_lo > 0  # root in [mid, hi]
        lo = torch.where(keep_hi, mid, lo)
        g_lo = torch.where(keep_hi, g_mid, g_lo)
        hi = torch.where(keep_hi, hi, mid)
        g_hi = torch.where(keep_hi, g_hi, g_mid)
    denom = g_hi - g_lo
    w = torch.where(denom.abs() > 0, -g_lo / torch.where(denom == 0, torch.ones_like(denom), denom), torch.full_like(lo, 0.5))
    t = lo + w.clamp(0.0, 1.0) * (hi - lo)
    return torch.where(has, t, torch.full_like(t, float("inf")))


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
def heightfield_height(hf: HeightFields, k, x, y):
    """``f(x, y)`` of sheet ``k`` for local coordinates of any (equal) shape."""
    f = torch.zeros_like(x)
    for j in range(hf.amp.shape[1]):
        f = f + hf.amp[k, j] * torch.sin(hf.wave[k, j, 0] * x + hf.wave[k, j, 1] * y + hf.phase[k, j])
    return f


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

        def g(s):
            px = o_s[:, 0:1] + s * d_s[:, 0:1]
            py = o_s[:, 1:2] + s * d_s[:, 1:2]
            pz = o_s[:, 2:3] + s * d_s[:, 2:3]
            return pz - heightfield_height(hf, k, px, py)

        return t.index_copy(0, sel, first_root(g, s0[sel], s1[sel], HEIGHTFIELD_STEPS))

    return _nearest_each(o.shape[0], len(hf), o.device, o.dtype, hit)


def heightfields_surface(hf: HeightFields, x, idx):
    normal = torch.zeros_like(x)
    uv = torch.zeros_like(x[:, :2])
    for k in range(len(hf)):
        sel = torch.nonzero(idx == k)[:, 0]
        if sel.numel() == 0:
            continue
        xl = (x[sel] - hf.center[k]) @ hf.frame[k]
        fx = torch.zeros_like(xl[:, 0])
        fy = torch.zeros_like(xl[:, 0])
        for j in range(hf.amp.shape[1]):
            c = hf.amp[k, j] * torch.cos(hf.wave[k, j, 0] * xl[:, 0] + hf.wave[k, j, 1] * xl[:, 1] + hf.phase[k, j])
            fx = fx + c * hf.wave[k, j, 0]
            fy = fy + c * hf.wave[k, j, 1]
        nl = torch.stack([-fx, -fy, torch.ones_like(fx)], dim=1)
        nl = nl / nl.norm(dim=1, keepdim=True)
        normal[sel] = nl @ hf.frame[k].T
        uv[sel] = xl[:, :2]
    return normal, uv, hf.material[idx]


# ---------------------------------------------------------------- blobs
def _blob_radius(b: Blobs, k, n):
    """Surface radius in unit directions ``n [..., 3]``."""
    r = torch.ones_like(n[..., 0])
    for j in range(b.amp.shape[1]):
        r = r + b.amp[k, j] * torch.sin((n * b.wave[k, j]).sum(-1) + b.phase[k, j])
    return b.radius[k] * r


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

        def g(s):
            p = o_s[:, None, :] + s[..., None] * d_s[:, None, :]  # [n, m, 3]
            rho = p.norm(dim=-1).clamp_min(1e-30)
            return rho - _blob_radius(b, k, p / rho[..., None])

        return t.index_copy(0, sel, first_root(g, s0[sel], s1[sel], BLOB_STEPS))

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
        acc = torch.zeros_like(p)
        for j in range(b.amp.shape[1]):
            w = b.wave[k, j]
            wn = (n * w).sum(1, keepdim=True)
            acc = acc + b.amp[k, j] * torch.cos(wn + b.phase[k, j]) * (w - wn * n)
        grad = n - b.radius[k] / rho * acc
        normal[sel] = grad / grad.norm(dim=1, keepdim=True)
        uv[sel] = spherical_uv(n, b.radius[k].expand(n.shape[0]))
    return normal, uv, b.material[idx]
