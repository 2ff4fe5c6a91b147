"""Training datasets: synthetic scenes on the fly, MVSNet-style real datasets, COLMAP scenes with GT.

Every dataset returns the same sample dict (one reference view, ``S`` sources, float32 tensors):

* ``ref_image [3, H, W]``, ``src_images [S, 3, H, W]``: RGB in [0, 1];
* ``ref_K [3, 3]``, ``src_K [S, 3, 3]``: intrinsics at the returned grids (COLMAP pixel convention);
* ``rel_R [S, 3, 3]``, ``rel_t [S, 3]``: source-from-reference poses, ``X_src = R X_ref + t``;
* ``ref_depth [H, W]``: GT z-depth of the reference, 0 where invalid;
* ``depth_min``, ``depth_max``: 0-dim tensors, the depth range the network searches.

Randomness (the choice of sources among the best ``src_pool`` of the view list, the crop) is a
function of ``(seed, epoch, index)`` only (:func:`mix_seed`), so that a sample can be reproduced
and a training run resumed on the same data; call :meth:`set_epoch` once per pass.

Synthetic seeds: the held-out validation scenes use seeds ``0 .. 999`` (:data:`VALIDATION_SEEDS`);
training scenes use ``10^6 + seed * 10^9 + index`` and so never overlap them.

Real layouts (as distributed for MVSNet-family training):

* DTU training set: ``Cameras/train/{view:08d}_cam.txt`` (or ``Cameras/{view:08d}_cam.txt``,
  ``cams/...``), ``Cameras/pair.txt``, ``Rectified/scanX_train/rect_{view+1:03d}_{light}_r5000.png``
  and ``Depths/scanX_train/depth_map_{view:04d}.pfm`` (or ``Depths/scanX/``). When a
  ``Depths_raw/`` folder exists it is preferred (full-resolution GT, see below).
* BlendedMVS: ``<scene>/blended_images/{id:08d}.jpg``, ``<scene>/cams/{id:08d}_cam.txt``,
  ``<scene>/cams/pair.txt``, ``<scene>/rendered_depth_maps/{id:08d}.pfm``.

Grids. The intrinsics of a cam file may be written for another resolution than the images (the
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

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ibmvs.errors import FormatError, InputError
from ibmvs.geometry import crop_intrinsics, relative_pose, scale_intrinsics
from ibmvs.io import load_image, read_cam_txt, read_pair_txt, read_pfm

#: Seeds of the held-out synthetic validation scenes (never used for training).
VALIDATION_SEEDS = range(0, 1000)
#: First seed of the synthetic training scenes.
TRAIN_SEED_BASE = 10**6
#: Distance between the training streams of two values of ``seed``.
SEED_STRIDE = 10**9

#: The entries of every sample dict.
SAMPLE_KEYS = ("ref_image", "src_images", "ref_K", "src_K", "rel_R", "rel_t", "ref_depth", "depth_min", "depth_max")

STRIDE = 16  # image sizes must be multiples of this (the network's stride)


def mix_seed(*values: int) -> int:
    """A 63-bit seed that depends on every one of ``values`` (stable across runs and platforms)."""
    text = ",".join(str(int(v)) for v in values).encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little") >> 1


def collate(samples: list[dict]) -> dict:
    """Stack samples into a batch: every entry gets a leading ``[B]`` dimension."""
    if not samples:
        raise ValueError("collate: no samples")
    out = {}
    for key in samples[0]:
        out[key] = torch.stack([torch.as_tensor(s[key], dtype=torch.float32) for s in samples])
    return out


# ------------------------------------------------------------------------------------ synthetic
def synthetic_seed(seed: int, index: int) -> int:
    """Scene seed of training sample ``index`` of the stream ``seed`` (never a validation seed)."""
    if index < 0 or seed < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    return TRAIN_SEED_BASE + seed * SEED_STRIDE + index


def synthetic_sample(kind: str, scene_seed: int, num_src: int, width: int, height: int, device="cpu") -> dict:
    """One synthetic sample (see :func:`ibmvs.data.synthetic.sample_training_batch`), float32."""
    from ibmvs.data.synthetic import sample_training_batch  # noqa: PLC0415 (rendering is heavy to import)

    g = torch.Generator().manual_seed(int(scene_seed))
    s = sample_training_batch(kind, num_src, width, height, g, device)
    return {k: torch.as_tensor(s[k], dtype=torch.float32, device=device) for k in SAMPLE_KEYS}


class SyntheticDataset(Dataset):
    """Procedural training scenes rendered on the fly; sample ``i`` is a fixed scene.

    Scene ``i`` has the seed :func:`synthetic_seed(seed, i) <synthetic_seed>` and a kind drawn
    from ``kinds`` with ``kind_weights`` by a generator of that seed. The dataset is (practically)
    infinite: iterate it sequentially (``infinite = True``).

    Args:
        kinds: scene kinds, ``"object"`` and/or ``"room"``.
        num_src: sources per sample ``S``.
        width, height: image size (multiples of 16).
        seed: stream seed (different seeds give disjoint scenes).
        kind_weights: relative frequencies of ``kinds`` (default: equal).
        device: where the scenes are rendered (and the samples live).
        reuse: how many samples each rendered scene serves (1 = every sample is a new scene).
            Rendering a scene costs far more than a training step on it (hundreds of small
            kernels per view), so ``reuse > 1`` renders ``pool`` scenes and serves each ``reuse``
            times, in a shuffled order, within each block of ``pool * reuse`` samples
            (:meth:`scene_number`); the rendered scenes of the current block stay cached.
        pool: scenes per block when ``reuse > 1`` (the cache holds at most this many samples).
    """

    infinite = True

    def __init__(self, kinds=("object", "room"), num_src: int = 1, width: int = 320, height: int = 256, seed: int = 0,
                 kind_weights=None, device="cpu", length: int = 2**40, reuse: int = 1, pool: int = 64):
        if not kinds or any(k not in ("object", "room") for k in kinds):
            raise InputError(f"synthetic kinds must be 'object' and/or 'room', got {kinds}")
        if width % STRIDE or height % STRIDE or width <= 0 or height <= 0:
            raise InputError(f"synthetic image size must be multiples of {STRIDE}, got {width}x{height}")
        self.kinds = tuple(kinds)
        self.kind_weights = torch.as_tensor(kind_weights if kind_weights is not None else [1.0] * len(kinds), dtype=torch.float64)
        if self.kind_weights.shape != (len(self.kinds),) or (self.kind_weights < 0).any() or self.kind_weights.sum() <= 0:
            raise InputError(f"kind_weights must be one non-negative weight per kind, got {kind_weights}")
        self.num_src, self.width, self.height, self.seed = int(num_src), int(width), int(height), int(seed)
        self.device = torch.device(device)
        self.length = int(length)
        if int(reuse) < 1 or int(pool) < 1:
            raise InputError(f"scene reuse and pool must be >= 1, got {reuse}, {pool}")
        self.reuse, self.pool = int(reuse), int(pool)
        self._cache: dict[int, dict] = {}  # scene number -> sample, the scenes of one block
        self._cache_block = -1

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:
        """No-op (the order of the samples is fixed by their indices)."""

    def scene_number(self, index: int) -> int:
        """The scene that sample ``index`` shows: ``index`` itself without reuse; else, in block
        ``b = index // (pool * reuse)``, scene ``b * pool + j`` for a shuffled (seeded by the
        block) sequence in which every ``j < pool`` occurs ``reuse`` times."""
        if self.reuse == 1:
            return index
        n = self.pool * self.reuse
        block, pos = divmod(index, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(mix_seed(self.seed, block, 11)))
        return block * self.pool + int(order[pos]) % self.pool

    def scene(self, index: int) -> tuple[str, int]:
        """``(kind, scene_seed)`` of sample ``index``."""
        return self._scene(self.scene_number(index))

    def _scene(self, number: int) -> tuple[str, int]:
        scene_seed = synthetic_seed(self.seed, number)
        g = torch.Generator().manual_seed(mix_seed(scene_seed, 1))
        k = int(torch.multinomial(self.kind_weights / self.kind_weights.sum(), 1, generator=g))
        return self.kinds[k], scene_seed

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.length:
            raise IndexError(index)
        number = self.scene_number(index)
        kind, scene_seed = self._scene(number)
        if self.reuse == 1:
            return synthetic_sample(kind, scene_seed, self.num_src, self.width, self.height, self.device)
        block = index // (self.pool * self.reuse)
        if block != self._cache_block:
            self._cache, self._cache_block = {}, block
        if number not in self._cache:
            self._cache[number] = synthetic_sample(kind, scene_seed, self.num_src, self.width, self.height, self.device)
        return self._cache[number]


# ------------------------------------------------------------------------------------ real data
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


def _cam_view(cam_path: Path, image: Path) -> ViewRecord:
    extrinsic, K, d_min, d_max = read_cam_txt(cam_path)
    if not (0 < d_min < d_max and math.isfinite(d_max)):
        raise FormatError(cam_path, f"depth range [{d_min:g}, {d_max:g}] is not 0 < min < max")
    return ViewRecord(image, K, extrinsic[:3, :3].copy(), extrinsic[:3, 3].copy(), d_min, d_max)


def _first_existing(paths, what: str) -> Path:
    for p in paths:
        if p.is_file():
            return p
    raise InputError(f"{paths[0]}: {what} not found")


# ------------------------------------------------------------------------------------ DTU
def dtu_records(root: Path, scans: list[str] | None = None, lights=range(7), depth_dir: str | None = None) -> list[SampleRecord]:
    """Samples of the DTU training layout (one per scan, reference view and light)."""
    root = Path(root)
    pair_path = _first_existing([root / "Cameras" / "pair.txt", root / "Cameras" / "train" / "pair.txt", root / "pair.txt"], "DTU pair.txt")
    pairs = read_pair_txt(pair_path)
    cam_dirs = [root / "Cameras" / "train", root / "Cameras", root / "cams"]
    cam_dir = next((d for d in cam_dirs if (d / f"{pairs[0][0]:08d}_cam.txt").is_file()), None)
    if cam_dir is None:
        raise InputError(f"{root}: no DTU cam files ({cam_dirs[0]}/{pairs[0][0]:08d}_cam.txt or {cam_dirs[1]}/...)")
    if depth_dir is None:
        depth_dir = "Depths_raw" if (root / "Depths_raw").is_dir() else "Depths"
    rect = root / "Rectified"
    if scans is None:
        if not rect.is_dir():
            raise InputError(f"{rect}: DTU image folder not found")
        scans = sorted(p.name.removesuffix("_train") for p in rect.iterdir() if p.is_dir() and p.name.startswith("scan"))
    if not scans:
        raise InputError(f"{rect}: no scan folders")
    views: dict[int, tuple] = {}
    records = []
    for scan in scans:
        img_dir = next((d for d in (rect / f"{scan}_train", rect / scan) if d.is_dir()), None)
        if img_dir is None:
            raise InputError(f"{rect / (scan + '_train')}: DTU images of {scan} not found")
        dep_dir = next((d for d in (root / depth_dir / f"{scan}_train", root / depth_dir / scan) if d.is_dir()), None)
        if dep_dir is None:
            raise InputError(f"{root / depth_dir / (scan + '_train')}: DTU depth maps of {scan} not found")
        for light in lights:
            for ref, srcs in pairs:
                def view(i):
                    if i not in views:
                        views[i] = read_cam_txt(cam_dir / f"{i:08d}_cam.txt")
                    ext, K, d0, d1 = views[i]
                    return ViewRecord(img_dir / f"rect_{i + 1:03d}_{light}_r5000.png", K, ext[:3, :3].copy(), ext[:3, 3].copy(), d0, d1)

                records.append(SampleRecord(view(ref), dep_dir / f"depth_map_{ref:04d}.pfm", [view(s) for s, _ in srcs]))
    return records


# ------------------------------------------------------------------------------------ BlendedMVS
def _is_blended_scene(p: Path) -> bool:
    return (p / "cams" / "pair.txt").is_file() and (p / "blended_images").is_dir()


def blendedmvs_records(root: Path, scenes: list[str] | None = None) -> list[SampleRecord]:
    """Samples of BlendedMVS scenes (``root`` is one scene or a folder of scenes)."""
    root = Path(root)
    if _is_blended_scene(root):
        scene_dirs = [root]
    else:
        if scenes is None:
            for list_name in ("training_list.txt", "all_list.txt"):
                if (root / list_name).is_file():
                    scenes = [s for s in (root / list_name).read_text().split() if s]
                    break
        if scenes is None:
            scene_dirs = sorted(p for p in root.iterdir() if p.is_dir() and _is_blended_scene(p)) if root.is_dir() else []
        else:
            scene_dirs = [root / s for s in scenes]
    if not scene_dirs:
        raise InputError(f"{root}: no BlendedMVS scene (<scene>/cams/pair.txt and <scene>/blended_images/)")
    records = []
    for sd in scene_dirs:
        pairs = read_pair_txt(sd / "cams" / "pair.txt")
        cache: dict[int, ViewRecord] = {}

        def view(i):
            if i not in cache:
                cache[i] = _cam_view(sd / "cams" / f"{i:08d}_cam.txt", sd / "blended_images" / f"{i:08d}.jpg")
            return cache[i]

        for ref, srcs in pairs:
            records.append(SampleRecord(view(ref), sd / "rendered_depth_maps" / f"{ref:08d}.pfm", [view(s) for s, _ in srcs]))
    return records


class MVSNetDataset(ViewDataset):
    """DTU training set or BlendedMVS in the common MVSNet layout (see the module docstring).

    Args:
        root: the dataset folder (DTU: holding ``Cameras/``, ``Rectified/``, ``Depths/``;
            BlendedMVS: one scene or a folder of scenes).
        layout: ``"auto"``, ``"dtu"`` or ``"blendedmvs"``.
        scans: DTU scans (``["scan1", ...]``) or BlendedMVS scene names; default: all found
            (BlendedMVS: ``training_list.txt`` when present).
        lights: DTU light indices (0..6).
        depth_dir: DTU depth folder (default ``Depths_raw`` when present, else ``Depths``).
        **kwargs: see :class:`ViewDataset`.
    """

    def __init__(self, root, layout: str = "auto", scans=None, lights=range(7), depth_dir=None, **kwargs):
        root = Path(root)
        if layout == "auto":
            layout = detect_layout(root)
        if layout == "dtu":
            records = dtu_records(root, scans, lights, depth_dir)
        elif layout == "blendedmvs":
            records = blendedmvs_records(root, scans)
        else:
            raise InputError(f"{root}: MVSNetDataset layout must be 'dtu' or 'blendedmvs', got {layout!r}")
        self.layout = layout
        super().__init__(records, name=str(root), **kwargs)


# ------------------------------------------------------------------------------------ COLMAP + GT
def _gt_depth_path(gt_dir: Path, name: str) -> Path:
    stem = name.rsplit(".", 1)[0] if "." in Path(name).name else name
    bases = dict.fromkeys([name, stem, Path(name).stem])  # e.g. "a/0001.png", "a/0001", "0001"
    candidates = [gt_dir / f"{b}{ext}" for b in bases for ext in (".pfm", ".npy")]
    for c in candidates:
        if c.is_file():
            return c
    raise InputError(f"{candidates[0]}: GT depth map of image {name!r} not found (.pfm or .npy)")


def colmap_gt_records(root: Path, src_pool: int = 10, depth_range: tuple[float, float] | None = None) -> list[SampleRecord]:
    """Samples of a COLMAP scene ``root/{sparse,images,gt/depth}`` (sources and depth ranges
    from the sparse model, as at inference; ``depth_range`` overrides the ranges)."""
    from ibmvs.scene import Scene  # noqa: PLC0415
    from ibmvs.view_selection import ViewSelectionConfig, plan_views  # noqa: PLC0415

    root = Path(root)
    sparse = next((p for p in (root / "sparse",) if p.is_dir()), None)
    if sparse is None:
        raise InputError(f"{root / 'sparse'}: COLMAP sparse model folder not found")
    scene = Scene.load(sparse, root / "images")
    for v in scene.views:
        if v.needs_undistortion:
            raise InputError(f"{root}: image {v.name!r} has a distorted camera; undistort the scene first")
    plan = plan_views(scene, ViewSelectionConfig(num_src=src_pool), depth_range=depth_range)
    gt_dir = root / "gt" / "depth"
    views = [
        ViewRecord(v.image_path, np.asarray(v.K, np.float64), np.asarray(v.R, np.float64), np.asarray(v.t, np.float64),
                   float(plan.depth.ranges[i, 0]), float(plan.depth.ranges[i, 1]))
        for i, v in enumerate(scene.views)
    ]
    return [SampleRecord(views[i], _gt_depth_path(gt_dir, v.name), [views[j] for j in plan.sources[i]])
            for i, v in enumerate(scene.views)]


class ColmapGTDataset(ViewDataset):
    """COLMAP scenes with GT depth maps: ``<scene>/sparse/``, ``<scene>/images/``,
    ``<scene>/gt/depth/<image name>.pfm|.npy`` (e.g. what ``ibmvs synth`` writes).

    ``root`` is one scene or a folder of scenes. The cameras' K is used as is (intrinsics_scale 1).

    Args:
        root: scene folder(s).
        depth_range: ``(d_min, d_max)`` for every view instead of the sparse-model ranges.
        **kwargs: see :class:`ViewDataset`.
    """

    def __init__(self, root, depth_range=None, **kwargs):
        root = Path(root)
        scene_dirs = [root] if (root / "sparse").is_dir() else sorted(
            p for p in (root.iterdir() if root.is_dir() else []) if (p / "sparse").is_dir() and (p / "gt").is_dir())
        if not scene_dirs:
            raise InputError(f"{root}: no COLMAP scene with GT (sparse/, images/, gt/depth/)")
        records = []
        for sd in scene_dirs:
            records += colmap_gt_records(sd, kwargs.get("src_pool", 10), depth_range)
        kwargs.setdefault("intrinsics_scale", 1.0)
        super().__init__(records, name=str(root), **kwargs)


# ------------------------------------------------------------------------------------ detection
def detect_layout(root) -> str:
    """``"dtu"``, ``"blendedmvs"`` or ``"colmap"`` for a dataset folder (InputError otherwise)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: dataset folder not found")
    if (root / "Rectified").is_dir() and ((root / "Cameras").is_dir() or (root / "cams").is_dir()):
        return "dtu"
    if _is_blended_scene(root) or any(_is_blended_scene(p) for p in root.iterdir() if p.is_dir()):
        return "blendedmvs"
    if (root / "sparse").is_dir() or any((p / "sparse").is_dir() and (p / "gt").is_dir() for p in root.iterdir() if p.is_dir()):
        return "colmap"
    raise InputError(
        f"{root}: unknown dataset layout (expected DTU Cameras/ + Rectified/, BlendedMVS <scene>/cams/pair.txt, "
        "or COLMAP sparse/ + images/ + gt/depth/)"
    )


def open_dataset(path, **kwargs) -> Dataset:
    """The dataset in folder ``path`` (layout detected; ``kwargs`` as for :class:`ViewDataset`)."""
    layout = detect_layout(path)
    if layout == "colmap":
        return ColmapGTDataset(path, **kwargs)
    return MVSNetDataset(path, layout=layout, **kwargs)


__all__ = [
    "SyntheticDataset", "MVSNetDataset", "ColmapGTDataset", "ViewDataset", "SampleRecord", "ViewRecord",
    "collate", "mix_seed", "synthetic_seed", "synthetic_sample", "open_dataset", "detect_layout",
    "VALIDATION_SEEDS", "TRAIN_SEED_BASE", "SEED_STRIDE", "dtu_records", "blendedmvs_records", "colmap_gt_records",
]
