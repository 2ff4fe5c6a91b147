"""Public entry points: whole synthetic scenes (for files, tests, demos) and training samples.

Depth ranges given out:

* :class:`SynthScene` ``depth_ranges[v] = [0.95 * min, 1.05 * max]`` of view v's valid GT depths
  (``[0, 0]`` for a view that sees nothing).
* :func:`sample_training_batch`: ``depth_min = min * (1 - m1)``, ``depth_max = max * (1 + m2)``
  over the reference view's valid GT depths, with ``m1, m2`` drawn independently and uniformly in
  ``DEPTH_MARGIN_RANGE`` per sample, so every valid GT depth lies inside.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from ...errors import InputError
from ...geometry import camera_center, relative_pose
from . import sampling as rs
from .cameras import object_views, room_views, shrink_baselines
from .layouts import object_layout, room_layout
from .render import render_views, sample_photometric
from .scene import Scene
from .sparse import SparsePoints, sample_sparse_points
from .textures import with_finer_patterns, with_grain

KINDS = ("object", "room")
_LAYOUTS = {"object": (object_layout, object_views), "room": (room_layout, room_views)}
#: relative margins added below the minimum and above the maximum GT depth of training samples
DEPTH_MARGIN_RANGE = (0.02, 0.25)
#: margin of SynthScene.depth_ranges
SCENE_DEPTH_MARGIN = 0.05
#: factors (log-uniform) by which sample_training_batch(narrow=...) shrinks a sample's source baselines
NARROW_BASELINE_RANGE = (0.2, 1.0)
MAX_SIZE = 8192


@dataclass
class SynthConfig:
    """What :func:`generate_scene` renders. The same config and seed give the same scene."""

    kind: str = "object"  # "object" (DTU-like turntable ring) or "room" (ETH3D-like, wide baselines)
    num_views: int = 10  # number of views to render
    width: int = 640  # image width in pixels
    height: int = 480  # image height in pixels
    seed: int = 0  # scene seed (>= 0): layout, cameras, textures, noise
    shadows: bool = True  # cast shadows of the directional light
    supersample: int = 1  # colour rays per pixel side (1 = none); GT depth is always the pixel centre
    photometric_variation: bool = True  # per-view exposure, white balance, blur and sensor noise
    sparse_points_per_view: int = 500  # candidate sparse points drawn per view (kept if seen twice)
    sparse_pixel_noise: float = 0.3  # std (px) of the noise on the sparse 2D observations

    def validate(self) -> "SynthConfig":
        """Raise :class:`InputError` (one line, naming the setting) for a bad value."""
        if self.kind not in KINDS:
            raise InputError(f"kind: must be one of {', '.join(KINDS)}, not {self.kind!r}")
        if not isinstance(self.num_views, int) or self.num_views < 1:
            raise InputError(f"views: must be a positive integer, not {self.num_views!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 8 <= v <= MAX_SIZE:
                raise InputError(f"{name}: must be an integer in [8, {MAX_SIZE}], not {v!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise InputError(f"seed: must be an integer in [0, 2^63), not {self.seed!r}")
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= 4:
            raise InputError(f"supersample: must be 1, 2, 3 or 4, not {self.supersample!r}")
        if not isinstance(self.sparse_points_per_view, int) or self.sparse_points_per_view < 0:
            raise InputError(f"sparse_points_per_view: must be >= 0, not {self.sparse_points_per_view!r}")
        if not self.sparse_pixel_noise >= 0:
            raise InputError(f"sparse_pixel_noise: must be >= 0, not {self.sparse_pixel_noise!r}")
        return self


@dataclass
class SynthScene:
    """A rendered scene with exact ground truth. All tensors live on the rendering device, float32."""

    config: SynthConfig
    names: list[str]  # [V] image file names ("0000.png", ...)
    images: torch.Tensor  # [V, 3, H, W] RGB in [0, 1]
    depths: torch.Tensor  # [V, H, W] z-depth, 0 = background (invalid)
    normals: torch.Tensor  # [V, 3, H, W] world-frame unit normals facing the camera, 0 = background
    K: torch.Tensor  # [V, 3, 3] pinhole intrinsics (COLMAP corner-origin convention)
    R: torch.Tensor  # [V, 3, 3] cam_from_world rotation
    t: torch.Tensor  # [V, 3] cam_from_world translation
    depth_ranges: torch.Tensor  # [V, 2] [0.95 min, 1.05 max] of the valid GT depths
    sparse: SparsePoints  # points seen in >= 2 views and their noisy tracks
    scale: float  # characteristic length of the scene (world units)
    geometry: Scene | None = None  # the primitives, materials and light (to cast more rays)

    @property
    def num_views(self) -> int:
        return self.images.shape[0]


def _device(device) -> torch.device:
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device: CUDA was requested but is not available")
    return dev


def _device_generator(g: torch.Generator, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(rs.seed_from(g))


def _cpu_generator(generator: torch.Generator) -> torch.Generator:
    if generator.device.type == "cpu":
        return generator
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
    return torch.Generator().manual_seed(seed)


def _valid_range(depth: torch.Tensor):
    """``(min, max)`` of the positive entries (0-dim tensors; ``(inf, 0)`` when there are none)."""
    valid = depth > 0
    d_min = torch.where(valid, depth, torch.full_like(depth, float("inf"))).amin()
    return d_min, depth.amax()


def generate_scene(cfg: SynthConfig, device="cpu", progress=None) -> SynthScene:
    """Lay out, render and sparsely "reconstruct" one scene.

    Args:
        cfg: what to render (validated here).
        device: where to render (``"cpu"``, ``"cuda"``, a torch.device).
        progress: optional callable ``progress(n)`` called after each rendered view with ``n = 1``.
    Returns:
        The scene with images, GT depth/normals, cameras and sparse points (float32 on ``device``).
    """
    cfg.validate()
    dev = _device(device)
    g = torch.Generator().manual_seed(cfg.seed)
    layout, views = _LAYOUTS[cfg.kind]
    scene64, rig = layout(g)
    K, R, t = views(g, rig, cfg.num_views, cfg.width, cfg.height, pairs=False)
    ph = sample_photometric(g, cfg.num_views, vary=cfg.photometric_variation)
    g_dev = _device_generator(g, dev)
    scene = scene64.to(dev, torch.float32)
    K, R, t = (x.to(dev, torch.float32) for x in (K, R, t))
    images, depths, normals = render_views(
        scene, K, R, t, cfg.height, cfg.width, ph, g_dev if cfg.photometric_variation else None,
        shadows=cfg.shadows, supersample=cfg.supersample, progress=progress,
    )
    sparse = sample_sparse_points(images, depths, K, R, t, cfg.sparse_points_per_view, cfg.sparse_pixel_noise, g_dev)
    ranges = []
    for v in range(cfg.num_views):
        lo, hi = _valid_range(depths[v])
        ranges.append(torch.stack([lo * (1 - SCENE_DEPTH_MARGIN), hi * (1 + SCENE_DEPTH_MARGIN)]) if hi > 0 else torch.zeros(2, device=dev))
    digits = max(4, len(str(cfg.num_views - 1)))
    return SynthScene(
        config=cfg, names=[f"{i:0{digits}d}.png" for i in range(cfg.num_views)],
        images=images, depths=depths, normals=normals, K=K, R=R, t=t,
        depth_ranges=torch.stack(ranges), sparse=sparse, scale=scene64.scale, geometry=scene,
    )


def _pixel_size(rig: dict, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> float:
    """World units per pixel of view 0 at the distance from its centre to the rig's target."""
    if rig["kind"] == "object":
        target = rig["target"]
    else:
        b = rig["target_box"]
        target = torch.tensor([(b[0] + b[1]) / 2, (b[2] + b[3]) / 2, (b[4] + b[5]) / 2], dtype=R.dtype)
    return float((camera_center(R[0], t[0]) - target).norm()) / float(K[0, 0, 0])


def sample_training_batch(kind: str, num_src: int, width: int, height: int, generator: torch.Generator,
                          device="cpu", shadows: bool = True, min_valid: float = 0.1, max_tries: int = 4,
                          grain: float = 0.0, narrow: float = 0.0, finer: float = 0.0) -> dict:
    """Render one training sample: a fresh random scene seen by a reference and ``num_src`` sources.

    Only the ``1 + num_src`` views are rendered. A scene whose reference view has fewer than
    ``min_valid`` valid pixels is redrawn (at most ``max_tries`` times).

    Args:
        kind: ``"object"`` or ``"room"``.
        num_src: number of source views S >= 1.
        width, height: image size.
        generator: drives everything; a CPU generator is used as is, a CUDA one seeds a CPU one.
        device: where to render.
        grain: share of the scene's materials that get a pixel-scale grain
            (:func:`~ibmvs.data.synthetic.textures.with_grain`; a training option, ours). At 0 (the
            default) nothing is drawn for it, and the sample is the one it always was.
        narrow: probability that the sample's sources are moved towards the reference by a factor
            drawn log-uniformly in :data:`NARROW_BASELINE_RANGE` (:func:`~ibmvs.data.synthetic.cameras.shrink_baselines`;
            a training option, ours): shorter epipolar spans of the depth range, so finer decisions in
            pixels. At 0 (the default) nothing is drawn for it.
        finer: share of the scene's materials whose patterns are made 1.5-4 times finer
            (:func:`~ibmvs.data.synthetic.textures.with_finer_patterns`; a training option, ours). At 0
            (the default) nothing is drawn for it.
    Returns:
        dict of float32 tensors on ``device``: ``ref_image [3, H, W]``, ``src_images [S, 3, H, W]``,
        ``ref_K [3, 3]``, ``src_K [S, 3, 3]``, ``rel_R [S, 3, 3]`` and ``rel_t [S, 3]`` (src from ref:
        ``X_src = rel_R X_ref + rel_t``), ``ref_depth [H, W]`` (0 = invalid), ``src_depths [S, H, W]``,
        ``depth_min`` and ``depth_max`` (0-dim; see the module docstring).
    """
    if kind not in KINDS:
        raise InputError(f"kind: must be one of {', '.join(KINDS)}, not {kind!r}")
    if num_src < 1:
        raise InputError(f"num_src: must be >= 1, not {num_src!r}")
    if not 0.0 <= grain <= 1.0:
        raise InputError(f"grain: must be in [0, 1], not {grain!r}")
    if not 0.0 <= narrow <= 1.0:
        raise InputError(f"narrow: must be in [0, 1], not {narrow!r}")
    if not 0.0 <= finer <= 1.0:
        raise InputError(f"finer: must be in [0, 1], not {finer!r}")
    for name, v in (("width", width), ("height", height)):
        if not 8 <= v <= MAX_SIZE:
            raise InputError(f"{name}: must be in [8, {MAX_SIZE}], not {v!r}")
    dev = _device(device)
    g = _cpu_generator(generator)
    layout, views = _LAYOUTS[kind]
    V = 1 + num_src
    for _ in range(max_tries):
        scene64, rig = layout(g)
        K, R, t = views(g, rig, V, width, height, pairs=True)
        if narrow > 0 and rs.bernoulli(g, narrow):
            t = shrink_baselines(R, t, rs.log_uniform_f(g, *NARROW_BASELINE_RANGE))
        if finer > 0:
            scene64 = replace(scene64, materials=with_finer_patterns(scene64.materials, g, finer))
        if grain > 0:
            scene64 = replace(scene64, materials=with_grain(scene64.materials, g, grain, _pixel_size(rig, K, R, t)))
        ph = sample_photometric(g, V)
        g_dev = _device_generator(g, dev)
        K, R, t = (x.to(dev, torch.float32) for x in (K, R, t))
        images, depths, _ = render_views(scene64.to(dev, torch.float32), K, R, t, height, width, ph, g_dev, shadows=shadows)
        if float((depths[0] > 0).float().mean()) >= min_valid:
            break
    d_min, d_max = _valid_range(depths[0])
    if not bool(d_max > 0):  # nothing visible even after the retries: a range around the scene
        d_min, d_max = (torch.tensor(f * scene64.scale, device=dev) for f in (0.1, 10.0))
    m1 = rs.uniform_f(g, *DEPTH_MARGIN_RANGE)
    m2 = rs.uniform_f(g, *DEPTH_MARGIN_RANGE)
    rel_R, rel_t = relative_pose(R[0], t[0], R[1:], t[1:])
    return dict(
        ref_image=images[0], src_images=images[1:], ref_K=K[0], src_K=K[1:], rel_R=rel_R, rel_t=rel_t,
        ref_depth=depths[0], src_depths=depths[1:], depth_min=d_min * (1 - m1), depth_max=d_max * (1 + m2),
    )
