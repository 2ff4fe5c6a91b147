"""Random scene layouts: an object cluster on a base (DTU-like) and a furnished room (ETH3D-like).

Each layout returns the :class:`Scene` (float64, CPU) and a ``rig`` dict that tells the camera
set-ups where to put the cameras. The world's up axis is +z. Every length is a multiple of a
random scene scale, so the scenes have no fixed metric size.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import sampling as rs
from .primitives import Blobs, Boxes, Cylinders, HeightFields, Rects, Spheres
from .scene import Scene
from .textures import MaterialTable, num_textures

HEIGHTFIELD_TERMS = 4
BLOB_TERMS = 5
#: scene scale (camera distance of the object set-up, about a metre of the room) is log-uniform here
SCALE_RANGE = (0.05, 20.0)

_F64 = torch.float64
_EYE = torch.eye(3, dtype=_F64)


def _vec(*v) -> torch.Tensor:
    return torch.tensor(v, dtype=_F64)


class SceneBuilder:
    """Collects primitives while a layout is drawn; :meth:`build` stacks them into a Scene."""

    def __init__(self, g: torch.Generator, scale: float):
        self.g = g
        self.scale = scale
        self.materials = MaterialTable(g, num_textures())
        self.parts: dict[str, list[dict]] = {k: [] for k in ("rects", "boxes", "spheres", "cylinders", "heightfields", "blobs")}

    def material(self, feature: float, **kw) -> int:
        return self.materials.add(feature, **kw)

    def rect(self, center, frame, half, material):
        self.parts["rects"].append(dict(center=center, frame=frame, half=half, material=material))

    def box(self, center, frame, half, material, open_faces=(), casts_shadow=True):
        mats = list(material) if isinstance(material, (list, tuple)) else [material] * 6
        is_open = torch.zeros(6, dtype=torch.bool)
        for f in open_faces:
            is_open[f] = True
        self.parts["boxes"].append(
            dict(center=center, frame=frame, half=half, material=torch.tensor(mats), open=is_open, casts_shadow=casts_shadow)
        )

    def sphere(self, center, radius, material):
        self.parts["spheres"].append(dict(center=center, radius=radius, material=material))

    def cylinder(self, center, frame, radius, half_height, material):
        self.parts["cylinders"].append(dict(center=center, frame=frame, radius=radius, half_height=half_height, material=material))

    def heightfield(self, center, frame, half, amplitude, material):
        """A bumpy sheet over ``[-half, half]^2``; ``amplitude`` bounds ``|f|``."""
        g = self.g
        K = HEIGHTFIELD_TERMS
        extent = float(half.max())
        amp = rs.uniform(g, 0.3, 1.0, (K,)) * torch.tensor([1.0, 0.6, 0.35, 0.2], dtype=_F64)[:K]
        amp = amp / amp.sum() * amplitude
        wavelength = rs.uniform(g, 0.3, 1.5, (K,)) * extent / torch.arange(1, K + 1, dtype=_F64) ** 0.5
        # keep slopes moderate: amp * |w| <= 0.6
        k_norm = torch.minimum(2 * math.pi / wavelength, 0.6 / amp.clamp_min(1e-12))
        ang = rs.uniform(g, 0, 2 * math.pi, (K,))
        wave = torch.stack([torch.cos(ang), torch.sin(ang)], dim=1) * k_norm[:, None]
        phase = rs.uniform(g, 0, 2 * math.pi, (K,))
        self.parts["heightfields"].append(dict(center=center, frame=frame, half=half, amp=amp, wave=wave, phase=phase, material=material))

    def blob(self, center, radius, material):
        g = self.g
        K = BLOB_TERMS
        amp = rs.uniform(g, -1.0, 1.0, (K,))
        amp = amp / amp.abs().sum() * rs.uniform_f(g, 0.1, 0.35)
        wdir = torch.randn(K, 3, generator=g, dtype=_F64)
        wave = wdir / wdir.norm(dim=1, keepdim=True) * rs.uniform(g, 1.0, 4.0, (K, 1))
        phase = rs.uniform(g, 0, 2 * math.pi, (K,))
        self.parts["blobs"].append(dict(center=center, radius=radius, amp=amp, wave=wave, phase=phase, material=material))

    def _stack(self, name, shapes):
        rows = self.parts[name]
        out = {}
        for key, (shape, dtype) in shapes.items():
            if rows:
                vals = [r[key] if torch.is_tensor(r[key]) else torch.tensor(r[key]) for r in rows]
                out[key] = torch.stack(vals).to(dtype)
            else:
                out[key] = torch.zeros((0,) + shape, dtype=dtype)
        return out

    def build(self, light_dir, ambient: float, background) -> Scene:
        L, B = torch.long, torch.bool
        return Scene(
            rects=Rects(**self._stack("rects", dict(center=((3,), _F64), frame=((3, 3), _F64), half=((2,), _F64), material=((), L)))),
            boxes=Boxes(
                **self._stack(
                    "boxes",
                    dict(center=((3,), _F64), frame=((3, 3), _F64), half=((3,), _F64), material=((6,), L), open=((6,), B), casts_shadow=((), B)),
                )
            ),
            spheres=Spheres(**self._stack("spheres", dict(center=((3,), _F64), radius=((), _F64), material=((), L)))),
            cylinders=Cylinders(
                **self._stack("cylinders", dict(center=((3,), _F64), frame=((3, 3), _F64), radius=((), _F64), half_height=((), _F64), material=((), L)))
            ),
            heightfields=HeightFields(
                **self._stack(
                    "heightfields",
                    dict(center=((3,), _F64), frame=((3, 3), _F64), half=((2,), _F64), amp=((HEIGHTFIELD_TERMS,), _F64),
                         wave=((HEIGHTFIELD_TERMS, 2), _F64), phase=((HEIGHTFIELD_TERMS,), _F64), material=((), L)),
                )
            ),
            blobs=Blobs(
                **self._stack(
                    "blobs",
                    dict(center=((3,), _F64), radius=((), _F64), amp=((BLOB_TERMS,), _F64), wave=((BLOB_TERMS, 3), _F64),
                         phase=((BLOB_TERMS,), _F64), material=((), L)),
                )
            ),
            materials=self.materials.build(),
            light_dir=light_dir / light_dir.norm(),
            ambient=ambient,
            background=background,
            scale=self.scale,
        )


def _light(g, elevation_deg=(20.0, 80.0)):
    el = math.radians(rs.uniform_f(g, *elevation_deg))
    az = rs.uniform_f(g, 0, 2 * math.pi)
    return _vec(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


def _upright_or_random(g, p_random: float) -> torch.Tensor:
    return rs.random_rotation(g) if rs.bernoulli(g, p_random) else rs.rotation_z(rs.uniform_f(g, 0, 2 * math.pi))


def _add_solid(sb: SceneBuilder, g, kind: int, center, size: float, feature: float, p_tilt: float = 0.5):
    """One solid of roughly ``size`` (radius-like) centred at ``center``: 0 sphere, 1 box, 2 cylinder, 3 blob."""
    mat = sb.material(feature)
    if kind == 0:
        sb.sphere(center, size * rs.uniform_f(g, 0.5, 1.0), mat)
    elif kind == 1:
        sb.box(center, _upright_or_random(g, p_tilt), rs.uniform(g, 0.35, 1.0, (3,)) * size, mat)
    elif kind == 2:
        sb.cylinder(center, _upright_or_random(g, p_tilt), size * rs.uniform_f(g, 0.3, 0.7), size * rs.uniform_f(g, 0.5, 1.2), mat)
    else:
        sb.blob(center, size * rs.uniform_f(g, 0.6, 1.0), mat)


def object_layout(g: torch.Generator):
    """An object cluster (radius ``rho``) around the origin, on a base, seen from distance ``scale``.

    With ``rho <= 0.4 scale`` the depths stay roughly within ``[0.55, 1.45] * scale`` (DTU-like).
    """
    s = rs.log_uniform_f(g, *SCALE_RANGE)
    rho = rs.uniform_f(g, 0.28, 0.40) * s
    sb = SceneBuilder(g, s)
    z_base = -rs.uniform_f(g, 0.3, 0.5) * rho
    base = rs.choice(g, (0.25, 0.3, 0.25, 0.2))  # none, plate, disc, bumpy ground
    base_r = rs.uniform_f(g, 0.7, 1.0) * rho
    thick = rs.uniform_f(g, 0.03, 0.1) * rho
    if base == 1:
        sb.box(_vec(0, 0, z_base - thick), rs.rotation_z(rs.uniform_f(g, 0, math.pi)), _vec(base_r, base_r * rs.uniform_f(g, 0.7, 1.0), thick),
               sb.material(rho * 0.1, weights=(0.3, 0.3, 0.2, 0.2)))
    elif base == 2:
        sb.cylinder(_vec(0, 0, z_base - thick), _EYE.clone(), base_r, thick, sb.material(rho * 0.1, weights=(0.3, 0.3, 0.2, 0.2)))
    elif base == 3:
        amp = rs.uniform_f(g, 0.03, 0.08) * rho
        sb.heightfield(_vec(0, 0, z_base - amp), rs.rotation_z(rs.uniform_f(g, 0, math.pi)), _vec(base_r, base_r),
                       amp, sb.material(rho * 0.1))
    # one main object in the middle, then smaller ones around it, resting on (or sunk into) the
    # base or stacked up to the top of the cluster
    for i in range(rs.randint(g, 3, 7)):
        size = rho * (rs.uniform_f(g, 0.45, 0.7) if i == 0 else rs.uniform_f(g, 0.15, 0.4))
        r_xy = (0.15 if i == 0 else 0.65) * rho * math.sqrt(rs.uniform_f(g, 0, 1))
        a = rs.uniform_f(g, 0, 2 * math.pi)
        z = z_base + size * rs.uniform_f(g, 0.3, 1.0) if rs.bernoulli(g, 0.7) else rs.uniform_f(g, z_base + size, 0.7 * rho)
        center = _vec(r_xy * math.cos(a), r_xy * math.sin(a), z)
        _add_solid(sb, g, rs.choice(g, (0.25, 0.3, 0.2, 0.25)), center, size, size * rs.uniform_f(g, 0.1, 0.4))
    background = torch.zeros(3, dtype=_F64) if rs.bernoulli(g, 0.5) else rs.random_color(g, sat=(0.0, 0.3), val=(0.1, 0.6))
    scene = sb.build(_light(g), rs.uniform_f(g, 0.15, 0.45), background)
    rig = dict(kind="object", distance=s, rho=rho, target=_vec(0.0, 0.0, 0.0))
    return scene, rig


def _rect_gap(x, y, r, zone) -> float:
    """Distance from the disc (centre ``x, y``, radius ``r``) to the rectangle ``zone`` (<0: overlap)."""
    x0, x1, y0, y1 = zone
    dx = max(x0 - x, 0.0, x - x1)
    dy = max(y0 - y, 0.0, y - y1)
    return math.hypot(dx, dy) - r


@dataclass
class _Room:
    """What the parts of a room layout share while it is drawn (half extents ``X, Y``, height ``2 Z``)."""

    g: torch.Generator
    sb: SceneBuilder
    s: float
    X: float
    Y: float
    Z: float
    #: ``(x0, x1, y0, y1)``: the camera zone near the wall y = -Y
    zone: tuple[float, float, float, float]

    def place(self, radius: float, tries: int = 25, near: bool = False):
        """Floor position ``(x, y)`` of a footprint of ``radius`` clear of the camera zone and the walls, or None."""
        g, zone = self.g, self.zone
        margin = 0.15 * self.s
        for _ in range(tries):
            if near:  # just beyond the camera zone: strong occlusions, large depth ratios
                x = rs.uniform_f(g, zone[0], zone[1])
                y = zone[3] + radius + rs.uniform_f(g, 0.1, 0.8) * self.s
            else:
                x = rs.uniform_f(g, -self.X + radius, self.X - radius)
                y = rs.uniform_f(g, -self.Y + radius, self.Y - radius)
            if _rect_gap(x, y, radius, zone) > margin and abs(x) + radius < self.X and abs(y) + radius < self.Y:
                return x, y
        return None


def _room_shell(g: torch.Generator, sb: SceneBuilder, s: float, X: float, Y: float, Z: float) -> None:
    """The walls, floor and ceiling (the ceiling or the far wall sometimes left open)."""
    wall = sb.material(0.3 * s, weights=(0.5, 0.2, 0.15, 0.15))
    wall2 = wall if rs.bernoulli(g, 0.6) else sb.material(0.3 * s, weights=(0.4, 0.2, 0.2, 0.2))
    floor = sb.material(0.2 * s, weights=(0.1, 0.3, 0.3, 0.3))
    ceiling = sb.material(0.3 * s, weights=(0.6, 0.2, 0.1, 0.1))
    open_faces = []
    if rs.bernoulli(g, 0.3):
        open_faces.append(5)  # no ceiling: the sky is empty background
    if rs.bernoulli(g, 0.15):
        open_faces.append(3)  # no far wall
    sb.box(_vec(0, 0, Z), _EYE.clone(), _vec(X, Y, Z), [wall, wall, wall2, wall2, floor, ceiling], open_faces, casts_shadow=False)


def _room_furniture(room: _Room) -> list[tuple[float, float, float, float]]:
    """Boxes (cupboards, tables) and columns; returns the boxes' tops ``(x, y, z, half size)``."""
    g, sb, s, Z = room.g, room.sb, room.s, room.Z
    tops = []
    for _ in range(rs.randint(g, 3, 8)):
        hx, hy = rs.uniform_f(g, 0.2, 0.8) * s, rs.uniform_f(g, 0.2, 0.8) * s
        h = min(rs.uniform_f(g, 0.3, 2.0) * s, 2 * Z - 0.2 * s)
        xy = room.place(math.hypot(hx, hy))
        if xy is None:
            continue
        sb.box(_vec(xy[0], xy[1], h / 2), rs.rotation_z(rs.uniform_f(g, 0, math.pi)), _vec(hx, hy, h / 2), sb.material(0.15 * s))
        tops.append((xy[0], xy[1], h, min(hx, hy)))
    for i in range(rs.randint(g, 1, 4)):
        r = rs.uniform_f(g, 0.1, 0.4) * s
        xy = room.place(r, near=(i == 0 and rs.bernoulli(g, 0.7)))
        if xy is None:
            continue
        h = 2 * Z if rs.bernoulli(g, 0.4) else rs.uniform_f(g, 0.3, 1.5) * s
        sb.cylinder(_vec(xy[0], xy[1], h / 2), _EYE.clone(), r, h / 2, sb.material(0.1 * s))
    return tops


def _room_small_objects(room: _Room, tops: list[tuple[float, float, float, float]]) -> None:
    """Spheres and blobs on the furniture's tops or on the floor."""
    g, sb, s = room.g, room.sb, room.s
    for _ in range(rs.randint(g, 0, 3)):
        kind = 0 if rs.bernoulli(g, 0.6) else 3
        if tops and rs.bernoulli(g, 0.6):
            x, y, h, half = tops[rs.randint(g, 0, len(tops) - 1)]
            r = min(half, rs.uniform_f(g, 0.15, 0.4) * s)
            _add_solid(sb, g, kind, _vec(x, y, h + r * 0.9), r, r * 0.3)
        else:
            r = rs.uniform_f(g, 0.15, 0.5) * s
            xy = room.place(r)
            if xy is not None:
                _add_solid(sb, g, kind, _vec(xy[0], xy[1], r), r, r * 0.3)


def _room_relief(room: _Room) -> None:
    """Sometimes a bumpy rug on the floor, or a relief on a side wall."""
    g, sb, s, X, Y, Z = room.g, room.sb, room.s, room.X, room.Y, room.Z
    if not rs.bernoulli(g, 0.6):
        return
    half = rs.uniform(g, 0.5, 1.5, (2,)) * s
    amp = rs.uniform_f(g, 0.02, 0.08) * s
    xy = room.place(float(half.norm()))
    if xy is not None and rs.bernoulli(g, 0.6):
        sb.heightfield(_vec(xy[0], xy[1], amp + 0.01 * s), rs.rotation_z(rs.uniform_f(g, 0, math.pi)), half, amp, sb.material(0.1 * s))
    else:
        side = 1.0 if rs.bernoulli(g, 0.5) else -1.0
        frame = torch.stack([_vec(0, -side, 0), _vec(0, 0, 1), _vec(-side, 0, 0)], dim=1)  # local z faces the room
        half = torch.minimum(half, _vec(Y * 0.8, Z * 0.8))
        sb.heightfield(_vec(side * (X - amp - 0.01 * s), rs.uniform_f(g, 0, 0.5) * Y, Z), frame, half, amp, sb.material(0.1 * s))


def _room_posters(room: _Room) -> None:
    """Up to three posters on the far wall or the side walls."""
    g, sb, s, X, Y, Z = room.g, room.sb, room.s, room.X, room.Y, room.Z
    for _ in range(rs.randint(g, 0, 3)):
        wall_id = rs.randint(g, 0, 2)
        hw, hh = rs.uniform_f(g, 0.3, 1.0) * s, rs.uniform_f(g, 0.3, 0.8) * s
        zc = rs.uniform_f(g, hh + 0.2 * s, 2 * Z - hh - 0.1 * s) if 2 * Z > 2 * hh + 0.3 * s else Z
        mat = sb.material(0.05 * s, weights=(0.0, 0.2, 0.2, 0.6))
        if wall_id == 0:
            frame = torch.stack([_vec(1, 0, 0), _vec(0, 0, 1), _vec(0, -1, 0)], dim=1)
            sb.rect(_vec(rs.uniform_f(g, -X + hw, X - hw), Y - 0.01 * s, zc), frame, _vec(hw, hh), mat)
        else:
            side = 1.0 if wall_id == 1 else -1.0
            frame = torch.stack([_vec(0, -side, 0), _vec(0, 0, 1), _vec(-side, 0, 0)], dim=1)
            sb.rect(_vec(side * (X - 0.01 * s), rs.uniform_f(g, -Y + hw, Y - hw), zc), frame, _vec(hw, hh), mat)


def room_layout(g: torch.Generator):
    """A room (half extents ``X, Y``, height ``2 Z``, floor at z = 0) with furniture; the cameras
    stay in a zone near the wall y = -Y and look into the room (ETH3D-like)."""
    s = rs.log_uniform_f(g, *SCALE_RANGE)
    X, Y, Z = rs.uniform_f(g, 2.0, 4.0) * s, rs.uniform_f(g, 2.0, 4.0) * s, rs.uniform_f(g, 1.2, 1.7) * s
    sb = SceneBuilder(g, s)
    _room_shell(g, sb, s, X, Y, Z)
    zy0 = -Y + 0.3 * s
    zone = (-0.6 * X, 0.6 * X, zy0, zy0 + rs.uniform_f(g, 0.3, 0.6) * Y)
    room = _Room(g, sb, s, X, Y, Z, zone)
    _room_small_objects(room, _room_furniture(room))
    _room_relief(room)
    _room_posters(room)

    sky = rs.random_color(g, sat=(0.0, 0.4), val=(0.5, 0.9)) if rs.bernoulli(g, 0.5) else torch.zeros(3, dtype=_F64)
    scene = sb.build(_light(g, (30.0, 80.0)), rs.uniform_f(g, 0.25, 0.5), sky)
    z_lo, z_hi = 0.8 * s, min(1.8 * s, 2 * Z - 0.3 * s)
    rig = dict(
        kind="room", scale=s, half=(X, Y, Z),
        zone=(zone[0], zone[1], zone[2], zone[3], z_lo, z_hi),
        target_box=(-0.5 * X, 0.5 * X, 0.0, 0.8 * Y, 0.3 * s, 1.2 * s),
    )
    return scene, rig
