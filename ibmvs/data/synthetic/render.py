"""Rendering of views by ray casting: exact z-depth, normals, Lambertian shading with shadows,
then the camera's response (exposure, white balance, blur, gamma, sensor noise)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ...geometry import camera_center, pixel_centers
from . import sampling as rs
from .scene import Scene, cast, nearest_t
from .textures import albedo

#: rays cast per chunk (bounds the memory of the per-primitive intermediates)
CHUNK_RAYS = 1 << 21
GAMMA = 2.2


@dataclass
class Photometric:
    """Per-view camera response; draw it with :func:`sample_photometric`."""

    gain: torch.Tensor  # [V] exposure gain on linear radiance
    white_balance: torch.Tensor  # [V, 3] per-channel gain
    blur_sigma: torch.Tensor  # [V] Gaussian blur (pixels), the lens/sensor point spread
    read_noise: torch.Tensor  # [V] noise std on [0, 1] intensities
    shot_noise: torch.Tensor  # [V] std of the signal-dependent part (times sqrt(intensity))


def sample_photometric(g: torch.Generator, num_views: int, vary: bool = True) -> Photometric:
    """Per-view response; ``vary=False`` gives identical, noise-free, sharp views."""
    V = num_views
    if not vary:
        return Photometric(torch.ones(V, dtype=torch.float64), torch.ones(V, 3, dtype=torch.float64),
                           torch.zeros(V, dtype=torch.float64), torch.zeros(V, dtype=torch.float64), torch.zeros(V, dtype=torch.float64))
    base = rs.uniform_f(g, 0.8, 1.4)
    return Photometric(
        gain=base * torch.exp(rs.uniform(g, -0.25, 0.25, (V,))),
        white_balance=torch.exp(rs.uniform(g, -0.05, 0.05, (V, 3))),
        blur_sigma=rs.uniform(g, 0.0, 0.7, (V,)),
        read_noise=rs.uniform(g, 0.002, 0.01, (V,)),
        shot_noise=rs.uniform(g, 0.0, 0.015, (V,)),
    )


def camera_rays(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, height: int, width: int, offset=(0.5, 0.5)):
    """World rays through the pixels of each view; the direction's camera-frame z is 1, so the ray
    parameter of a hit is its z-depth.

    Args:
        K, R: ``[V, 3, 3]``; t: ``[V, 3]``.
        offset: sub-pixel position (0.5, 0.5 = pixel centre) in the corner-origin convention.
    Returns:
        ``(origins [V, H*W, 3], directions [V, H*W, 3])``
    """
    uv = pixel_centers(height, width, device=K.device, dtype=K.dtype) + torch.tensor(
        [offset[0] - 0.5, offset[1] - 0.5], device=K.device, dtype=K.dtype
    )
    uv1 = torch.cat([uv.reshape(-1, 2), torch.ones_like(uv.reshape(-1, 2)[:, :1])], dim=1)  # [HW, 3]
    d_cam = uv1[None] @ torch.linalg.inv(K).transpose(-1, -2)  # [V, HW, 3], z = 1
    d_world = d_cam @ R  # R^T d for row vectors
    o = camera_center(R, t)[:, None, :].expand_as(d_world)
    return o, d_world


def shade(scene: Scene, o: torch.Tensor, d: torch.Tensor, pixel_angle: torch.Tensor, shadows: bool, chunk: int = CHUNK_RAYS):
    """Cast rays and return linear radiance ``[N, 3]``, depth ``[N]`` (0: none) and normals ``[N, 3]``.

    ``pixel_angle [N]`` is the angular size of a pixel (``1 / f`` in radians, divided by the
    supersampling factor); with the distance it gives the pixel's footprint on the surface, which
    band-limits the textures.
    """
    outs = []
    eps = 1e-4 * scene.scale
    for i in range(0, o.shape[0], chunk):
        oc, dc, pa = o[i : i + chunk], d[i : i + chunk], pixel_angle[i : i + chunk]
        hit = cast(scene, oc, dc, t_min=eps)
        valid = hit.valid
        rad = scene.background.expand(oc.shape[0], 3).clone()
        sel = torch.nonzero(valid)[:, 0]
        if sel.numel():
            n = hit.normal[sel]
            dist = hit.t[sel] * dc[sel].norm(dim=1)
            cos = (n * dc[sel]).sum(1).abs() / dc[sel].norm(dim=1)
            footprint = dist * pa[sel] / cos.clamp_min(0.1).sqrt()  # between the two axes' sizes
            a = albedo(scene.materials, hit.material[sel], hit.point[sel], hit.uv[sel], footprint)
            lam = (n @ scene.light_dir).clamp_min(0.0)
            if shadows:
                lit = torch.nonzero(lam > 0)[:, 0]
                if lit.numel():
                    p = hit.point[sel[lit]] + n[lit] * (10 * eps)
                    ts, _, _ = nearest_t(scene, p, scene.light_dir.expand_as(p), t_min=eps, shadow=True)
                    lam[lit] = torch.where(torch.isfinite(ts), torch.zeros_like(ts), lam[lit])
            rad[sel] = a * (scene.ambient + (1.0 - scene.ambient) * lam)[:, None]
        depth = torch.where(valid, hit.t, torch.zeros_like(hit.t))
        outs.append((rad, depth, hit.normal))
    return tuple(torch.cat(parts) for parts in zip(*outs))


def _blur(img: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-view separable Gaussian blur, ``img [V, 3, H, W]``, ``sigma [V]`` pixels (5 taps)."""
    x = torch.arange(-2, 3, device=img.device, dtype=img.dtype)
    s = sigma.to(img).clamp_min(1e-3)[:, None]
    k = torch.exp(-0.5 * (x[None] / s) ** 2)
    k = k / k.sum(dim=1, keepdim=True)  # [V, 5]
    V, C, H, W = img.shape
    w = k.repeat_interleave(C, dim=0)  # [V*C, 5]
    y = img.reshape(1, V * C, H, W)
    y = F.conv2d(F.pad(y, (2, 2, 0, 0), mode="replicate"), w[:, None, None, :], groups=V * C)
    y = F.conv2d(F.pad(y, (0, 0, 2, 2), mode="replicate"), w[:, None, :, None], groups=V * C)
    return y.reshape(V, C, H, W)


def camera_response(radiance: torch.Tensor, ph: Photometric, g_dev: torch.Generator | None) -> torch.Tensor:
    """Linear radiance ``[V, 3, H, W]`` -> image in [0, 1] (exposure, blur, gamma, noise)."""
    gain = (ph.gain[:, None] * ph.white_balance).to(radiance)[:, :, None, None]
    img = (radiance * gain).clamp(0.0, 1.0)
    if bool((ph.blur_sigma > 0).any()):
        img = _blur(img, ph.blur_sigma)
    img = img.clamp_min(0.0) ** (1.0 / GAMMA)
    if g_dev is not None and bool((ph.read_noise > 0).any() or (ph.shot_noise > 0).any()):
        std = ph.read_noise.to(img)[:, None, None, None] + ph.shot_noise.to(img)[:, None, None, None] * img.sqrt()
        img = img + std * torch.randn(img.shape, generator=g_dev, device=img.device, dtype=img.dtype)
    return img.clamp(0.0, 1.0)


def render_views(scene: Scene, K, R, t, height: int, width: int, ph: Photometric, g_dev=None,
                 shadows: bool = True, supersample: int = 1, progress=None):
    """Render views of a scene.

    Args:
        scene: on the rendering device, float32 (or float64).
        K, R: ``[V, 3, 3]``; t: ``[V, 3]`` on the same device and dtype.
        ph: per-view camera response.
        g_dev: generator on the device for the sensor noise (None: no noise).
        supersample: colour rays per pixel side (anti-aliasing); depth is always exact at the centre.
        progress: optional callable, called once per rendered view.
    Returns:
        ``(images [V, 3, H, W] in [0, 1], depths [V, H, W] (0: background), normals [V, 3, H, W])``
        with world-frame unit normals facing the camera (0 on the background).
    """
    V = K.shape[0]
    per_call = V if progress is None else 1
    rad_all, depth_all, normal_all = [], [], []
    for v0 in range(0, V, per_call):
        sl = slice(v0, v0 + per_call)
        n = K[sl].shape[0]
        o, d = camera_rays(K[sl], R[sl], t[sl], height, width)
        pa = (1.0 / (K[sl, 0, 0] * supersample))[:, None].expand(n, height * width).reshape(-1)
        rad, depth, normal = shade(scene, o.reshape(-1, 3), d.reshape(-1, 3), pa, shadows)
        if supersample > 1:
            acc = torch.zeros_like(rad)
            for iy in range(supersample):
                for ix in range(supersample):
                    off = ((ix + 0.5) / supersample, (iy + 0.5) / supersample)
                    o2, d2 = camera_rays(K[sl], R[sl], t[sl], height, width, offset=off)
                    acc = acc + shade(scene, o2.reshape(-1, 3), d2.reshape(-1, 3), pa, shadows)[0]
            rad = acc / supersample**2
        rad_all.append(rad.reshape(n, height, width, 3).permute(0, 3, 1, 2))
        depth_all.append(depth.reshape(n, height, width))
        normal_all.append(normal.reshape(n, height, width, 3).permute(0, 3, 1, 2))
        if progress is not None:
            progress(n)
    radiance = torch.cat(rad_all)
    images = camera_response(radiance, ph, g_dev)
    return images, torch.cat(depth_all), torch.cat(normal_all)


def depth_at_pixels(scene: Scene, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Exact z-depth of the first surface along the rays through arbitrary pixel positions.

    Args:
        scene: the scene geometry (same device/dtype as the cameras).
        K, R: ``[3, 3]``; t: ``[3]`` one camera.
        uv: ``[N, 2]`` pixel positions (corner-origin convention).
    Returns:
        ``[N]`` depth, 0 where the ray hits nothing.
    """
    uv1 = torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1)
    d = (uv1 @ torch.linalg.inv(K).T) @ R  # world directions with camera-frame z = 1
    o = camera_center(R, t).expand_as(d)
    tt, _, _ = nearest_t(scene, o, d, t_min=1e-4 * scene.scale)
    return torch.where(torch.isfinite(tt), tt, torch.zeros_like(tt))
