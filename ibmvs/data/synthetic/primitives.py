"""Primitive sets of a synthetic scene as batched tensors (one dataclass per kind of surface).

Frames are ``world_from_local`` rotations ``frame [P, 3, 3]`` whose columns are the local axes in
world coordinates, so ``x_local = (x - center) @ frame`` and ``v_world = v_local @ frame^T``.
Material entries index :class:`ibmvs.data.synthetic.textures.Materials`.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch


class _TensorGroup:
    """Mixin: ``len()`` and ``to(device, dtype)`` over the dataclass's tensor fields."""

    def __len__(self) -> int:
        return int(getattr(self, fields(self)[0].name).shape[0])

    def to(self, device, dtype=torch.float32):
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device)
        return type(self)(**out)


@dataclass
class Rects(_TensorGroup):
    """Two-sided bounded rectangles: local x/y span the rectangle, local z is its normal."""

    center: torch.Tensor  # [P, 3]
    frame: torch.Tensor  # [P, 3, 3]
    half: torch.Tensor  # [P, 2] half extents along local x, y
    material: torch.Tensor  # [P] long


@dataclass
class Boxes(_TensorGroup):
    """Oriented boxes. Faces ordered (-x, +x, -y, +y, -z, +z); an open face is not there, so a
    box seen from inside with an open face is a room whose ceiling (say) shows the sky."""

    center: torch.Tensor  # [P, 3]
    frame: torch.Tensor  # [P, 3, 3]
    half: torch.Tensor  # [P, 3] half extents
    material: torch.Tensor  # [P, 6] long, per face
    open: torch.Tensor  # [P, 6] bool, per face
    casts_shadow: torch.Tensor  # [P] bool (False for a room's shell)


@dataclass
class Spheres(_TensorGroup):
    center: torch.Tensor  # [P, 3]
    radius: torch.Tensor  # [P]
    material: torch.Tensor  # [P] long


@dataclass
class Cylinders(_TensorGroup):
    """Closed finite cylinders (side and two caps) around local z."""

    center: torch.Tensor  # [P, 3]
    frame: torch.Tensor  # [P, 3, 3]
    radius: torch.Tensor  # [P]
    half_height: torch.Tensor  # [P]
    material: torch.Tensor  # [P] long


@dataclass
class HeightFields(_TensorGroup):
    """Two-sided sheets ``z = f(x, y) = sum_k amp_k sin(wave_k . (x, y) + phase_k)`` in a local frame,
    over the rectangle ``|x| <= half_x, |y| <= half_y``."""

    center: torch.Tensor  # [P, 3]
    frame: torch.Tensor  # [P, 3, 3]
    half: torch.Tensor  # [P, 2]
    amp: torch.Tensor  # [P, K]
    wave: torch.Tensor  # [P, K, 2] (radians per unit length)
    phase: torch.Tensor  # [P, K]
    material: torch.Tensor  # [P] long


@dataclass
class Blobs(_TensorGroup):
    """Star-shaped solids ``|x - c| = radius * (1 + sum_k amp_k sin(wave_k . n + phase_k))``, ``n`` the
    unit direction from the centre; ``sum_k |amp_k| < 1``."""

    center: torch.Tensor  # [P, 3]
    radius: torch.Tensor  # [P]
    amp: torch.Tensor  # [P, K]
    wave: torch.Tensor  # [P, K, 3]
    phase: torch.Tensor  # [P, K]
    material: torch.Tensor  # [P] long
