"""Datasets, padding/masking collate, samplers and the LightningDataModule of motion-rvq.

    from datamodules import MotionDataModule
    dm = MotionDataModule(data_dir=..., batch_size=64)
    dm.setup("fit"); batch = next(iter(dm.train_dataloader()))

The public names load lazily, so `import datamodules` (and `datamodules.stats`) does not import
Lightning or torch until one of them is used.
"""

from __future__ import annotations

from motion_rvq.lazy import lazy_names

_LAZY = {
    "MotionDataModule": "datamodules.datamodule",
    "MotionDataWarning": "datamodules.datamodule",
    "MotionDataset": "datamodules.dataset",
    "MotionDataError": "datamodules.npy",
    "InMemoryFeatures": "datamodules.dataset",
    "MemmapFeatures": "datamodules.dataset",
    "read_split": "datamodules.dataset",
    "MotionCollate": "datamodules.collate",
    "collate_motions": "datamodules.collate",
    "EpochRandomSampler": "datamodules.samplers",
    "LengthBucketBatchSampler": "datamodules.samplers",
    "ResumableDataLoader": "datamodules.samplers",
    "ResidentBatches": "datamodules.resident",
    "ResidentFeatures": "datamodules.resident",
    "compute_mean_std": "datamodules.stats",
}

__all__ = list(_LAZY)


__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())
