"""Training datasets: synthetic scenes on the fly, MVSNet-style real datasets, COLMAP scenes with GT.

Every dataset returns the same sample dict (:mod:`~ibmvs.data.datasets.samples`: one reference
view, ``S`` sources, float32 tensors) and draws its randomness from ``(seed, epoch, index)`` only,
so that a sample can be reproduced and a training run resumed on the same data.

* :mod:`~ibmvs.data.datasets.samples`: the sample keys, the seeds, :func:`collate`;
* :mod:`~ibmvs.data.datasets.synthetic_stream`: :class:`SyntheticDataset`, scenes rendered on the fly;
* :mod:`~ibmvs.data.datasets.views`: :class:`ViewDataset`, the base of the real datasets (records,
  GT depth files, intrinsics scale, crops);
* :mod:`~ibmvs.data.datasets.mvsnet`: DTU and BlendedMVS (:class:`MVSNetDataset`);
* :mod:`~ibmvs.data.datasets.colmap_gt`: COLMAP scenes with ``gt/depth`` (:class:`ColmapGTDataset`);
* :mod:`~ibmvs.data.datasets.layout`: which of these a folder holds; :func:`open_dataset` opens it.
"""
from __future__ import annotations

from torch.utils.data import Dataset

from ibmvs.data.datasets.colmap_gt import ColmapGTDataset, colmap_gt_records
from ibmvs.data.datasets.layout import detect_layout
from ibmvs.data.datasets.mvsnet import MVSNetDataset, blendedmvs_records, dtu_records
from ibmvs.data.datasets.samples import (
    SAMPLE_KEYS, SEED_STRIDE, STRIDE, TRAIN_SEED_BASE, VALIDATION_SEEDS, collate, mix_seed,
)
from ibmvs.data.datasets.synthetic_stream import SyntheticDataset, synthetic_sample, synthetic_seed
from ibmvs.data.datasets.views import SampleRecord, ViewDataset, ViewRecord, auto_intrinsics_scale


def open_dataset(path, **kwargs) -> Dataset:
    """The dataset in folder ``path`` (layout detected; ``kwargs`` as for :class:`ViewDataset`)."""
    layout = detect_layout(path)
    if layout == "colmap":
        return ColmapGTDataset(path, **kwargs)
    return MVSNetDataset(path, layout=layout, **kwargs)


__all__ = [
    "SyntheticDataset", "MVSNetDataset", "ColmapGTDataset", "ViewDataset", "SampleRecord", "ViewRecord",
    "collate", "mix_seed", "synthetic_seed", "synthetic_sample", "open_dataset", "detect_layout",
    "auto_intrinsics_scale", "SAMPLE_KEYS", "STRIDE", "VALIDATION_SEEDS", "TRAIN_SEED_BASE", "SEED_STRIDE",
    "dtu_records", "blendedmvs_records", "colmap_gt_records",
]
