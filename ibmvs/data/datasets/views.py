"""Real datasets: view and sample records, GT depth files, and the grid a sample is cut to.

Randomness (the choice of sources among the best ``src_pool`` of the view list, the crop) is a
function of ``(seed, epoch, index)`` only (:func:`~ibmvs.data.datasets.samples.mix_seed`), so that
a sample can be reproduced and a training run resumed on the same data; call :meth:`set_epoch`
once per pass.

The intrinsics of a cam file may be written for another resolution than the images (the
DTU training cams are for 160x128 while the images are 640x512): with ``intrinsics_scale=None``
the scale is the power of two nearest to ``image_width / (2 cx)`` (1 when that is not within
about 20 % of a power of two). The GT depth is then brought onto the image grid: equal size as
is; a depth map smaller by an integer factor ``f`` makes the images be averaged down by ``f`` (K
scaled by ``1/f``); a larger one is subsampled by the largest integer ``f`` that keeps it at
least as large as the image (pixel ``f // 2`` of each block) and then centre-cropped to the image
size, which is how DTU's 1600x1200 ``Depths_raw`` relate to the 640x512 images (half size, then
a centred crop). Finally every view is cropped to ``(width, height)`` (random offset, the same for
all views of a sample, when ``random_crop``; centred otherwise), or, with ``width=None``, to the
largest multiple of 16.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ibmvs.data.datasets.samples import STRIDE, mix_seed
from ibmvs.errors import FormatError, InputError
from ibmvs.geometry import crop_intrinsics, relative_pose, scale_intrinsics
from ibmvs.io import load_image, read_cam_txt, read_pfm


@dataclass
class ViewRecord:
    """One view of a real dataset: its image, intrinsics (as in the file), pose and depth range."""

    image: Path
    K: np.ndarray  # [3, 3] float64, at the resolution the cam file was written for
    R: np.ndarray  # [3, 3] float64 cam_from_world
    t: np.ndarray  # [3] float64
    depth_min: float
    depth_max: float


@dataclass
class SampleRecord:
    """A reference view, its GT depth file and its candidate sources (best first)."""

    ref: ViewRecord
    depth: Path
    sources: list[ViewRecord]


def _read_depth(path: Path) -> np.ndarray:
    """``[H, W]`` float32 GT depth from ``.pfm`` or ``.npy``."""
    if path.suffix.lower() == ".pfm":
        d = read_pfm(path)
    elif path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"{path}: file not found") from None
        except (OSError, ValueError) as e:
            raise FormatError(path, f"not a readable .npy array ({str(e).splitlines()[0][:100]})") from None
    else:
        raise InputError(f"{path}: unsupported depth map format (expected .pfm or .npy)")
    d = np.asarray(d)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
        raise FormatError(path, f"expected a depth map [H, W], got shape {list(d.shape)}")
    d = d.astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def auto_intrinsics_scale(K: np.ndarray, image_width: int) -> float:
    """Power of two that maps a cam file's ``K`` onto an image of ``image_width`` (see module doc)."""
    cx = float(K[0, 2])
    if not (cx > 0 and math.isfinite(cx)):
        return 1.0
    e = math.log2(image_width / (2.0 * cx))
    k = round(e)
    return float(2.0**k) if abs(e - k) < 0.3 and abs(k) <= 4 else 1.0


def _to_chw(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img, np.float32)).permute(2, 0, 1).contiguous()


def _subsample_depth(depth: np.ndarray, height: int, width: int, path: Path) -> tuple[np.ndarray, int]:
    """Bring a GT depth onto an image grid of ``height x width`` (see the module docstring).

    Returns ``(depth on the image grid or smaller by an integer factor, factor by which the images
    must be averaged down)``.
    """
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth, 1
    if h < height or w < width:
        f = height // h
        if f >= 1 and h * f == height and w * f == width:
            return depth, f
        raise InputError(f"{path}: depth map {w}x{h} does not fit images of {width}x{height} (no integer factor)")
    f = min(h // height, w // width)
    if h % f or w % f:
        raise InputError(f"{path}: depth map {w}x{h} does not fit images of {width}x{height} (no integer factor)")
    d = depth[f // 2::f, f // 2::f]
    y0, x0 = (d.shape[0] - height) // 2, (d.shape[1] - width) // 2
    return np.ascontiguousarray(d[y0:y0 + height, x0:x0 + width]), 1


class ViewDataset(Dataset):
    """Base of the real datasets: :class:`SampleRecord` s in, sample dicts out.

    Args:
        records: the samples.
        num_src: sources per sample ``S``.
        src_pool: sources are drawn among the ``src_pool`` best candidates (at least ``num_src``).
        width, height: output size (multiples of 16), or ``None`` for the largest multiple of 16.
        seed: seed of the random choices.
        random_sources: draw sources at random (training); else take the best ``num_src``.
        random_crop: random crop offset (training); else centred.
        intrinsics_scale: scale from the cam files' resolution to the images' (``None`` = auto).
    """

    infinite = False

    def __init__(self, records: list[SampleRecord], num_src: int = 1, src_pool: int = 10, width: int | None = None,
                 height: int | None = None, seed: int = 0, random_sources: bool = True, random_crop: bool = True,
                 intrinsics_scale: float | None = None, name: str = "dataset"):
        if num_src < 1 or src_pool < num_src:
            raise InputError(f"{name}: need 1 <= num_src <= src_pool, got num_src={num_src}, src_pool={src_pool}")
        if (width is None) != (height is None) or (width is not None and (width % STRIDE or height % STRIDE or width <= 0 or height <= 0)):
            raise InputError(f"{name}: output size must be multiples of {STRIDE}, got {width}x{height}")
        kept = [r for r in records if len(r.sources) >= num_src]
        if not kept:
            raise InputError(f"{name}: no reference view with at least {num_src} source views")
        self.records = kept
        self.skipped = len(records) - len(kept)
        self.num_src, self.src_pool = int(num_src), int(src_pool)
        self.width, self.height = width, height
        self.seed, self.epoch = int(seed), 0
        self.random_sources, self.random_crop = random_sources, random_crop
        self.intrinsics_scale = intrinsics_scale
        self.name = name

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        """Select the random draws of pass ``epoch`` (like ``DistributedSampler.set_epoch``)."""
        self.epoch = int(epoch)

    def _K(self, view: ViewRecord, image_width: int) -> np.ndarray:
        s = self.intrinsics_scale if self.intrinsics_scale is not None else auto_intrinsics_scale(view.K, image_width)
        return scale_intrinsics(torch.from_numpy(view.K), s).numpy()

    def __getitem__(self, index: int) -> dict:
        rec = self.records[index]
        g = torch.Generator().manual_seed(mix_seed(self.seed, self.epoch, index))
        pool = rec.sources[: self.src_pool]
        if self.random_sources:
            chosen = [pool[int(i)] for i in torch.randperm(len(pool), generator=g)[: self.num_src]]
        else:
            chosen = pool[: self.num_src]
        views = [rec.ref] + chosen
        images = [load_image(v.image) for v in views]
        H, W = images[0].shape[:2]
        for v, img in zip(views[1:], images[1:]):
            if img.shape[:2] != (H, W):
                raise InputError(f"{v.image}: image is {img.shape[1]}x{img.shape[0]}, the reference {rec.ref.image} is {W}x{H}")
        Ks = [self._K(v, W) for v in views]
        depth, f = _subsample_depth(_read_depth(rec.depth), H, W, rec.depth)
        imgs = torch.stack([_to_chw(i) for i in images])  # [1 + S, 3, H, W]
        Ks = torch.from_numpy(np.stack(Ks))  # [1 + S, 3, 3] float64
        if f > 1:  # average the images down onto the depth grid
            imgs = F.avg_pool2d(imgs, f)
            Ks = scale_intrinsics(Ks, 1.0 / f)
            H, W = H // f, W // f
        tw, th = (self.width, self.height) if self.width is not None else (W // STRIDE * STRIDE, H // STRIDE * STRIDE)
        if tw > W or th > H:
            raise InputError(f"{rec.ref.image}: {W}x{H} on the depth grid is smaller than the training size {tw}x{th}")
        if self.random_crop:
            x0 = int(torch.randint(W - tw + 1, (1,), generator=g))
            y0 = int(torch.randint(H - th + 1, (1,), generator=g))
        else:
            x0, y0 = (W - tw) // 2, (H - th) // 2
        imgs = imgs[:, :, y0:y0 + th, x0:x0 + tw]
        Ks = crop_intrinsics(Ks, x0, y0)
        depth = torch.from_numpy(np.ascontiguousarray(depth[y0:y0 + th, x0:x0 + tw]))
        Rr, tr = torch.from_numpy(rec.ref.R), torch.from_numpy(rec.ref.t)
        Rs = torch.from_numpy(np.stack([v.R for v in chosen]))
        ts = torch.from_numpy(np.stack([v.t for v in chosen]))
        R, t = relative_pose(Rr.expand_as(Rs), tr.expand_as(ts), Rs, ts)  # float64
        return {
            "ref_image": imgs[0].float(), "src_images": imgs[1:].float(),
            "ref_K": Ks[0].float(), "src_K": Ks[1:].float(), "rel_R": R.float(), "rel_t": t.float(),
            "ref_depth": depth.float(),
            "depth_min": torch.tensor(rec.ref.depth_min, dtype=torch.float32),
            "depth_max": torch.tensor(rec.ref.depth_max, dtype=torch.float32),
        }


def cam_view(cam_path: Path, image: Path) -> ViewRecord:
    extrinsic, K, d_min, d_max = read_cam_txt(cam_path)
    if not (0 < d_min < d_max and math.isfinite(d_max)):
        raise FormatError(cam_path, f"depth range [{d_min:g}, {d_max:g}] is not 0 < min < max")
    return ViewRecord(image, K, extrinsic[:3, :3].copy(), extrinsic[:3, 3].copy(), d_min, d_max)


def first_existing(paths, what: str) -> Path:
    for p in paths:
        if p.is_file():
            return p
    raise InputError(f"{paths[0]}: {what} not found")
