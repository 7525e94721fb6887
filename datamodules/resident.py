"""Resident training data: the train split's features on the training device as one tensor, each
batch gathered there by index arithmetic.

The batches are the loader path's (MotionDataset items through MotionCollate, cut by the same
LengthBucketBatchSampler), bitwise: the same motions in the same order, the same window starts
(`MotionDataset.item_starts`, the crop rule of `__getitem__` for many items at once), the same
frame count, padding (exact zeros) and masks. A batch is one gather of rows,
`frames[first_row + arange(N)]`, the frames past a short motion's end taken from a row of zeros:
no worker processes, no per-item Python, no collate, and on an accelerator no host-to-device copy
of motion data per step (each epoch sends the batches' first rows and lengths once, 16 bytes a
motion).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from datamodules.collate import round_up
from datamodules.dataset import InMemoryFeatures, MotionDataset
from datamodules.npy import MotionDataError
from datamodules.samplers import LengthBucketBatchSampler

log = logging.getLogger(__name__)

BYTES_PER_VALUE = 4  # the features are float32
RESIDENT_FREE_FRACTION = 0.5  # resident="auto" on a GPU: the features take at most this of its free memory
PADDED = "padded"  # batch key: whether any frame of the batch is padding, known on the host (no device read)


def lightning_shards_training(trainer: Any) -> bool:
    """Whether Lightning puts a DistributedSampler into a train DataLoader under `trainer`: its data
    connector does so when the strategy is distributed (DDP and the like, even on one device) and
    Trainer(use_distributed_sampler=True), the default."""
    connector = trainer._accelerator_connector
    return bool(connector.use_distributed_sampler and connector.is_distributed)


def resident_fits(needed: int, device: torch.device, mmap: bool) -> bool:
    """data.resident=auto: whether `needed` bytes of features go resident on `device` (on the CPU
    unless memory-mapped; on CUDA within RESIDENT_FREE_FRACTION of the free memory). Logged."""
    if device.type == "cpu":
        fits, why = not mmap, "data.mmap=true keeps the features out of memory"
    elif device.type == "cuda":
        free = torch.cuda.mem_get_info(device)[0]
        fits = needed <= RESIDENT_FREE_FRACTION * free
        why = f"more than {RESIDENT_FREE_FRACTION:.0%} of the {free / 1e9:.2f} GB free on {device}"
    else:
        fits, why = False, f"no free-memory query for {device.type} devices"
    if fits:
        log.info(
            "data.resident=auto: train batches gathered on %s (%.2f GB of features)", device, needed / 1e9
        )
    else:
        log.info(
            "data.resident=auto: the DataLoader path (%.2f GB of features: %s); data.resident=true forces "
            "resident batches",
            needed / 1e9,
            why,
        )
    return fits


class ResidentFeatures:
    """A dataset's normalised motions in one (F, D) float32 tensor on one device: the whole motion
    of item i at rows `first_rows[i] : first_rows[i] + dataset.lengths[i]`, and a row of zeros,
    `padding_row`, that padded frames are gathered from."""

    def __init__(self, frames: Tensor, first_rows: np.ndarray, padding_row: int) -> None:
        self.frames = frames  # (F, D)
        self.first_rows = np.asarray(first_rows, dtype=np.int64)  # (n,)
        self.padding_row = int(padding_row)

    @property
    def device(self) -> torch.device:
        return self.frames.device

    def gather(self, rows: Tensor) -> Tensor:
        """(R, D) copies of the frames at `rows` (R,) long, on the store's device. On the CPU through
        NumPy, whose row gather runs several times faster there than torch's index_select."""
        if self.frames.device.type == "cpu":
            return torch.from_numpy(self.frames.numpy()[rows.numpy()])
        return self.frames.index_select(0, rows)

    @staticmethod
    def bytes_needed(dataset: MotionDataset, dim: int) -> int:
        """What `of(dataset, device)` allocates on the device (nothing more on the CPU for
        in-memory features, which are used as they are)."""
        features = dataset.features
        if isinstance(features, InMemoryFeatures):
            return features.features.numel() * BYTES_PER_VALUE
        return (int(dataset.lengths.sum()) + 1) * dim * BYTES_PER_VALUE

    @classmethod
    def of(cls, dataset: MotionDataset, device: torch.device, dim: int) -> ResidentFeatures:
        """The features of `dataset` on `device`. In-memory features: their one tensor (on the CPU
        that tensor itself, no copy; motions left out by the length filters come along).
        Memory-mapped ones: the dataset's motions read file by file into a tensor allocated on
        `device`, never the whole split on the host."""
        features = dataset.features
        try:
            if isinstance(features, InMemoryFeatures):
                frames = features.features.to(device)
                return cls(frames, features.offsets[dataset.rows], features.padding_row)
            ends = np.cumsum(dataset.lengths)
            frames = torch.empty(int(ends[-1]) + 1, dim, dtype=torch.float32, device=device)
            for row, first, length in zip(dataset.rows, ends - dataset.lengths, dataset.lengths, strict=True):
                frames[first : first + length] = features.frames(int(row), 0, int(length))
            frames[-1] = 0.0
            return cls(frames, ends - dataset.lengths, len(frames) - 1)
        except torch.OutOfMemoryError as e:
            gigabytes = cls.bytes_needed(dataset, dim) / 1e9
            raise MotionDataError(
                f"data.resident: the train split's features ({gigabytes:.2f} GB) do not fit on {device}: "
                f"set data.resident=false (the DataLoader path)"
            ) from e


@dataclass
class _EpochPlan:
    """The batches left in one epoch, on the host as arrays and on the device as two tensors.

    order (M,) dataset indices, batch k being order[bounds[k]:bounds[k + 1]]; first_rows and
    lengths (M,) long tensors on the device: each item's first row in the store and its frames.
    """

    order: np.ndarray
    bounds: np.ndarray
    item_lengths: np.ndarray
    first_rows: Tensor
    lengths: Tensor

    def __len__(self) -> int:
        return len(self.bounds) - 1


class ResidentBatches:
    """The train batches of `dataset` cut by `batch_sampler`, gathered from `store`: bitwise what
    ResumableDataLoader(dataset, batch_sampler, MotionCollate(pad_multiple)) yields, on the store's
    device.

    Each batch: {"motion" (B, N, D) float32, "mask" (B, N) bool, "length" (B,) long, "name"
    list[str]}, N the batch's longest item rounded up to `pad_multiple`, and PADDED: a bool, False
    when every frame is real (the LightningModule then skips the masked path without reading the
    mask back from the device).

    An iterable with a length for Lightning's fit loop; `state_dict()` / `load_state_dict()` as
    ResumableDataLoader's ({"epoch", "batches"} consumed: there is no prefetching), which Lightning
    saves and restores; `batch_sampler` and `sampler` where Lightning looks for `set_epoch`.
    """

    def __init__(
        self,
        dataset: MotionDataset,
        batch_sampler: LengthBucketBatchSampler,
        store: ResidentFeatures,
        pad_multiple: int = 4,
    ) -> None:
        self.items, self.batch_sampler, self.store = dataset, batch_sampler, store
        self.pad_multiple = int(pad_multiple)
        longest = round_up(int(dataset.item_lengths.max(initial=1)), self.pad_multiple)
        self._steps = torch.arange(longest, device=store.device)  # (N_max,) frame offsets
        self._consumed: dict[str, int] | None = None

    @property
    def sampler(self) -> Any:
        """The batch sampler's index sampler (EpochRandomSampler, or a DistributedSampler)."""
        return self.batch_sampler.sampler

    def __len__(self) -> int:
        return len(self.batch_sampler)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        epoch, skip, batches = self.batch_sampler.start_epoch()
        self._consumed = {"epoch": epoch, "batches": skip}
        plan = self._plan(epoch, batches)
        for k in range(len(plan)):
            batch = self._gather(plan, k)
            self._consumed["batches"] += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        """{"epoch", "batches"}: the epoch and the batches of it consumed so far."""
        return dict(self._consumed) if self._consumed is not None else self.batch_sampler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume `state["epoch"]` after its first `state["batches"]` batches."""
        self.batch_sampler.load_state_dict(state)
        self._consumed = None

    def _plan(self, epoch: int, batches: list[np.ndarray]) -> _EpochPlan:
        order = np.concatenate(batches) if batches else np.zeros(0, dtype=np.int64)
        bounds = np.cumsum([0, *map(len, batches)])
        item_lengths = self.items.item_lengths[order]
        first_rows = self.store.first_rows[order] + self.items.item_starts(order, epoch)
        device = self.store.device
        return _EpochPlan(
            order,
            bounds,
            item_lengths,
            torch.from_numpy(first_rows).to(device),
            torch.from_numpy(item_lengths).to(device),
        )

    def _gather(self, plan: _EpochPlan, k: int) -> dict[str, Any]:
        """Batch k of `plan`; its shapes come from the host's copy of the lengths (no device sync)."""
        part = slice(int(plan.bounds[k]), int(plan.bounds[k + 1]))
        host_lengths = plan.item_lengths[part]
        frames = round_up(int(host_lengths.max()), self.pad_multiple)
        short = int(host_lengths.min()) < frames  # some frames are padding
        steps, lengths = self._steps[:frames], plan.lengths[part]
        mask = steps[None, :] < lengths[:, None]  # (B, N)
        rows = plan.first_rows[part, None] + steps[None, :]  # (B, N)
        if short:
            rows = torch.where(mask, rows, self.store.padding_row)  # padded frames: the zero row
        motion = self.store.gather(rows.reshape(-1)).view(len(host_lengths), frames, -1)
        names = self.items.names
        return {
            "motion": motion,
            "mask": mask,
            "length": lengths.clone(),
            "name": [names[i] for i in plan.order[part].tolist()],
            PADDED: short,
        }
