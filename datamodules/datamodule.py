"""MotionDataModule: HumanML3D-layout motions as the contract's batches, for Lightning.

Training draws, each epoch, every kept motion once in a seeded order:
  mode="window" (default, as MoMask / T2M-GPT train their tokenizers): a random `window_length`-frame
      crop of each motion; a motion shorter than the window comes whole and padded
      (`short_windows="pad"`) or is left out of training (`short_windows="drop"`, as MoMask does).
  mode="motion": whole motions (cropped at random to `max_length`), in length-bucketed batches.
Validation and test always use whole motions (their first `max_length` frames), in split-file order,
so that metrics cover every frame and `limit_val_batches` sees a fair sample; under several processes
each rank takes every R-th motion, and no motion is repeated to even out the ranks.

Lengths (frames T of a file): motions with T < `min_length` are left out (counted in the log; normal
for HumanML3D), as are motions with T > `drop_longer_than`; the literature keeps 40 <= T < 200 and
crops to 196 frames, hence the defaults min_length=40, drop_longer_than=199, max_length=196.

Motion names in split files must be plain file names (`datamodules.names`): a line such as
`../../x` or `/abs/x` is an error naming the split file and line, whatever `on_bad_file` says, and
every split that setup needs is checked before any motion is read or Mean/Std written.

Every random choice comes from (seed, epoch, index), never from global RNG state: the same seed gives
the same batches with any number of workers, and a run resumed mid-epoch (state_dict /
load_state_dict) sees exactly the batches that the interrupted run had not consumed.

Resident training data (`resident`, `datamodules.resident`): the train split's features sit on the
training device as one tensor and each batch is gathered there by index arithmetic, with no loader
workers and no host-to-device copy per step. The batches are the DataLoader path's, bitwise (under
a distributed trainer too: each rank draws the share Lightning's DistributedSampler gives it), so
the choice changes speed only. "auto" (the default) makes the data resident where it fits: on the
CPU when the features are in memory (mmap=false; nothing is copied), on a CUDA device when they
take at most RESIDENT_FREE_FRACTION (datamodules.resident) of its free memory. Both modes are
served; validation and test always use the loader.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping, Sized
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from datamodules.collate import MotionCollate
from datamodules.dataset import MEAN_FILE, MOTION_DIR, STD_FILE, MotionDataset
from datamodules.names import name_problem
from datamodules.npy import MotionDataError
from datamodules.reading import RawSplit, SplitReader, format_problems
from datamodules.resident import ResidentBatches, ResidentFeatures, lightning_shards_training, resident_fits
from datamodules.samplers import (
    EpochRandomSampler,
    LengthBucketBatchSampler,
    ResumableDataLoader,
    UnpaddedDistributedSampler,
    checked_loader_state,
    default_num_workers,
)
from motion_rvq.checks import check_int
from motion_rvq.features.layout import FeatureLayout, layout_for_dim

log = logging.getLogger(__name__)

MODES = ("window", "motion")
SHORT_WINDOWS = ("pad", "drop")
BAD_FILE_POLICIES = ("error", "skip")
BUCKET_BATCHES = 100  # mode="motion": sort by length within chunks of this many batches
_ROLES = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}


class MotionDataWarning(UserWarning):
    """Bad motion files were left out (on_bad_file="skip")."""


def _check_choice(key: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise MotionDataError(f"data.{key}={value!r}: expected one of {', '.join(map(repr, choices))}")


def _check_int(key: str, value: Any, minimum: int, optional: bool = False) -> None:
    check_int(f"data.{key}", value, minimum, optional=optional, error=MotionDataError)


class MotionDataModule(LightningDataModule):
    """Batches {"motion" (B, N, D) float32 normalised, "mask" (B, N) bool, "length" (B,) long, "name"}.

    N is the batch's longest motion rounded up to a multiple of `pad_multiple` (the model's
    downsampling ratio); padded frames are exactly zero after normalisation. Mean.npy / Std.npy
    come from `data_dir`, or are computed from the train split (all its valid files) and written
    there atomically when missing. `feature_dim`, when given, is checked against the files.
    `builder` ("demo" | "synthetic") makes `prepare_data` create the directory through
    `datamodules.builders.build(builder, data_dir, **builder_kwargs)`. `drop_last` (default:
    True for windows, False for whole motions, so the bucketed epoch holds every motion) drops
    the last partial training batch. `num_workers="auto"`: `default_num_workers()`, what the
    machine has. `resident` (True | False | "auto"): training batches gathered on the training
    device from its copy of the train split (ResidentBatches) instead of a DataLoader; the same
    batches either way.
    See the module docstring for modes, length filters, resident data and determinism.
    """

    def __init__(
        self,
        data_dir: str | os.PathLike,
        batch_size: int = 64,
        num_workers: int | str = 0,
        mode: str = "window",
        window_length: int = 64,
        min_length: int = 40,
        max_length: int = 196,
        drop_longer_than: int | None = 199,
        short_windows: str = "pad",
        pad_multiple: int = 4,
        seed: int = 0,
        mmap: bool = False,
        on_bad_file: str = "error",
        feature_dim: int | None = None,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "test",
        builder: str | None = None,
        builder_kwargs: Mapping[str, Any] | None = None,
        pin_memory: bool = False,
        drop_last: bool | None = None,
        fps: float = 20.0,
        resident: bool | str = "auto",
    ) -> None:
        super().__init__()
        if num_workers == "auto":
            num_workers = default_num_workers()
        elif isinstance(num_workers, str):
            raise MotionDataError(f"data.num_workers={num_workers!r}: expected an integer >= 0 or 'auto'")
        for key, minimum in (("batch_size", 1), ("num_workers", 0), ("window_length", 1), ("min_length", 1),
                             ("pad_multiple", 1), ("seed", 0)):  # fmt: skip
            _check_int(key, locals()[key], minimum)
        for key, value in (("max_length", max_length), ("drop_longer_than", drop_longer_than)):
            _check_int(key, value, 1, optional=key == "drop_longer_than")
            if value is not None and value < min_length:  # the relation named, not a bare bound
                raise MotionDataError(f"data.{key}={value}: expected at least data.min_length={min_length}")
        _check_int("feature_dim", feature_dim, 1, optional=True)
        _check_choice("mode", mode, MODES)
        _check_choice("short_windows", short_windows, SHORT_WINDOWS)
        _check_choice("on_bad_file", on_bad_file, BAD_FILE_POLICIES)
        for key, name in (("train_split", train_split), ("val_split", val_split), ("test_split", test_split)):
            if not isinstance(name, str) or name_problem(name) is not None:
                raise MotionDataError(
                    f"data.{key}={name!r}: expected a split name such as 'train' (DATA_DIR/<name>.txt)"
                )
        for key, flag in (("mmap", mmap), ("pin_memory", pin_memory)):
            if not isinstance(flag, bool):  # a string is truthy: data.mmap=no would turn it on
                raise MotionDataError(f"data.{key}={flag!r}: expected true or false")
        if builder is not None and not isinstance(builder, str):
            raise MotionDataError(
                f"data.builder={builder!r}: expected a builder name ('demo', 'synthetic') or null"
            )
        self.data_dir = Path(os.path.abspath(Path(data_dir).expanduser()))
        self.batch_size, self.num_workers, self.mode = int(batch_size), int(num_workers), mode
        self.window_length, self.min_length, self.max_length = map(
            int, (window_length, min_length, max_length)
        )
        self.drop_longer_than = None if drop_longer_than is None else int(drop_longer_than)
        self.short_windows, self.pad_multiple, self.seed = short_windows, int(pad_multiple), int(seed)
        self.mmap, self.on_bad_file, self.pin_memory = bool(mmap), on_bad_file, bool(pin_memory)
        # windows: whole batches only, as the published tokenizers train; whole motions: every one
        self.drop_last = (mode == "window") if drop_last is None else bool(drop_last)
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
            raise MotionDataError(f"data.fps={fps!r}: expected the motion's frame rate, a number > 0")
        self.fps = float(fps)
        if not (isinstance(resident, bool) or resident == "auto"):
            raise MotionDataError(
                f"data.resident={resident!r}: expected true, false or 'auto' (resident where the train "
                f"split fits the training device)"
            )
        self.resident = resident
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.builder, self.builder_kwargs = builder, dict(builder_kwargs or {})
        dim = None if feature_dim is None else int(feature_dim)
        self._reader = SplitReader(
            self.data_dir, self.splits, dim=dim, mmap=self.mmap, on_bad_file=on_bad_file
        )
        self._datasets: dict[str, MotionDataset] = {}
        self._train_loader: ResumableDataLoader | ResidentBatches | None = None
        self._resume_state: dict[str, int] | None = None
        self._resident: ResidentFeatures | None = None  # the train features on the device, once made

    # ------------------------------------------------------------------ public properties

    @property
    def feature_dim(self) -> int:
        """D, the features per frame (the given `feature_dim`, else known after setup)."""
        if self._reader.dim is None:
            raise RuntimeError("feature_dim is known after setup() reads the data (or pass feature_dim=)")
        return self._reader.dim

    @property
    def skeleton(self) -> str:
        """The skeleton of the features: "smpl22" (263 dims) or "kit21" (251)."""
        return {22: "smpl22", 21: "kit21"}.get(self.layout.num_joints, f"{self.layout.num_joints} joints")

    @property
    def layout(self) -> FeatureLayout:
        """The named feature slices of D (263: SMPL-22, 251: KIT-21)."""
        return layout_for_dim(self.feature_dim)

    @property
    def mean(self) -> torch.Tensor:
        """(D,) float32 Mean used to normalise (a copy): x = normalised * std + mean."""
        return torch.from_numpy(self._reader.stats()[0].copy())

    @property
    def std(self) -> torch.Tensor:
        """(D,) float32 Std used to normalise (a copy)."""
        return torch.from_numpy(self._reader.stats()[1].copy())

    def use_statistics(self, mean: Any, std: Any, source: str) -> None:
        """Normalise with these (D,) statistics (`source` says whose, in errors): the data's
        Mean.npy/Std.npy are then neither read nor computed, nor its train split read for them
        (eval and tokenize, which use a checkpoint's). Before setup."""
        mean = np.asarray(torch.as_tensor(mean).cpu(), dtype=np.float32)
        std = np.asarray(torch.as_tensor(std).cpu(), dtype=np.float32)
        self._reader.dim, self._reader.dim_source = int(mean.shape[0]), source  # files of another: errors
        self._reader.mean, self._reader.std = mean, std

    def dataset(self, role: str) -> MotionDataset:
        """The dataset of "train", "val" or "test", set up on first use."""
        if role not in self.splits:
            raise ValueError(f"role {role!r}: expected 'train', 'val' or 'test'")
        if role not in self._datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test"}[role])
        return self._datasets[role]

    def kept_names(self, role: str) -> list[str]:
        """The names `role`'s split keeps (its length filters, bad files); what this call set up
        for them is let go again (HumanML3D's normalised train split: 4 GB)."""
        before = set(self._datasets)
        names = list(self.dataset(role).names)
        for new in set(self._datasets) - before:
            del self._datasets[new]
        return names

    # ------------------------------------------------------------------ Lightning hooks

    def prepare_data(self) -> None:
        """Build the directory with `builder` (once per node under Lightning); nothing without one."""
        if self.builder is not None:
            from datamodules.builders import build  # here: only a builder's data needs the builders

            build(self.builder, self.data_dir, **self.builder_kwargs)

    def setup(self, stage: str | None = None) -> None:
        """Read, check and normalise the splits that `stage` needs (fit: train + val); once each."""
        if stage is not None and stage not in _ROLES:
            raise ValueError(f"stage {stage!r}: expected one of {', '.join(_ROLES)} or None")
        roles = [r for r in (_ROLES[stage] if stage else ("train", "val", "test")) if r not in self._datasets]
        if not roles:
            return
        self._check_data_dir()
        reader = self._reader
        stats_missing = reader.mean is None and not all(
            (self.data_dir / f).is_file() for f in (MEAN_FILE, STD_FILE)
        )
        for role in dict.fromkeys([*roles, "train"] if stats_missing else roles):
            reader.scan(role)  # every split's names checked before any file is read or written
        reader.check_given_dim()
        skipped: list[tuple[Path, str]] = []
        raw = reader.load_stats(skipped) if reader.mean is None else {}
        for role in roles:
            split = raw.pop(role, None) or reader.read(role, skipped)
            self._datasets[role] = self._make_dataset(role, split)
        if skipped:
            warnings.warn(
                f"on_bad_file='skip': left out {len(skipped)} bad motion file(s) of {self.data_dir}:\n"
                f"{format_problems(skipped, self.data_dir, limit=len(skipped))}",
                MotionDataWarning,
                stacklevel=2,
            )

    def train_dataloader(self) -> ResumableDataLoader | ResidentBatches:
        """The train batches: ResidentBatches when `resident` says so (see `resident_device`),
        else a ResumableDataLoader; the same batches either way."""
        dataset = self.dataset("train")
        device = self.resident_device()
        loader: ResumableDataLoader | ResidentBatches
        if device is None:
            sampler = self._train_batch_sampler(dataset, EpochRandomSampler(len(dataset), seed=self.seed))
            loader = ResumableDataLoader(dataset, batch_sampler=sampler, **self._loader_kwargs())
        else:
            sampler = self._train_batch_sampler(dataset, self._resident_order(dataset))
            loader = ResidentBatches(dataset, sampler, self._resident_features(device), self.pad_multiple)
        if self._resume_state is not None:
            loader.load_state_dict(self._resume_state)
            self._resume_state = None
        self._train_loader = loader
        return loader

    def resident_device(self) -> torch.device | None:
        """Where the train batches are gathered from resident features, or None for the DataLoader.

        The training device is the trainer's root device (the CPU without a trainer). resident=True:
        there; False: None; "auto": there if the features fit (see the module docstring). Under
        Trainer(overfit_batches=...) always None: Lightning rewrites the loader's sampler then,
        which it cannot do to resident batches.
        """
        trainer = self.trainer
        device = torch.device("cpu") if trainer is None else trainer.strategy.root_device
        if self.resident is False:
            return None
        if trainer is not None and trainer.overfit_batches:
            log.info(
                "data.resident=%s: the DataLoader path, as Trainer(overfit_batches) needs", self.resident
            )
            return None
        if self.resident is True or (self._resident is not None and self._resident.device == device):
            return device  # asked for, or already there (its memory no longer counts as free)
        needed = ResidentFeatures.bytes_needed(self.dataset("train"), self.feature_dim)
        return device if resident_fits(needed, device, self.mmap) else None

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()

    def state_dict(self) -> dict[str, Any]:
        """{"train_loader": {"epoch", "batches"}}: where the train loader's consumer stands."""
        if self._train_loader is not None:
            return {"train_loader": self._train_loader.state_dict()}
        return {"train_loader": dict(self._resume_state)} if self._resume_state is not None else {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Resume the train loader after the batches `state_dict` says were consumed."""
        loader_state = state_dict.get("train_loader")
        if loader_state is None:
            return
        self._resume_state = checked_loader_state(loader_state)
        if self._train_loader is not None:
            self._train_loader.load_state_dict(self._resume_state)

    # ------------------------------------------------------------------ the directory and the datasets

    def _check_data_dir(self) -> None:
        if self.builder is not None and self.trainer is None and not self.data_dir.is_dir():
            self.prepare_data()  # standalone use: Lightning would have called it
        if not self.data_dir.is_dir():
            hint = f" (data.builder={self.builder!r} creates it in prepare_data())" if self.builder else ""
            raise MotionDataError(
                f"data_dir {self.data_dir} does not exist{hint}: expected a HumanML3D-layout directory with "
                f"{MOTION_DIR}/<name>.npy and train.txt, val.txt, test.txt; set data.data_dir"
            )
        if not (self.data_dir / MOTION_DIR).is_dir():
            raise MotionDataError(
                f"{self.data_dir / MOTION_DIR} not found: expected the motion files as {MOTION_DIR}/<name>.npy"
            )

    def _train_batch_sampler(self, dataset: MotionDataset, order: Sampler[int]) -> LengthBucketBatchSampler:
        """The epoch's batches, cut from the permutation `order` draws."""
        return LengthBucketBatchSampler(
            order,
            self.batch_size,
            drop_last=self.drop_last and len(dataset) >= self.batch_size,  # never an empty epoch
            lengths=dataset.item_lengths,
            bucket_size=BUCKET_BATCHES * self.batch_size if self.mode == "motion" else None,
            shuffle=True,
            seed=self.seed,
        )

    def _resident_order(self, dataset: Sized) -> Sampler[int]:
        """The permutation of the resident batches: the one the DataLoader path ends up with, i.e.
        under a sharding trainer the DistributedSampler that Lightning swaps in for the loader's
        EpochRandomSampler (this rank's share, shuffled with the seed Lightning gives it)."""
        trainer = self.trainer
        if trainer is not None and lightning_shards_training(trainer):
            seed = int(os.getenv("PL_GLOBAL_SEED", 0))  # what Lightning seeds its DistributedSampler with
            return DistributedSampler(dataset, shuffle=True, seed=seed, **trainer.distributed_sampler_kwargs)
        return EpochRandomSampler(len(dataset), seed=self.seed)

    def _resident_features(self, device: torch.device) -> ResidentFeatures:
        if self._resident is None or self._resident.device != device:
            self._resident = ResidentFeatures.of(self.dataset("train"), device, self.feature_dim)
        return self._resident

    def _make_dataset(self, role: str, raw: RawSplit) -> MotionDataset:
        """Normalise a split and apply the length filters."""
        raw.features.normalise_(*self._reader.stats())
        lengths = np.asarray([f.length for f in raw.files], dtype=np.int64)
        filters = {f"shorter than min_length={self.min_length}": lengths < self.min_length}
        if self.drop_longer_than is not None:
            filters[f"longer than drop_longer_than={self.drop_longer_than}"] = lengths > self.drop_longer_than
        windows = role == "train" and self.mode == "window"
        if windows and self.short_windows == "drop":
            filters[f"shorter than window_length={self.window_length} (short_windows=drop)"] = (
                lengths < self.window_length
            )
        keep = ~np.logical_or.reduce(list(filters.values()))
        counts = ", ".join(f"{int(dropped.sum())} {why}" for why, dropped in filters.items())
        if not keep.any():
            raise MotionDataError(
                f"the {raw.split} split ({self.data_dir / (raw.split + '.txt')}) has no motions left: {raw.listed} "
                f"listed, {raw.bad} bad files left out, {counts}. Lower the data.min_length / raise "
                f"data.drop_longer_than settings, or check the data"
            )
        rows = np.flatnonzero(keep)
        log.info(
            "%s split: %d of %d listed motions kept (%d bad, %s)",
            raw.split,
            len(rows),
            raw.listed,
            raw.bad,
            counts,
        )
        return MotionDataset(
            raw.features,
            [raw.files[r].name for r in rows],
            lengths[rows],
            rows,
            crop_length=self.window_length if windows else self.max_length,
            random_crop=role == "train",
            seed=self.seed,
        )

    def _eval_loader(self, role: str) -> DataLoader:
        """Whole motions in split order; under a multi-process trainer, this rank's share of them,
        every motion on exactly one rank (so that metric sums over the ranks count each once)."""
        dataset = self.dataset(role)
        trainer = self.trainer
        sampler = None
        if trainer is not None and trainer.world_size > 1:
            sampler = UnpaddedDistributedSampler(dataset, trainer.world_size, trainer.global_rank)
        return DataLoader(
            dataset, batch_size=self.batch_size, shuffle=False, sampler=sampler, **self._loader_kwargs()
        )

    def _loader_kwargs(self) -> dict[str, Any]:
        return {
            "collate_fn": MotionCollate(self.pad_multiple),
            "num_workers": self.num_workers,
            "persistent_workers": self.num_workers > 0,
            "pin_memory": self.pin_memory,
            "generator": torch.Generator().manual_seed(self.seed),  # keeps the DataLoader off the global RNG
        }
