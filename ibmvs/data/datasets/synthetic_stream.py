"""Procedural training scenes rendered on the fly (:class:`SyntheticDataset`)."""
from __future__ import annotations

import torch
from torch.utils.data import Dataset

from ibmvs.data.datasets.samples import SAMPLE_KEYS, SEED_STRIDE, STRIDE, TRAIN_SEED_BASE, mix_seed
from ibmvs.errors import InputError


def synthetic_seed(seed: int, index: int) -> int:
    """Scene seed of training sample ``index`` of the stream ``seed`` (never a validation seed)."""
    if index < 0 or seed < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    return TRAIN_SEED_BASE + seed * SEED_STRIDE + index


def synthetic_sample(kind: str, scene_seed: int, num_src: int, width: int, height: int, device="cpu",
                     src_depths: bool = False, grain: float = 0.0, narrow: float = 0.0, finer: float = 0.0) -> dict:
    """One synthetic sample (see :func:`ibmvs.data.synthetic.sample_training_batch`, also for
    ``grain``, ``narrow`` and ``finer``), float32: the keys :data:`SAMPLE_KEYS`, and ``src_depths`` if asked for."""
    from ibmvs.data.synthetic import sample_training_batch  # noqa: PLC0415 (rendering is heavy to import)

    g = torch.Generator().manual_seed(int(scene_seed))
    s = sample_training_batch(kind, num_src, width, height, g, device, grain=grain, narrow=narrow, finer=finer)
    keys = SAMPLE_KEYS + (("src_depths",) if src_depths else ())
    return {k: torch.as_tensor(s[k], dtype=torch.float32, device=device) for k in keys}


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
        src_depths: also return the sources' GT depths ``src_depths [S, H, W]``.
        grain: share of each scene's materials with a pixel-scale grain (training only; see
            :func:`~ibmvs.data.synthetic.sample_training_batch`).
        narrow: share of the samples with narrowed source baselines (training only; the same).
        finer: share of each scene's materials with finer patterns (training only; the same).
    """

    infinite = True

    def __init__(self, kinds=("object", "room"), num_src: int = 1, width: int = 320, height: int = 256, seed: int = 0,
                 kind_weights=None, device="cpu", length: int = 2**40, reuse: int = 1, pool: int = 64,
                 src_depths: bool = False, grain: float = 0.0, narrow: float = 0.0, finer: float = 0.0):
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
        self.src_depths = bool(src_depths)
        self.grain = float(grain)
        self.narrow = float(narrow)
        self.finer = float(finer)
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
            return synthetic_sample(kind, scene_seed, self.num_src, self.width, self.height, self.device, self.src_depths,
                                    self.grain, self.narrow, self.finer)
        block = index // (self.pool * self.reuse)
        if block != self._cache_block:
            self._cache, self._cache_block = {}, block
        if number not in self._cache:
            self._cache[number] = synthetic_sample(kind, scene_seed, self.num_src, self.width, self.height, self.device, self.src_depths,
                                    self.grain, self.narrow, self.finer)
        return self._cache[number]
