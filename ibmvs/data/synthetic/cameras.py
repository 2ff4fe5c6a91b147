"""Camera set-ups: a DTU-like ring around an object, and ETH3D-like wide-baseline views in a room.

All poses are COLMAP cam_from_world (x right, y down, z forward); intrinsics use COLMAP's
corner-origin pixel convention. Everything is float64 on the CPU.
"""
from __future__ import annotations

import math

import torch

from ...geometry import camera_center
from . import sampling as rs

#: horizontal field of view of a scene, degrees (each view zooms by up to +-3 % around it)
FOV_RANGE = (40.0, 75.0)
#: azimuth step between neighbouring ring views (object set-up), degrees
RING_STEP_RANGE = (10.0, 20.0)
#: angle between the reference and a source view in training samples (object set-up), degrees
PAIR_ANGLE_RANGE = (5.0, 25.0)
#: camera elevation above the object's equator (object set-up), degrees
ELEVATION_RANGE = (10.0, 50.0)

_F64 = torch.float64


def intrinsics(g: torch.Generator, width: int, height: int, fov_deg: float) -> torch.Tensor:
    """``[3, 3]`` pinhole K for a horizontal field of view, with a jittered principal point."""
    fx = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    fy = fx * rs.uniform_f(g, 0.99, 1.01)
    cx = width / 2.0 + rs.uniform_f(g, -0.02, 0.02) * width
    cy = height / 2.0 + rs.uniform_f(g, -0.02, 0.02) * height
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=_F64)


def look_at(center: torch.Tensor, target: torch.Tensor, roll: float = 0.0, up=(0.0, 0.0, 1.0)):
    """cam_from_world pose of a camera at ``center`` looking at ``target``, world ``up`` upwards.

    Returns:
        ``(R [3, 3], t [3])`` float64
    """
    z = target - center
    z = z / z.norm()
    upv = torch.tensor(up, dtype=_F64)
    x = torch.linalg.cross(z, upv)
    if x.norm() < 1e-8:  # looking straight up or down
        x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=_F64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = torch.stack([x, y, z])
    return R, -R @ center


def _sphere_point(target, radius, az, el):
    return target + radius * torch.tensor(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)], dtype=_F64
    )


def _finish(g, centers, targets, width, height):
    fov = rs.uniform_f(g, *FOV_RANGE)
    Ks, Rs, ts = [], [], []
    for c, tgt in zip(centers, targets):
        Ks.append(intrinsics(g, width, height, fov * rs.uniform_f(g, 0.97, 1.03)))
        R, t = look_at(c, tgt, roll=math.radians(rs.uniform_f(g, -3.0, 3.0)))
        Rs.append(R)
        ts.append(t)
    return torch.stack(Ks), torch.stack(Rs), torch.stack(ts)


def object_views(g: torch.Generator, rig: dict, num_views: int, width: int, height: int, pairs: bool = False):
    """Views of the object set-up looking at the cluster centre from distance ``rig['distance']``.

    ``pairs=False``: a turntable-like ring (several rows if it would wrap around), neighbours
    ``RING_STEP_RANGE`` apart. ``pairs=True``: view 0 is a reference and the others lie
    ``PAIR_ANGLE_RANGE`` away from it in random directions (training samples).

    Returns:
        ``(K [V, 3, 3], R [V, 3, 3], t [V, 3])``
    """
    dist, rho = rig["distance"], rig["rho"]
    target0 = rig["target"]
    el_lo, el_hi = (math.radians(a) for a in ELEVATION_RANGE)
    az0 = rs.uniform_f(g, 0, 2 * math.pi)
    el0 = rs.uniform_f(g, el_lo, el_hi)
    angles = []
    if pairs:
        angles.append((az0, el0))
        for _ in range(num_views - 1):
            delta = math.radians(rs.uniform_f(g, *PAIR_ANGLE_RANGE))
            psi = rs.uniform_f(g, 0, 2 * math.pi)
            el = min(max(el0 + delta * math.sin(psi), math.radians(5.0)), math.radians(75.0))
            angles.append((az0 + delta * math.cos(psi) / max(math.cos(el0), 0.2), el))
    else:
        step = math.radians(rs.uniform_f(g, *RING_STEP_RANGE))
        per_row = max(1, min(num_views, int(math.radians(330.0) / step)))
        rows = math.ceil(num_views / per_row)
        row_step = math.radians(rs.uniform_f(g, 8.0, 15.0))
        for i in range(num_views):
            row, k = divmod(i, per_row)
            az = az0 + k * step + math.radians(rs.uniform_f(g, -2.0, 2.0))
            el = el0 + (row - (rows - 1) / 2) * row_step + math.radians(rs.uniform_f(g, -3.0, 3.0))
            angles.append((az, min(max(el, math.radians(5.0)), math.radians(80.0))))
    centers, targets = [], []
    spread = 0.08 if pairs else 0.05
    for az, el in angles:
        target = target0 + rs.uniform(g, -0.1, 0.1, (3,)) * rho
        centers.append(_sphere_point(target0, dist * rs.uniform_f(g, 1 - spread, 1 + spread), az, el))
        targets.append(target)
    return _finish(g, centers, targets, width, height)


def room_views(g: torch.Generator, rig: dict, num_views: int, width: int, height: int, pairs: bool = False):
    """Views from the room's camera zone towards a common target region (wide baselines).

    With ``pairs=True`` view 0 is the reference of a training sample and the rest are sources.

    Returns:
        ``(K [V, 3, 3], R [V, 3, 3], t [V, 3])``
    """
    x0, x1, y0, y1, z0, z1 = rig["zone"]
    tx0, tx1, ty0, ty1, tz0, tz1 = rig["target_box"]
    s = rig["scale"]
    target0 = torch.tensor([rs.uniform_f(g, tx0, tx1), rs.uniform_f(g, ty0, ty1), rs.uniform_f(g, tz0, tz1)], dtype=_F64)
    centers, targets = [], []
    for _ in range(num_views):
        centers.append(torch.tensor([rs.uniform_f(g, x0, x1), rs.uniform_f(g, y0, y1), rs.uniform_f(g, z0, z1)], dtype=_F64))
        targets.append(target0 + rs.uniform(g, -0.5, 0.5, (3,)) * s)
    if not pairs:  # order the views along x, as a photographer walking past the scene
        order = sorted(range(num_views), key=lambda i: float(centers[i][0]))
        centers = [centers[i] for i in order]
        targets = [targets[i] for i in order]
    return _finish(g, centers, targets, width, height)


def shrink_baselines(R: torch.Tensor, t: torch.Tensor, factor: float) -> torch.Tensor:
    """Translations ``[V, 3]`` that move every view's centre towards view 0's by ``factor``
    (``C_v -> C_0 + factor (C_v - C_0)``; orientations ``R [V, 3, 3]`` kept; view 0 unchanged).

    A factor under 1 narrows the baselines of a reference (view 0) and its sources, and with them
    the epipolar length, in pixels, of a depth range.
    """
    c = camera_center(R, t)  # [V, 3]
    c = c[:1] + factor * (c - c[:1])
    return -(R @ c.unsqueeze(-1)).squeeze(-1)
