"""Seeded, resumable sampling: one permutation per epoch, length-bucketed batches, exact mid-epoch resume;
and the loader workers that num_workers="auto" takes.

Every random choice is a pure function of (seed, epoch[, index]), never of global RNG state, so the
same seed gives the same batches whatever the number of worker processes, and a resumed run can
recompute an epoch's batches and skip the ones already consumed.

The batch sampler yields lists of `(index, epoch)` keys: the epoch travels with each index into the
(possibly persistent) worker processes, whose copy of the dataset never sees `set_epoch`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, RandomSampler, Sampler

MAX_AUTO_WORKERS = 4  # num_workers="auto" uses at most this many loader processes

ItemKey = tuple[int, int]  # (dataset index, epoch)
_BATCH_STREAM, _ORDER_STREAM = 1, 0  # independent random streams drawn from (seed, epoch)


def epoch_rng(seed: int, epoch: int, stream: int = 0) -> np.random.Generator:
    """A generator determined by (seed, epoch, stream) alone."""
    return np.random.default_rng([int(seed), int(epoch), int(stream)])


class EpochRandomSampler(RandomSampler):
    """A permutation of range(num_samples), drawn from (seed, epoch); `set_epoch` picks the epoch.

    A RandomSampler subclass so that Lightning knows it shuffles (under DDP it then swaps in a
    shuffling DistributedSampler, whose `epoch` the batch sampler reads the same way).
    """

    def __init__(self, num_samples: int, seed: int = 0) -> None:
        super().__init__(range(int(num_samples)))
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[int]:
        yield from epoch_rng(self.seed, self.epoch, _ORDER_STREAM).permutation(len(self.data_source)).tolist()

    def __len__(self) -> int:
        return len(self.data_source)


def bucket_by_length(order: np.ndarray, lengths: np.ndarray, bucket_size: int) -> np.ndarray:
    """Sort `order` (indices) by length within consecutive chunks of `bucket_size`.

    Chunks alternate ascending / descending, so a batch cut across a chunk boundary joins
    motions of similar length too. Sorting is stable: equal lengths keep their random order.
    """
    chunks = []
    for k, start in enumerate(range(0, len(order), bucket_size)):
        chunk = order[start : start + bucket_size]
        keys = lengths[chunk] if k % 2 == 0 else -lengths[chunk]
        chunks.append(chunk[np.argsort(keys, kind="stable")])
    return np.concatenate(chunks) if chunks else order


class LengthBucketBatchSampler(BatchSampler):
    """Batches of similar length: little of a padded batch is padding.

    Each epoch: take the indices of `sampler` (a seeded permutation), sort them by length within
    chunks of `bucket_size` indices, cut batches of `batch_size`, and shuffle the batches with
    (seed, epoch). Every index of the sampler comes exactly once per epoch. `bucket_size=None` (or
    <= batch_size) gives plain random batches in the sampler's order; `shuffle=False` keeps the
    batches in order.

    The epoch is the sampler's (`sampler.epoch`, set by `set_epoch`; Lightning calls
    `batch_sampler.sampler.set_epoch` each epoch). `state_dict()` holds the epoch and how many
    batches this sampler has yielded in it; after `load_state_dict(state)` the next iteration over
    that epoch skips those batches. A DataLoader with workers draws batches ahead of its consumer:
    resume from `ResumableDataLoader.state_dict()`, which counts what the consumer received.

    lengths: (len(dataset),) frames of each item (after cropping), indexed by dataset index.
    """

    def __init__(
        self,
        sampler: Sampler[int],
        batch_size: int,
        drop_last: bool = False,
        *,
        lengths: Sequence[int] | np.ndarray,
        bucket_size: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__(sampler, batch_size, drop_last)
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.bucket_size = bucket_size
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self._epoch = 0
        self._pending: dict[str, int] | None = None  # a loaded state not yet resumed from
        self._progress: dict[str, int] | None = None  # the epoch being (or last) iterated

    @property
    def epoch(self) -> int:
        return int(getattr(self.sampler, "epoch", self._epoch))

    def set_epoch(self, epoch: int) -> None:
        self._epoch = int(epoch)
        if hasattr(self.sampler, "set_epoch"):
            self.sampler.set_epoch(int(epoch))

    def __len__(self) -> int:
        n = len(self.sampler)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def epoch_batches(self, epoch: int | None = None) -> list[np.ndarray]:
        """All batches (arrays of dataset indices) of `epoch` (default: the current one, else it
        becomes the current one), in yield order, nothing skipped."""
        epoch = self.epoch if epoch is None else int(epoch)
        if epoch != self.epoch:
            self.set_epoch(epoch)
        order = np.fromiter(iter(self.sampler), dtype=np.int64)
        if self.bucket_size is not None and self.bucket_size > self.batch_size:
            order = bucket_by_length(order, self.lengths, self.bucket_size)
        stop = len(self) * self.batch_size if self.drop_last else len(order)
        batches = [order[i : min(i + self.batch_size, stop)] for i in range(0, stop, self.batch_size)]
        if self.shuffle:
            perm = epoch_rng(self.seed, epoch, _BATCH_STREAM).permutation(len(batches))
            batches = [batches[p] for p in perm]
        return batches

    def resume_point(self, epoch: int) -> int:
        """How many batches of `epoch` the next iteration skips (from a loaded state)."""
        pending = self._pending
        return pending["batches"] if pending is not None and pending["epoch"] == epoch else 0

    def start_epoch(self) -> tuple[int, int, list[np.ndarray]]:
        """Begin iterating the current epoch: (epoch, batches skipped, the batches still to yield).
        A loaded state is used up; `state_dict` then counts from the batches skipped."""
        epoch = self.epoch
        skip = self.resume_point(epoch)
        self._pending = None
        self._progress = {"epoch": epoch, "batches": skip}
        return epoch, skip, self.epoch_batches(epoch)[skip:]

    def __iter__(self) -> Iterator[list[ItemKey]]:
        epoch, _, batches = self.start_epoch()
        for batch in batches:
            self._progress["batches"] += 1
            yield [(int(i), epoch) for i in batch]

    def state_dict(self) -> dict[str, int]:
        """{"epoch", "batches"}: the epoch and the batches of it yielded so far."""
        if self._pending is not None:
            return dict(self._pending)
        if self._progress is not None:
            return dict(self._progress)
        return {"epoch": self.epoch, "batches": 0}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume `state["epoch"]` after its first `state["batches"]` batches (sets the epoch too)."""
        self._pending = checked_loader_state(state)
        self.set_epoch(self._pending["epoch"])


class UnpaddedDistributedSampler(DistributedSampler):
    """Evaluation on several ranks: rank r of R takes items r, r + R, r + 2R, ... of the dataset, in
    order, so every item is evaluated exactly once over the ranks.

    torch's DistributedSampler (which Lightning puts in every validation loader under DDP) pads
    the ranks to equal counts with repeated items, which sums of errors would count twice. Ranks
    may differ here by one item, which evaluation allows. Being a DistributedSampler, Lightning
    keeps it as it is. With fewer items than ranks, the ranks past the last item take item
    `rank % len(dataset)` (each rank needs a batch), counted twice.
    """

    def __init__(self, dataset: Any, num_replicas: int, rank: int) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)
        n = len(dataset)
        self.indices = list(range(rank, n, num_replicas)) or ([rank % n] if n else [])
        self.num_samples = self.total_size = len(self.indices)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


class ResumableDataLoader(DataLoader):
    """A DataLoader over a LengthBucketBatchSampler that counts the batches its consumer received.

    `state_dict()` gives {"epoch", "batches"} as consumed (workers may have prepared more);
    `load_state_dict` makes the next epoch's iteration skip them. Lightning saves and restores
    this state itself for a train loader that has these two methods.
    """

    def __iter__(self) -> Iterator[Any]:
        sampler = self.batch_sampler
        epoch = sampler.epoch
        self._consumed = {"epoch": epoch, "batches": sampler.resume_point(epoch)}
        for batch in super().__iter__():
            self._consumed["batches"] += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        consumed = getattr(self, "_consumed", None)
        return dict(consumed) if consumed is not None else self.batch_sampler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.batch_sampler.load_state_dict(state)
        self._consumed = None


def checked_loader_state(state: Any) -> dict[str, int]:
    """{"epoch", "batches"} as integers >= 0, or a ValueError quoting `state`."""
    try:
        epoch, batches = int(state["epoch"]), int(state["batches"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"sampler state {state!r}: expected a dict with integer 'epoch' and 'batches'"
        ) from e
    if epoch < 0 or batches < 0:
        raise ValueError(f"sampler state {state!r}: 'epoch' and 'batches' must be >= 0")
    return {"epoch": epoch, "batches": batches}


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. a SLURM or container limit)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_num_workers(limit: int = MAX_AUTO_WORKERS) -> int:
    """Loader workers for num_workers="auto": one CPU left for the training process, at most
    `limit` (4 keep the loaders far ahead of a training step), 0 on a single CPU."""
    return max(0, min(limit, available_cpus() - 1))
