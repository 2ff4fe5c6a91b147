"""Camera geometry: the one home for projection, inverse depth and epipolar lines.

Conventions (shared by every module of the package):

* Poses are COLMAP's ``cam_from_world``: ``X_cam = R @ X_world + t``; camera centre ``C = -R^T t``.
* Intrinsics ``K`` use COLMAP's pixel convention: the upper-left image *corner* is (0, 0), so the
  centre of pixel ``(row i, col j)`` is at ``(u, v) = (j + 0.5, i + 0.5)``. Under this convention a
  resize by ``(sx, sy)`` scales ``fx, cx`` by ``sx`` and ``fy, cy`` by ``sy`` exactly, and a crop
  at ``(x0, y0)`` subtracts ``(x0, y0)`` from the principal point.
* ``torch.nn.functional.grid_sample`` with ``align_corners=False`` uses the same corner
  convention: normalised ``x = 2 u / W - 1``.
* Depth is z-depth in the camera frame; inverse depth ``H = 1 / d``.
* Relative pose "src from ref": ``X_src = R X_ref + t``.

All functions are batched torch and differentiable; shapes are given as ``[...]`` for leading
batch dimensions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

#: Offsets of the 25 samples of the epipolar 5x5 kernel along the line, in pixels.
EPIPOLAR_OFFSETS = tuple(range(-12, 13))


def quaternion_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from unit quaternions ``(w, x, y, z)`` (COLMAP order).

    Args:
        q: ``[..., 4]``; normalised here.
    Returns:
        ``[..., 3, 3]``
    """
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def rotation_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices ``[..., 3, 3]``."""
    m = R.reshape(-1, 3, 3)
    out = []
    for r in m:  # small counts (one per image): clarity over vectorisation
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = torch.sqrt(tr + 1.0) * 2
            q = torch.stack([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = torch.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q = torch.stack([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
        elif r[1, 1] > r[2, 2]:
            s = torch.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q = torch.stack([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
        else:
            s = torch.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q = torch.stack([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
        q = q / q.norm()
        out.append(q if q[0] >= 0 else -q)
    return torch.stack(out).reshape(R.shape[:-2] + (4,))


def camera_center(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Camera centre ``C = -R^T t``. ``R [..., 3, 3]``, ``t [..., 3]`` -> ``[..., 3]``."""
    return -(R.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)


def relative_pose(R_ref: torch.Tensor, t_ref: torch.Tensor, R_src: torch.Tensor, t_src: torch.Tensor):
    """Pose of the source camera relative to the reference: ``X_src = R X_ref + t``.

    Args:
        R_ref, R_src: ``[..., 3, 3]`` cam_from_world rotations.
        t_ref, t_src: ``[..., 3]`` cam_from_world translations.
    Returns:
        ``(R [..., 3, 3], t [..., 3])``
    """
    R = R_src @ R_ref.transpose(-1, -2)
    t = t_src - (R @ t_ref.unsqueeze(-1)).squeeze(-1)
    return R, t


def intrinsic_matrix(fx, fy, cx, cy, dtype=torch.float64) -> torch.Tensor:
    """``[3, 3]`` pinhole matrix from focal lengths and principal point (COLMAP convention)."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float | None = None) -> torch.Tensor:
    """Intrinsics of an image resized by ``(sx, sy)`` (new size = old size * s), exactly.

    With the corner-origin convention, ``fx, cx`` scale by ``sx`` and ``fy, cy`` by ``sy``.
    ``K [..., 3, 3]``.
    """
    sy = sx if sy is None else sy
    # diag(sx, sy, 1) @ K, as row scalings: the same numbers, and no host-to-device copy (so it can
    # run inside a CUDA graph capture)
    return torch.stack([K[..., 0, :] * sx, K[..., 1, :] * sy, K[..., 2, :]], -2)


def inverse_3x3(M: torch.Tensor) -> torch.Tensor:
    """Inverse of ``M [..., 3, 3]`` by cofactors (adjugate / determinant).

    Unlike ``torch.linalg.inv`` it makes no error check, so it never waits for the device (and can be
    captured in a CUDA graph); a singular ``M`` gives inf / nan. Meant for well-conditioned matrices
    such as camera intrinsics.
    """
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    d, e, f = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    g, h, i = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g  # cofactors of the first row
    adj = torch.stack([
        torch.stack([A, c * h - b * i, b * f - c * e], -1),
        torch.stack([B, a * i - c * g, c * d - a * f], -1),
        torch.stack([C, b * g - a * h, a * e - b * d], -1),
    ], -2)
    det = a * A + b * B + c * C
    return adj / det[..., None, None]


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    """Intrinsics of the crop whose upper-left corner is at ``(x0, y0)`` of the original image.

    Padding on the right/bottom leaves K unchanged; padding on the left/top is a negative crop.
    """
    K = K.clone()
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def pixel_centers(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel centres ``(u, v) = (j + 0.5, i + 0.5)`` as ``[H, W, 2]``."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def homogeneous(uv: torch.Tensor) -> torch.Tensor:
    """``[..., 2]`` -> ``[..., 3]`` by appending ones."""
    return torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)


def backproject(uv: torch.Tensor, depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Camera-frame points at z-depth ``depth`` through pixels ``uv``.

    Args:
        uv: ``[B, N, 2]`` pixel coordinates.
        depth: ``[B, N]`` z-depth.
        K_inv: ``[B, 3, 3]``.
    Returns:
        ``[B, N, 3]``
    """
    rays = homogeneous(uv) @ K_inv.transpose(-1, -2)
    return rays * depth.unsqueeze(-1)


def project(X: torch.Tensor, K: torch.Tensor, eps: float = 1e-8):
    """Project camera-frame points.

    Args:
        X: ``[B, N, 3]``.
        K: ``[B, 3, 3]``.
    Returns:
        ``(uv [B, N, 2], z [B, N])``; ``uv`` is meaningless where ``z <= 0``.
    """
    x = X @ K.transpose(-1, -2)
    z = x[..., 2]
    safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    return x[..., :2] / safe.unsqueeze(-1), z


def transform(X: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R X + t`` for ``X [B, N, 3]``, ``R [B, 3, 3]``, ``t [B, 3]``."""
    return X @ R.transpose(-1, -2) + t.unsqueeze(-2)


def epipolar_geometry(uv: torch.Tensor, inv_depth: torch.Tensor, K_ref_inv, K_src, R, t, eps: float = 1e-12):
    """Projection of reference pixels into a source view, and the epipolar direction there.

    For the reference ray ``X(d) = d K_ref^-1 p``, the source projection is
    ``x(d) ~ d a + b`` with ``a = K_src R K_ref^-1 p`` and ``b = K_src t``. Its derivative with
    respect to the depth ``d`` is proportional to ``a_xy b_z - a_z b_xy`` (for any ``d``), so the
    unit epipolar direction is that vector normalised: it points towards increasing depth, which
    fixes the order of the kernel's samples along the line. Where it vanishes (the source camera
    on the reference ray) the direction falls back to ``(1, 0)``.

    Args:
        uv: ``[B, N, 2]`` reference pixel coordinates.
        inv_depth: ``[B, N]`` inverse-depth hypothesis (> 0).
        K_ref_inv: ``[B, 3, 3]``; K_src: ``[B, 3, 3]``; R: ``[B, 3, 3]``; t: ``[B, 3]`` (src from ref).
    Returns:
        ``(p [B, N, 2] projection, u [B, N, 2] unit direction, z [B, N] source depth)``
    """
    a = homogeneous(uv) @ (K_src @ R @ K_ref_inv).transpose(-1, -2)  # [B, N, 3]
    b = (K_src @ t.unsqueeze(-1)).squeeze(-1).unsqueeze(-2)  # [B, 1, 3]
    x = a + b * inv_depth.unsqueeze(-1)  # = (d a + b) / d: same projection, z scaled by 1/d
    z = x[..., 2] / inv_depth
    safe = torch.where(x[..., 2].abs() < eps, torch.full_like(x[..., 2], eps), x[..., 2])
    p = x[..., :2] / safe.unsqueeze(-1)
    direction = a[..., :2] * b[..., 2:] - a[..., 2:] * b[..., :2]
    norm = direction.norm(dim=-1, keepdim=True)
    fallback = torch.tensor([1.0, 0.0], dtype=uv.dtype, device=uv.device).expand_as(direction)
    u = torch.where(norm > eps, direction / norm.clamp_min(eps), fallback)
    return p, u, z


def epipolar_sample_points(inv_depth: torch.Tensor, K_ref_inv, K_src, R, t, offsets=EPIPOLAR_OFFSETS):
    """Sample positions of the epipolar kernel for every reference pixel.

    Args:
        inv_depth: ``[B, 1, H, W]`` inverse-depth hypothesis of the reference view, in the pixel
            grid that ``K_ref_inv`` describes.
        K_ref_inv, K_src: ``[B, 3, 3]``; R ``[B, 3, 3]``; t ``[B, 3]`` (src from ref).
        offsets: sample offsets along the line in source pixels (default -12 ... 12).
    Returns:
        ``(points [B, H, W, K, 2], in_front [B, H, W])``: source pixel coordinates of the K samples
        ``p + k u``, and whether the hypothesised point lies in front of the source camera.
    """
    B, _, H, W = inv_depth.shape
    uv = pixel_centers(H, W, device=inv_depth.device, dtype=inv_depth.dtype).reshape(1, H * W, 2).expand(B, -1, -1)
    p, u, z = epipolar_geometry(uv, inv_depth.reshape(B, H * W), K_ref_inv, K_src, R, t)
    k = torch.tensor(offsets, dtype=inv_depth.dtype, device=inv_depth.device).view(1, 1, -1, 1)
    points = p.unsqueeze(2) + k * u.unsqueeze(2)
    return points.reshape(B, H, W, len(offsets), 2), (z > 0).reshape(B, H, W)


def to_grid_coords(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates -> ``grid_sample`` coordinates (``align_corners=False``)."""
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    return uv * scale - 1.0


def inverse_depth_range(depth_min, depth_max):
    """``(D_min, D_max, R)`` of the paper: ``D_min = 1/d_min``, ``D_max = 1/d_max``,
    ``R = (D_max - D_min) / 2`` (negative, since ``D_max < D_min``)."""
    d_min_inv = 1.0 / depth_min
    d_max_inv = 1.0 / depth_max
    return d_min_inv, d_max_inv, (d_max_inv - d_min_inv) / 2


#: Relative depth agreement that counts a source pixel as showing the reference pixel's GT point.
VISIBILITY_TOLERANCE = 0.01


def source_visibility(ref_depth: torch.Tensor, src_depths: torch.Tensor, ref_K: torch.Tensor, src_K: torch.Tensor,
                      rel_R: torch.Tensor, rel_t: torch.Tensor, tol: float = VISIBILITY_TOLERANCE) -> torch.Tensor:
    """Which sources see each reference pixel's GT point, from exact GT depths of all views.

    A source sees the point when it projects in front of it and inside its image, and its GT depth
    at one of the 4 source pixels around the projection agrees with the point's depth within
    ``tol`` (relative), so that slanted surfaces are not counted as occluded.

    Args:
        ref_depth: ``[B, H, W]`` GT z-depth (0 = invalid).
        src_depths: ``[B, S, H_s, W_s]`` the sources' GT z-depths (0 = invalid).
        ref_K: ``[B, 3, 3]``; src_K ``[B, S, 3, 3]``; rel_R ``[B, S, 3, 3]``, rel_t ``[B, S, 3]`` (``X_src = R X_ref + t``).
    Returns:
        ``[B, S, H, W]`` bool (False wherever the reference GT is invalid).
    """
    B, H, W = ref_depth.shape
    S, Hs, Ws = src_depths.shape[1:]
    uv = pixel_centers(H, W, device=ref_depth.device, dtype=ref_depth.dtype).reshape(1, -1, 2).expand(B, -1, -1)
    X = backproject(uv, ref_depth.reshape(B, -1), inverse_3x3(ref_K))  # [B, N, 3]
    X = X.unsqueeze(1).expand(B, S, -1, -1).flatten(0, 1)  # [B S, N, 3]
    uv_s, z_s = project(transform(X, rel_R.flatten(0, 1), rel_t.flatten(0, 1)), src_K.flatten(0, 1))  # [B S, N, 2], [B S, N]
    inside = (z_s > 0) & (uv_s[..., 0] >= 0) & (uv_s[..., 0] < Ws) & (uv_s[..., 1] >= 0) & (uv_s[..., 1] < Hs)
    depths = src_depths.flatten(0, 1).unsqueeze(1).to(z_s.dtype)  # [B S, 1, H_s, W_s]
    agree = torch.zeros_like(inside)
    for du, dv in ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)):  # the 4 source pixels around uv_s
        grid = to_grid_coords(uv_s + uv_s.new_tensor([du, dv]), Hs, Ws).unsqueeze(1)  # [B S, 1, N, 2]
        seen = F.grid_sample(depths, grid, mode="nearest", padding_mode="border", align_corners=False)[:, 0, 0]
        agree |= (seen > 0) & ((seen - z_s).abs() <= tol * z_s.abs())
    return (inside & agree).reshape(B, S, H, W) & (ref_depth > 0).unsqueeze(1)
