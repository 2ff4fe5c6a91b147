"""Exact ray intersections with the analytic primitives (rectangles, boxes, spheres, cylinders).

Rays are ``x(t) = o + t d`` with ``o, d [N, 3]``; ``d`` need not be unit length (the renderer uses
``d`` whose camera-frame z is 1, so ``t`` is the z-depth). Each ``*_nearest`` returns the nearest
hit with ``t > t_min`` over the set as ``(t [N] (inf: none), index [N])``; each ``*_surface``
returns, for hit points ``x [N, 3]`` on primitive ``index [N]``, the unit normal (not yet turned
towards the viewer) ``[N, 3]``, surface coordinates ``uv [N, 2]`` (world length units) and the
material index ``[N]``.
"""
from __future__ import annotations

import torch

from .primitives import Boxes, Cylinders, Rects, Spheres

_TINY = 1e-20


def _safe(d: torch.Tensor) -> torch.Tensor:
    return torch.where(d.abs() < _TINY, torch.full_like(d, _TINY), d)


def _inf_like(t: torch.Tensor) -> torch.Tensor:
    return torch.full_like(t, float("inf"))


def _reduce(t: torch.Tensor):
    """``[N, P]`` -> nearest ``(t [N], index [N])``."""
    return t.min(dim=1)


def _to_local(x: torch.Tensor, center: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """``x [N, 3]`` into all P frames: ``[N, P, 3]``."""
    return torch.einsum("npj,pjk->npk", x[:, None, :] - center[None], frame)


def _dir_local(d: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    return torch.einsum("nj,pjk->npk", d, frame)


# ---------------------------------------------------------------- rectangles
def rects_nearest(r: Rects, o, d, t_min: float):
    ol = _to_local(o, r.center, r.frame)  # [N, P, 3]
    dl = _dir_local(d, r.frame)
    t = -ol[..., 2] / _safe(dl[..., 2])
    x = ol[..., 0] + t * dl[..., 0]
    y = ol[..., 1] + t * dl[..., 1]
    ok = (t > t_min) & (x.abs() <= r.half[None, :, 0]) & (y.abs() <= r.half[None, :, 1]) & (dl[..., 2].abs() > _TINY)
    return _reduce(torch.where(ok, t, _inf_like(t)))


def rects_surface(r: Rects, x, idx):
    xl = torch.einsum("nj,njk->nk", x - r.center[idx], r.frame[idx])
    return r.frame[idx][:, :, 2], xl[:, :2], r.material[idx]


# ---------------------------------------------------------------- boxes
def boxes_nearest(b: Boxes, o, d, t_min: float, shadow: bool = False):
    ol = _to_local(o, b.center, b.frame)  # [N, P, 3]
    dl = _safe(_dir_local(d, b.frame))
    h = b.half[None]
    t1 = (-h - ol) / dl
    t2 = (h - ol) / dl
    t_near, ax_near = torch.minimum(t1, t2).max(dim=-1)
    t_far, ax_far = torch.maximum(t1, t2).min(dim=-1)
    # entering through the +h face when moving towards -axis; leaving through +h when moving towards +axis
    d_near = dl.gather(-1, ax_near[..., None])[..., 0]
    d_far = dl.gather(-1, ax_far[..., None])[..., 0]
    face_near = 2 * ax_near + (d_near < 0).long()
    face_far = 2 * ax_far + (d_far > 0).long()
    P = len(b)
    pid = torch.arange(P, device=o.device)[None].expand_as(face_near)
    open_near = b.open[pid, face_near]
    open_far = b.open[pid, face_far]
    overlap = t_near <= t_far
    c_near = overlap & (t_near > t_min) & ~open_near
    c_far = overlap & (t_far > t_min) & ~open_far
    t = torch.where(c_near, t_near, torch.where(c_far, t_far, _inf_like(t_near)))
    if shadow:
        t = torch.where(b.casts_shadow[None], t, _inf_like(t))
    return _reduce(t)


_OTHER_AXES = ((1, 2), (0, 2), (0, 1))


def boxes_surface(b: Boxes, x, idx):
    frame = b.frame[idx]
    xl = torch.einsum("nj,njk->nk", x - b.center[idx], frame)
    rel = xl / b.half[idx]
    ax = rel.abs().argmax(dim=1)
    sgn = torch.sign(rel.gather(1, ax[:, None])[:, 0])
    sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
    normal_local = torch.nn.functional.one_hot(ax, 3).to(x.dtype) * sgn[:, None]
    normal = torch.einsum("nk,njk->nj", normal_local, frame)
    other = torch.tensor(_OTHER_AXES, device=x.device)[ax]  # [N, 2]
    uv = xl.gather(1, other)
    face = 2 * ax + (sgn > 0).long()
    uv = uv + (face.to(x.dtype) * 7.31)[:, None]  # faces show different parts of a texture
    return normal, uv, b.material[idx, face]


# ---------------------------------------------------------------- spheres
def spheres_nearest(s: Spheres, o, d, t_min: float):
    oc = o[:, None, :] - s.center[None]  # [N, P, 3]
    dd = d[:, None, :].expand_as(oc)
    a = (d * d).sum(-1, keepdim=True)  # [N, 1]
    bq = (oc * dd).sum(-1)
    # b^2 - a c = a r^2 - |oc x d|^2 (Lagrange's identity; no cancellation)
    disc = a * s.radius[None] ** 2 - torch.linalg.cross(oc, dd).pow(2).sum(-1)
    sq = disc.clamp_min(0).sqrt()
    t0 = (-bq - sq) / a
    t1 = (-bq + sq) / a
    t = torch.where(t0 > t_min, t0, torch.where(t1 > t_min, t1, _inf_like(t0)))
    return _reduce(torch.where(disc >= 0, t, _inf_like(t)))


def spherical_uv(n: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """``(longitude, colatitude) * radius`` of unit vectors ``n [N, 3]``."""
    u = torch.atan2(n[:, 1], n[:, 0]) * radius
    v = torch.acos(n[:, 2].clamp(-1.0, 1.0)) * radius
    return torch.stack([u, v], dim=1)


def spheres_surface(s: Spheres, x, idx):
    r = s.radius[idx]
    n = (x - s.center[idx]) / r[:, None]
    n = n / n.norm(dim=1, keepdim=True)
    return n, spherical_uv(n, r), s.material[idx]


# ---------------------------------------------------------------- cylinders
def cylinders_nearest(c: Cylinders, o, d, t_min: float):
    ol = _to_local(o, c.center, c.frame)
    dl = _dir_local(d, c.frame)
    ox, oy, oz = ol.unbind(-1)
    dx, dy, dz = dl.unbind(-1)
    r = c.radius[None]
    hh = c.half_height[None]
    a = dx * dx + dy * dy
    bq = ox * dx + oy * dy
    disc = a * r * r - (ox * dy - oy * dx) ** 2
    sq = disc.clamp_min(0).sqrt()
    a_safe = _safe(a)
    side_ok = (disc >= 0) & (a > _TINY)
    cands = []
    for ts in ((-bq - sq) / a_safe, (-bq + sq) / a_safe):
        ok = side_ok & (ts > t_min) & ((oz + ts * dz).abs() <= hh)
        cands.append(torch.where(ok, ts, _inf_like(ts)))
    dz_safe = _safe(dz)
    for zc in (-hh, hh):
        tc = (zc - oz) / dz_safe
        px, py = ox + tc * dx, oy + tc * dy
        ok = (dz.abs() > _TINY) & (tc > t_min) & (px * px + py * py <= r * r)
        cands.append(torch.where(ok, tc, _inf_like(tc)))
    t = torch.stack(cands, dim=-1).min(dim=-1).values
    return _reduce(t)


def cylinders_surface(c: Cylinders, x, idx):
    frame = c.frame[idx]
    xl = torch.einsum("nj,njk->nk", x - c.center[idx], frame)
    r = c.radius[idx]
    hh = c.half_height[idx]
    rho = torch.sqrt(xl[:, 0] ** 2 + xl[:, 1] ** 2)
    side = (rho - r).abs() < (xl[:, 2].abs() - hh).abs()
    sz = torch.sign(xl[:, 2])
    sz = torch.where(sz == 0, torch.ones_like(sz), sz)
    rho_safe = rho.clamp_min(1e-12)
    n_side = torch.stack([xl[:, 0] / rho_safe, xl[:, 1] / rho_safe, torch.zeros_like(rho)], dim=1)
    n_cap = torch.stack([torch.zeros_like(rho), torch.zeros_like(rho), sz], dim=1)
    normal_local = torch.where(side[:, None], n_side, n_cap)
    uv_side = torch.stack([torch.atan2(xl[:, 1], xl[:, 0]) * r, xl[:, 2]], dim=1)
    uv_cap = torch.stack([xl[:, 0] + 3.0 * r * sz, xl[:, 1]], dim=1)
    uv = torch.where(side[:, None], uv_side, uv_cap)
    return torch.einsum("nk,njk->nj", normal_local, frame), uv, c.material[idx]
