"""Datasets, padding/masking collate, samplers and the LightningDataModule of motion-rvq.

    from datamodules import MotionDataModule
    dm = MotionDataModule(data_dir=..., batch_size=64)
    dm.setup("fit"); batch = next(iter(dm.train_dataloader()))

The public names load lazily, so `import datamodules` (and `datamodules.io`, `datamodules.stats`)
does not import Lightning or torch until one of them is used.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "MotionDataModule": "datamodules.datamodule",
    "MotionDataWarning": "datamodules.datamodule",
    "MotionDataset": "datamodules.dataset",
    "MotionDataError": "datamodules.dataset",
    "InMemoryFeatures": "datamodules.dataset",
    "MemmapFeatures": "datamodules.dataset",
    "read_split": "datamodules.dataset",
    "MotionCollate": "datamodules.collate",
    "collate_motions": "datamodules.collate",
    "EpochRandomSampler": "datamodules.samplers",
    "LengthBucketBatchSampler": "datamodules.samplers",
    "ResumableDataLoader": "datamodules.samplers",
    "compute_mean_std": "datamodules.stats",
    "save_npy_atomic": "datamodules.io",
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'datamodules' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
