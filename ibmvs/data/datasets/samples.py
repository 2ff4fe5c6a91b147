"""What every training dataset returns, and the seeds that make its draws reproducible.

A sample is a dict of float32 tensors (one reference view, ``S`` sources), the keys
:data:`SAMPLE_KEYS`:

* ``ref_image [3, H, W]``, ``src_images [S, 3, H, W]``: RGB in [0, 1];
* ``ref_K [3, 3]``, ``src_K [S, 3, 3]``: intrinsics at the returned grids (COLMAP pixel convention);
* ``rel_R [S, 3, 3]``, ``rel_t [S, 3]``: source-from-reference poses, ``X_src = R X_ref + t``;
* ``ref_depth [H, W]``: GT z-depth of the reference, 0 where invalid;
* ``depth_min``, ``depth_max``: 0-dim tensors, the depth range the network searches.

Synthetic samples made with ``src_depths=True`` also hold ``src_depths [S, H, W]``, the sources'
GT z-depths (0 = invalid), for the ``"seen"`` loss pixels of :class:`ibmvs.train.TrainConfig`.

Synthetic seeds: the held-out validation scenes use seeds ``0 .. 999`` (:data:`VALIDATION_SEEDS`);
training scenes use ``10^6 + seed * 10^9 + index`` and so never overlap them.
"""
from __future__ import annotations

import hashlib

import torch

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


