"""A synthetic scene (primitive sets, materials, light) and ray casting against all of it."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from . import implicit, intersect
from .primitives import Blobs, Boxes, Cylinders, HeightFields, Rects, Spheres
from .textures import Materials

# kind name -> (nearest, surface) functions
_KINDS = {
    "rects": (intersect.rects_nearest, intersect.rects_surface),
    "boxes": (intersect.boxes_nearest, intersect.boxes_surface),
    "spheres": (intersect.spheres_nearest, intersect.spheres_surface),
    "cylinders": (intersect.cylinders_nearest, intersect.cylinders_surface),
    "heightfields": (implicit.heightfields_nearest, implicit.heightfields_surface),
    "blobs": (implicit.blobs_nearest, implicit.blobs_surface),
}


@dataclass
class Scene:
    """Geometry, appearance and lighting of one synthetic scene (all tensors on one device)."""

    rects: Rects
    boxes: Boxes
    spheres: Spheres
    cylinders: Cylinders
    heightfields: HeightFields
    blobs: Blobs
    materials: Materials
    light_dir: torch.Tensor  # [3] unit vector towards the (directional) light
    ambient: float  # share of ambient light in [0, 1]
    background: torch.Tensor  # [3] radiance where a ray hits nothing
    scale: float  # characteristic length of the scene (world units)

    def to(self, device, dtype=torch.float32) -> "Scene":
        """The scene on ``device`` with floating-point tensors in ``dtype``, moved in a few copies."""
        groups = [getattr(self, name) for name in _KINDS] + [self.materials]
        leaves = [getattr(grp, f.name) for grp in groups for f in fields(grp)] + [self.light_dir, self.background]
        moved = _move_all(leaves, device, dtype)
        out, k = [], 0
        for grp in groups:
            n = len(fields(grp))
            out.append(type(grp)(**{f.name: v for f, v in zip(fields(grp), moved[k : k + n])}))
            k += n
        return Scene(
            *out[:-1], materials=out[-1], light_dir=moved[k], ambient=self.ambient, background=moved[k + 1], scale=self.scale,
        )


def _move_all(tensors: list[torch.Tensor], device, dtype) -> list[torch.Tensor]:
    """Move many small tensors with one host-to-device copy per kind (float, integer, bool)."""
    out: list[torch.Tensor | None] = [None] * len(tensors)
    for kind in ("float", "long", "bool"):
        idx = [i for i, x in enumerate(tensors) if (x.is_floating_point() if kind == "float" else x.dtype == getattr(torch, kind))]
        if not idx:
            continue
        target = dtype if kind == "float" else getattr(torch, kind)
        flat = torch.cat([tensors[i].reshape(-1).to(target) for i in idx]).to(device)
        for i, part in zip(idx, flat.split([tensors[i].numel() for i in idx])):
            out[i] = part.view(tensors[i].shape)
    assert all(x is not None for x in out), "unsupported tensor dtype in a scene"
    return out


@dataclass
class Hit:
    """Nearest intersections of a batch of rays."""

    t: torch.Tensor  # [N] ray parameter (inf: no hit)
    point: torch.Tensor  # [N, 3] world point (meaningless without a hit)
    normal: torch.Tensor  # [N, 3] unit normal turned towards the ray origin (0 without a hit)
    uv: torch.Tensor  # [N, 2] surface coordinates
    material: torch.Tensor  # [N] long (-1: no hit)

    @property
    def valid(self) -> torch.Tensor:
        return self.material >= 0


def nearest_t(scene: Scene, o: torch.Tensor, d: torch.Tensor, t_min: float, shadow: bool = False):
    """Nearest hit over every primitive set: ``(t [N], kind [N] long, index [N] long)``."""
    best = torch.full(o.shape[:1], float("inf"), device=o.device, dtype=o.dtype)
    kind = torch.full(o.shape[:1], -1, device=o.device, dtype=torch.long)
    index = torch.zeros_like(kind)
    for k, (name, (nearest, _)) in enumerate(_KINDS.items()):
        group = getattr(scene, name)
        if len(group) == 0:
            continue
        if name == "boxes":
            t, i = nearest(group, o, d, t_min, shadow=shadow)
        else:
            t, i = nearest(group, o, d, t_min)
        closer = t < best
        best = torch.where(closer, t, best)
        kind = torch.where(closer, torch.full_like(kind, k), kind)
        index = torch.where(closer, i, index)
    return best, kind, index


def cast(scene: Scene, o: torch.Tensor, d: torch.Tensor, t_min: float) -> Hit:
    """Cast rays ``x(t) = o + t d`` (``o, d [N, 3]``) and describe the nearest surfaces hit."""
    t, kind, index = nearest_t(scene, o, d, t_min)
    hit = torch.isfinite(t)
    point = o + torch.where(hit, t, torch.zeros_like(t))[:, None] * d
    normal = torch.zeros_like(o)
    uv = torch.zeros_like(o[:, :2])
    material = torch.full_like(kind, -1)
    for k, (name, (_, surface)) in enumerate(_KINDS.items()):
        sel = torch.nonzero(hit & (kind == k))[:, 0]
        if sel.numel() == 0:
            continue
        n, q, m = surface(getattr(scene, name), point[sel], index[sel])
        normal[sel], uv[sel], material[sel] = n, q, m
    facing = (normal * d).sum(dim=1, keepdim=True) > 0
    normal = torch.where(facing, -normal, normal)
    return Hit(t=t, point=point, normal=normal, uv=uv, material=material)
