"""MotionDataModule, its dataset, collate and samplers, on tiny HumanML3D-layout directories."""

from __future__ import annotations

import logging
import mmap
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from lightning.pytorch import Callback, LightningModule, Trainer
from omegaconf import OmegaConf

from datamodules import (
    EpochRandomSampler,
    LengthBucketBatchSampler,
    MotionCollate,
    MotionDataError,
    MotionDataModule,
    MotionDataWarning,
)
from datamodules.stats import compute_mean_std
from motion_rvq.features.layout import layout_for_dim

D = 23  # the smallest HumanML3D-style layout (2 joints): fast, and Std.npy groups still apply
REPO = Path(__file__).resolve().parents[1]
LENGTHS = {
    "train": [40, 41, 55, 63, 64, 70, 90, 120, 150, 196, 199, 45, 77, 101, 130, 180],
    "val": [40, 88, 199, 61, 205],
    "test": [52, 140, 73],
}


def write_motion_dir(root: Path, lengths: dict[str, list[int]] = LENGTHS, dim: int = D, seed: int = 0,
                     offsets: dict[str, float] | None = None) -> dict[str, list[str]]:  # fmt: skip
    """A HumanML3D-layout directory: smooth random-walk features, names <split>_<i>. Returns the names."""
    rng = np.random.default_rng(seed)
    (root / "new_joint_vecs").mkdir(parents=True, exist_ok=True)
    names = {}
    for split, split_lengths in lengths.items():
        names[split] = [f"{split}_{i:03d}" for i in range(len(split_lengths))]
        for name, frames in zip(names[split], split_lengths, strict=True):
            x = np.cumsum(rng.normal(0, 0.1, (frames, dim)), 0) + (offsets or {}).get(split, 0.0)
            np.save(root / "new_joint_vecs" / f"{name}.npy", x.astype(np.float32))
        (root / f"{split}.txt").write_text("\n".join(names[split]) + "\n")
    return names


def raw(root: Path, name: str) -> np.ndarray:
    return np.load(root / "new_joint_vecs" / f"{name}.npy")


def normalised(root: Path, name: str) -> np.ndarray:
    return (raw(root, name) - np.load(root / "Mean.npy")) / np.load(root / "Std.npy")


def make_dm(root: Path, **kwargs) -> MotionDataModule:
    """The DataLoader path unless told otherwise (tests/test_resident.py holds resident batches to it)."""
    kwargs.setdefault("batch_size", 4)
    kwargs.setdefault("resident", False)
    return MotionDataModule(data_dir=root, **kwargs)


def epoch_batches(dm: MotionDataModule, epochs: int = 2) -> list[dict]:
    """Every train batch of `epochs` epochs, advancing the epoch as Lightning does."""
    loader = dm.train_dataloader()
    out = []
    for epoch in range(epochs):
        loader.batch_sampler.set_epoch(epoch)
        out.extend(loader)
    return out


def assert_same_batches(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x["name"] == y["name"]
        assert torch.equal(x["length"], y["length"]) and torch.equal(x["mask"], y["mask"])
        assert torch.equal(x["motion"], y["motion"])


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    write_motion_dir(tmp_path)
    return tmp_path


# ---------------------------------------------------------------------- batches


@pytest.mark.parametrize("mode", ["window", "motion"])
def test_mask_marks_exactly_length_real_frames(data_dir, mode):
    dm = make_dm(data_dir, mode=mode)
    for batch in [*epoch_batches(dm, 1), *dm.val_dataloader()]:
        assert batch["mask"].dtype == torch.bool and batch["length"].dtype == torch.long
        assert torch.equal(batch["mask"].sum(1), batch["length"])
        assert batch["mask"][
            torch.arange(len(batch["length"])), batch["length"] - 1
        ].all()  # real frames first


@pytest.mark.parametrize("mode", ["window", "motion"])
def test_padded_frames_are_exactly_zero_after_normalisation(data_dir, mode):
    dm = make_dm(data_dir, mode=mode, pad_multiple=8)
    batches = [*epoch_batches(dm, 1), *dm.val_dataloader()]
    assert any((~b["mask"]).any() for b in batches), "the data should give some padding"
    for batch in batches:
        assert batch["motion"].dtype == torch.float32 and batch["motion"].shape[2] == D
        assert (batch["motion"][~batch["mask"]] == 0).all()


@pytest.mark.parametrize("pad_multiple", [1, 4, 5])
def test_batch_frame_count_is_the_longest_rounded_up_to_pad_multiple(data_dir, pad_multiple):
    dm = make_dm(data_dir, mode="motion", pad_multiple=pad_multiple)
    for batch in [*epoch_batches(dm, 1), *dm.val_dataloader()]:
        frames, longest = batch["motion"].shape[1], int(batch["length"].max())
        assert frames % pad_multiple == 0 and longest <= frames < longest + pad_multiple


def test_window_items_are_normalised_crops_of_their_files(data_dir):
    dm = make_dm(data_dir, window_length=32)
    for batch in epoch_batches(dm, 1):
        for motion, length, name in zip(batch["motion"], batch["length"], batch["name"], strict=True):
            full, n = normalised(data_dir, name), int(length)
            assert n == min(32, len(full))
            starts = [
                s
                for s in range(len(full) - n + 1)
                if np.allclose(motion[:n].numpy(), full[s : s + n], atol=1e-5)
            ]
            assert starts, f"{name}: the item is no crop of its normalised file"


def test_val_and_test_give_whole_motions_in_split_order(data_dir):
    dm = make_dm(data_dir, max_length=196)
    dm.setup("fit")
    dm.setup("test")
    for split, loader in (("val", dm.val_dataloader()), ("test", dm.test_dataloader())):
        names = [n for b in loader for n in b["name"]]
        assert names == [f"{split}_{i:03d}" for i, t in enumerate(LENGTHS[split]) if 40 <= t <= 199]
        for batch in loader:
            for motion, length, name in zip(batch["motion"], batch["length"], batch["name"], strict=True):
                full = normalised(data_dir, name)
                assert int(length) == min(len(full), 196)  # whole motions, cropped to max_length
                np.testing.assert_allclose(motion[: int(length)].numpy(), full[: int(length)], atol=1e-5)


def test_motion_mode_crops_longer_motions_to_max_length(data_dir):
    dm = make_dm(data_dir, mode="motion", max_length=100)
    lengths = [int(t) for b in epoch_batches(dm, 1) for t in b["length"]]
    assert max(lengths) == 100 and sorted(lengths) == sorted(
        min(t, 100) for t in LENGTHS["train"] if 40 <= t <= 199
    )


@pytest.mark.parametrize("short_windows", ["pad", "drop"])
def test_window_mode_pads_or_drops_motions_shorter_than_the_window(data_dir, short_windows):
    dm = make_dm(data_dir, window_length=64, short_windows=short_windows)
    items = {n: int(t) for b in epoch_batches(dm, 1) for n, t in zip(b["name"], b["length"], strict=True)}
    short = {f"train_{i:03d}" for i, t in enumerate(LENGTHS["train"]) if 40 <= t < 64}
    if short_windows == "pad":
        assert short <= set(items) and all(items[n] < 64 for n in short)
    else:
        assert not short & set(items) and set(items.values()) == {64}
    assert len(dm.dataset("val")) == 4, "val keeps whole short motions either way"


def test_one_collate_pads_any_items():
    items = [{"motion": torch.ones(t, 3), "length": t, "name": str(t)} for t in (5, 2, 7)]
    batch = MotionCollate(pad_multiple=4)(items)
    assert batch["motion"].shape == (3, 8, 3) and batch["name"] == ["5", "2", "7"]
    assert batch["motion"].sum().item() == 3 * 14


# ---------------------------------------------------------------------- sampling


def bucket_sampler(n: int = 200, batch_size: int = 8, seed: int = 1, bucket_size: int | None = 64):
    lengths = np.random.default_rng(5).integers(40, 197, n)
    sampler = LengthBucketBatchSampler(
        EpochRandomSampler(n, seed=seed), batch_size, lengths=lengths, bucket_size=bucket_size, seed=seed
    )
    return sampler, lengths


def epoch_indices(sampler, epoch: int) -> list[list[int]]:
    sampler.set_epoch(epoch)
    return [[i for i, e in batch if e == epoch] for batch in sampler]


def test_bucketing_sampler_yields_every_motion_exactly_once_per_epoch():
    sampler, _ = bucket_sampler(n=203)
    for epoch in range(3):
        batches = epoch_indices(sampler, epoch)
        assert len(batches) == len(sampler) == 26
        assert sorted(i for b in batches for i in b) == list(range(203))


def test_bucketing_sampler_order_changes_across_epochs_and_repeats_for_a_seed():
    sampler, _ = bucket_sampler()
    first, second = epoch_indices(sampler, 0), epoch_indices(sampler, 1)
    assert first != second
    assert epoch_indices(sampler, 0) == first == epoch_indices(bucket_sampler()[0], 0)
    assert epoch_indices(bucket_sampler(seed=2)[0], 0) != first


def padding_efficiency(sampler, lengths, pad_multiple: int = 4) -> float:
    batches = epoch_indices(sampler, 0)
    real = sum(int(lengths[b].sum()) for b in batches)
    padded = sum(len(b) * -(-int(lengths[b].max()) // pad_multiple) * pad_multiple for b in batches)
    return real / padded


def test_bucketing_keeps_padding_small():
    bucketed = padding_efficiency(*bucket_sampler(n=2048, batch_size=32, bucket_size=32 * 100))
    plain = padding_efficiency(*bucket_sampler(n=2048, batch_size=32, bucket_size=None))
    assert bucketed >= 0.95 > 0.8 > plain


@pytest.mark.parametrize("mode", ["window", "motion"])
def test_same_seed_gives_the_same_batches_with_0_and_2_workers(data_dir, mode):
    single = epoch_batches(make_dm(data_dir, mode=mode, window_length=32, seed=7))
    workers = epoch_batches(make_dm(data_dir, mode=mode, window_length=32, seed=7, num_workers=2))
    assert_same_batches(single, workers)


def test_random_windows_change_with_epoch_and_seed(data_dir):
    def windows(seed: int, epoch: int) -> dict[str, torch.Tensor]:
        dataset = make_dm(data_dir, window_length=32, seed=seed).dataset("train")
        return {dataset.names[i]: dataset[(i, epoch)]["motion"] for i in range(len(dataset))}

    a, b, c = windows(0, 0), windows(0, 1), windows(1, 0)
    assert all(torch.equal(x, y) for x, y in zip(a.values(), windows(0, 0).values(), strict=True))
    assert not all(torch.equal(a[n], b[n]) for n in a) and not all(torch.equal(a[n], c[n]) for n in a)


def test_mmap_gives_identical_batches_to_in_memory(data_dir):
    kwargs = {"mode": "motion", "seed": 3, "max_length": 150}
    memory, mapped = make_dm(data_dir, **kwargs), make_dm(data_dir, mmap=True, **kwargs)
    assert_same_batches(epoch_batches(memory), epoch_batches(mapped))
    assert_same_batches(list(memory.val_dataloader()), list(mapped.val_dataloader()))
    assert torch.equal(memory.mean, mapped.mean) and torch.equal(memory.std, mapped.std)


def test_the_protocols_raw_motions_are_mapped_where_the_datamodule_maps_its_own(data_dir):
    """The final train-split figure and eval read a split raw; with mmap=True they map the files
    (they read the whole split into memory: HumanML3D's train split, 3.4 GB, under a memory limit)."""
    from motion_rvq.protocol import read_eval_split

    memory, mapped = (read_eval_split(make_dm(data_dir, mmap=m), "train").motions for m in (False, True))

    def is_mapped(array) -> bool:  # a view (of a view ...) of a memory map of the file
        while array is not None:
            if isinstance(array, (np.memmap, mmap.mmap)):
                return True
            array = getattr(array, "base", None)
        return False

    assert all(map(is_mapped, mapped)) and not any(map(is_mapped, memory))
    for a, b in zip(memory, mapped, strict=True):
        np.testing.assert_array_equal(a, b)


def test_reading_a_split_raw_keeps_no_normalised_copy_it_made_and_leaves_one_in_use(data_dir):
    """The final train-split figure read the raw train split while its datamodule held a normalised
    copy of train and val: the run's peak memory rose by the split's size at the very end."""
    import gc
    import weakref

    from motion_rvq.protocol import read_eval_split

    dm = make_dm(data_dir)
    motions = read_eval_split(dm, "train")
    assert motions.names == list(make_dm(data_dir).dataset("train").names) and motions.names
    assert not dm._datasets, "the names' datasets let go"
    in_use = dm.dataset("val")
    gone = weakref.ref(dm.dataset("train"))
    assert read_eval_split(dm, "val").names == list(in_use.names)
    gc.collect()
    assert dm.dataset("val") is in_use and gone() is not None, "what the caller set up is kept"


# ---------------------------------------------------------------------- resuming


def test_sampler_state_dict_resumes_mid_epoch_with_exactly_the_remaining_batches():
    sampler, _ = bucket_sampler()
    full = epoch_indices(sampler, 2)
    sampler.set_epoch(2)
    it = iter(sampler)
    taken = [next(it) for _ in range(3)]
    state = sampler.state_dict()
    assert state == {"epoch": 2, "batches": 3} and [[i for i, _ in b] for b in taken] == full[:3]

    resumed, _ = bucket_sampler()
    resumed.load_state_dict(state)
    assert [[i for i, _ in b] for b in resumed] == full[3:]
    assert epoch_indices(resumed, 3) == epoch_indices(bucket_sampler()[0], 3), "the next epoch is whole again"


def test_loader_state_counts_consumed_batches_not_those_prefetched_by_workers(data_dir):
    names = [b["name"] for b in epoch_batches(make_dm(data_dir, seed=4), 1)]
    dm = make_dm(data_dir, seed=4, num_workers=2)
    loader = dm.train_dataloader()
    it = iter(loader)
    assert [next(it)["name"] for _ in range(2)] == names[:2]
    assert dm.state_dict() == {"train_loader": {"epoch": 0, "batches": 2}}
    assert loader.batch_sampler.state_dict()["batches"] > 2, "workers prefetch ahead of the consumer"

    resumed = make_dm(data_dir, seed=4, num_workers=2)
    resumed.load_state_dict(dm.state_dict())
    assert [b["name"] for b in resumed.train_dataloader()] == names[2:]


class _NameRecorder(LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[list[str]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append(list(batch["name"]))
        return (self.weight * batch["motion"].mean()).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


class SaveAtStep(Callback):
    """Saves where ModelCheckpoint(every_n_train_steps=...) does: after a train batch."""

    def __init__(self, step: int, path: Path) -> None:
        self.step, self.path = step, path

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            trainer.save_checkpoint(self.path)


def _fit(data_dir: Path, steps: int, callbacks=(), ckpt_path=None) -> list[list[str]]:
    module = _NameRecorder()
    trainer = Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0, callbacks=list(callbacks))  # fmt: skip
    trainer.fit(module, datamodule=make_dm(data_dir, seed=5), ckpt_path=ckpt_path)
    return module.seen


@pytest.mark.parametrize("stop", [3, 4])  # mid-epoch, and on the last batch of epoch 0 (4 batches/epoch)
def test_lightning_fit_resumed_from_a_checkpoint_sees_exactly_the_remaining_batches(data_dir, tmp_path, stop):
    ckpt = tmp_path / "mid.ckpt"
    whole = _fit(data_dir, 7, callbacks=[SaveAtStep(stop, ckpt)])
    first_epoch = sorted(n for batch in whole[:4] for n in batch)
    assert len(whole) == 7 and first_epoch == [f"train_{i:03d}" for i in range(16)]
    assert _fit(data_dir, 7, ckpt_path=ckpt) == whole[stop:]


# ---------------------------------------------------------------------- Mean / Std


def test_mean_std_are_written_when_missing_from_the_train_split_only(tmp_path):
    names = write_motion_dir(tmp_path, offsets={"val": 100.0, "test": -100.0})
    dm = make_dm(tmp_path)
    dm.setup("test")  # even a test-only setup takes the statistics from train
    mean, std = np.load(tmp_path / "Mean.npy"), np.load(tmp_path / "Std.npy")
    expected = compute_mean_std([raw(tmp_path, n) for n in names["train"]])  # every valid train file, whole
    assert mean.dtype == std.dtype == np.float32 and mean.shape == std.shape == (D,)
    np.testing.assert_array_equal(mean, expected[0])
    np.testing.assert_array_equal(std, expected[1])
    np.testing.assert_array_equal(dm.mean.numpy(), mean)
    assert not list(tmp_path.glob(".*.tmp")), "no temporary files left"


def test_written_std_is_averaged_within_each_feature_group(data_dir):
    make_dm(data_dir).setup("fit")
    std = np.load(data_dir / "Std.npy")
    frames = np.concatenate([raw(data_dir, f"train_{i:03d}") for i in range(len(LENGTHS["train"]))]).astype(
        np.float64
    )
    for name, group in layout_for_dim(D).groups().items():
        assert np.ptp(std[group]) == 0, f"{name} dims should share one std"
        np.testing.assert_allclose(std[group][0], frames[:, group].std(0).mean(), rtol=1e-5)


def test_a_feature_group_constant_over_the_train_split_gets_std_1_with_a_warning(data_dir, caplog):
    """Foot contacts that never change (a small data set of one's own): their std is 0, and
    1e-8 in its place made any other value huge (a validation loss of 1e10)."""
    contacts = layout_for_dim(D).contacts
    for path in (data_dir / "new_joint_vecs").glob("*.npy"):
        x = np.load(path)
        x[:, contacts] = 0.0 if path.stem.startswith("train") else 1.0
        np.save(path, x)
    with caplog.at_level(logging.WARNING, logger="datamodules.stats"):
        make_dm(data_dir).setup("fit")
    std = np.load(data_dir / "Std.npy")
    assert (std[contacts] == 1.0).all() and (std != 1.0).sum() == D - (contacts.stop - contacts.start)
    assert f"contacts (dims {contacts.start}-{contacts.stop - 1}) features never change" in caplog.text


def test_existing_mean_std_are_used_and_never_rewritten(data_dir):
    mean, std = np.full(D, 0.5, np.float32), np.full(D, 2.0, np.float32)
    np.save(data_dir / "Mean.npy", mean)
    np.save(data_dir / "Std.npy", std)
    dm = make_dm(data_dir)
    batch = next(iter(dm.val_dataloader()))
    np.testing.assert_array_equal(np.load(data_dir / "Mean.npy"), mean)
    np.testing.assert_allclose(
        batch["motion"][0, :40].numpy(), (raw(data_dir, "val_000") - 0.5) / 2.0, atol=1e-6
    )


def test_half_a_statistics_pair_is_completed_without_touching_the_other_file(data_dir):
    mean = np.full(D, 0.25, np.float32)
    np.save(data_dir / "Mean.npy", mean)
    dm = make_dm(data_dir)
    dm.setup("fit")
    np.testing.assert_array_equal(np.load(data_dir / "Mean.npy"), mean)
    train = [raw(data_dir, f"train_{i:03d}") for i in range(len(LENGTHS["train"]))]
    np.testing.assert_array_equal(np.load(data_dir / "Std.npy"), compute_mean_std(train)[1])
    np.testing.assert_array_equal(dm.mean.numpy(), mean)


def test_mean_std_write_interrupted_leaves_no_partial_file(data_dir, monkeypatch):
    real_save = np.save

    def crash_midway(f, *args, **kwargs):
        f.write(b"\x93NUMPY\x01\x00partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "save", crash_midway)
    with pytest.raises(MotionDataError, match=r"cannot write .*Mean\.npy"):
        make_dm(data_dir).setup("fit")
    assert not (data_dir / "Mean.npy").exists() and not list(data_dir.glob(".*"))
    monkeypatch.setattr(np, "save", real_save)
    make_dm(data_dir).setup("fit")
    assert np.load(data_dir / "Mean.npy").shape == (D,)


# ---------------------------------------------------------------------- bad input


def _save_bad(root: Path, kind: str) -> None:
    path = root / "new_joint_vecs" / "bad_file.npy"
    if kind == "garbage":
        path.write_bytes(b"\x93NUMPY garbage")
    elif kind == "truncated":
        np.save(path, np.zeros((80, D), np.float32))
        path.write_bytes(path.read_bytes()[:500])
    elif kind == "pickle":
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif kind in ("nan", "inf"):
        x = np.zeros((80, D), np.float32)
        x[5, 7] = np.nan if kind == "nan" else np.inf
        np.save(path, x)
    else:
        np.save(path, {"wrong_dim": np.zeros((80, 11), np.float32), "zero_frames": np.zeros((0, D), np.float32),
                       "one_d": np.zeros(80, np.float32), "int": np.zeros((80, D), np.int32)}[kind])  # fmt: skip


BAD_FILES = {  # kind -> what the error must say besides the file's name
    "missing": "does not exist",
    "garbage": "not a valid .npy",
    "truncated": "not a valid .npy",
    "pickle": "needs pickle",
    "nan": "NaN or Inf",
    "inf": "NaN or Inf",
    "wrong_dim": f"has feature dim 11, expected {D}",
    "zero_frames": "has 0 frames",
    "one_d": "expected (T, D)",
    "int": "expected a float array",
}


@pytest.mark.parametrize("kind", list(BAD_FILES))
def test_a_bad_motion_file_is_an_error_naming_it(data_dir, kind):
    with (data_dir / "train.txt").open("a") as f:
        f.write("bad_file\n")
    if kind != "missing":
        _save_bad(data_dir, kind)
    with pytest.raises(MotionDataError, match=r"bad_file\.npy") as err:
        make_dm(data_dir, feature_dim=D if kind == "wrong_dim" else None).setup("fit")
    assert BAD_FILES[kind] in str(err.value) and "on_bad_file=skip" in str(err.value)


def test_skip_leaves_bad_files_out_with_one_warning_listing_each_and_its_reason(data_dir):
    kinds = {"train": ["nan", "pickle"], "val": ["missing"]}
    for split, split_kinds in kinds.items():
        with (data_dir / f"{split}.txt").open("a") as f:
            for kind in split_kinds:
                f.write(f"bad_{kind}\n")
                if kind != "missing":
                    _save_bad(data_dir, kind)
                    (data_dir / "new_joint_vecs" / "bad_file.npy").rename(
                        data_dir / "new_joint_vecs" / f"bad_{kind}.npy"
                    )
    dm = make_dm(data_dir, on_bad_file="skip")
    with pytest.warns(MotionDataWarning) as caught:
        dm.setup("fit")
    assert len(caught) == 1
    message = str(caught[0].message)
    assert "left out 3 bad motion file(s)" in message
    for kind, reason in (("nan", "NaN or Inf"), ("pickle", "needs pickle"), ("missing", "does not exist")):
        assert any(f"bad_{kind}.npy" in line and reason in line for line in message.splitlines()), kind
    assert not any(n.startswith("bad_") for n in dm.dataset("train").names + dm.dataset("val").names)


def test_short_motions_are_filtered_and_counted_in_the_log(data_dir, caplog):
    caplog.set_level(logging.INFO, logger="datamodules.datamodule")
    dm = make_dm(data_dir, min_length=60)
    dm.setup("fit")
    assert "train split: 12 of 16 listed motions kept (0 bad, 4 shorter than min_length=60" in caplog.text
    assert (
        "val split: 3 of 5 listed motions kept (0 bad, 1 shorter than min_length=60, 1 longer than drop_longer_than=199"
        in caplog.text
    )
    assert min(dm.dataset("train").lengths) >= 60


def test_missing_data_dir_is_an_error_naming_it(tmp_path):
    with pytest.raises(MotionDataError, match=r"nope.*does not exist.*data\.data_dir"):
        make_dm(tmp_path / "nope").setup("fit")


def test_missing_split_file_is_an_error_naming_it(data_dir):
    (data_dir / "val.txt").unlink()
    with pytest.raises(MotionDataError, match=r"split file .*val.txt not found"):
        make_dm(data_dir).setup("fit")


def test_a_split_file_with_a_byte_order_mark_reads_and_one_not_utf8_is_an_error_naming_it(data_dir):
    """Windows editors' "UTF-8 with BOM": the mark is not part of the first name (it read as a
    missing motion whose name looked right)."""
    train = data_dir / "train.txt"
    names = train.read_text().split()
    train.write_bytes(b"\xef\xbb\xbf" + train.read_bytes().replace(b"\n", b"\r\n"))
    dm = make_dm(data_dir)
    dm.setup("fit")
    assert dm.dataset("train").names == names
    train.write_bytes(b"\xff\xfe" + "\n".join(names).encode("utf-16-le"))
    with pytest.raises(MotionDataError, match=r"split file .*train.txt is not UTF-8 text"):
        make_dm(data_dir).setup("fit")


def test_kit_features_under_the_humanml3d_dim_are_told_to_use_data_kit(tmp_path):
    write_motion_dir(tmp_path, dim=251)
    with pytest.raises(MotionDataError, match=r"have 251 features .*; use data=kit or point data.data_dir"):
        make_dm(tmp_path, feature_dim=263).setup("fit")


def test_files_of_another_feature_dim_than_feature_dim_are_an_error_naming_both(data_dir):
    with pytest.raises(
        MotionDataError,
        match=rf"^data.feature_dim=263: the motions of .* have {D} features \(e.g. .*train_000.npy\); set data.feature_dim={D}",
    ):
        make_dm(data_dir, feature_dim=263).setup("fit")


@pytest.mark.parametrize(
    ("mean_dim", "std_dim", "feature_dim", "message"),
    [(11, 11, None, rf"motions of the train split have {D} features .*train_000.npy.*11 are expected \(from Mean.npy/Std.npy\)"),
     (11, D, D, rf"Mean.npy has shape \(11,\), expected \({D},\)"),
     (D, 11, None, rf"Std.npy has shape \(11,\), expected \({D},\)")],
)  # fmt: skip
def test_statistics_of_another_feature_dim_are_an_error_naming_the_file(
    data_dir, mean_dim, std_dim, feature_dim, message
):
    np.save(data_dir / "Mean.npy", np.zeros(mean_dim, np.float32))
    np.save(data_dir / "Std.npy", np.ones(std_dim, np.float32))
    with pytest.raises(MotionDataError, match=message):
        make_dm(data_dir, feature_dim=feature_dim).setup("fit")


def test_bad_statistics_values_are_an_error_naming_the_file(data_dir):
    np.save(data_dir / "Mean.npy", np.zeros(D, np.float32))
    np.save(data_dir / "Std.npy", np.zeros(D, np.float32))
    with pytest.raises(MotionDataError, match=r"Std.npy has entries <= 0"):
        make_dm(data_dir).setup("fit")


def test_a_split_left_empty_by_the_filters_is_an_error_with_the_counts(data_dir):
    with pytest.raises(
        MotionDataError, match=r"test split .* no motions left: 3 listed.*3 shorter than min_length=150"
    ):
        make_dm(data_dir, min_length=150, max_length=196).setup("test")


@pytest.mark.parametrize(
    ("key", "value"),
    [("mode", "clip"), ("on_bad_file", "ignore"), ("short_windows", "crop"), ("batch_size", 0), ("pad_multiple", 0),
     ("max_length", 10), ("drop_longer_than", 5), ("num_workers", -1), ("feature_dim", 0)],
)  # fmt: skip
def test_bad_settings_are_errors_naming_the_key(tmp_path, key, value):
    with pytest.raises(MotionDataError, match=rf"data\.{key}="):
        make_dm(tmp_path, **{key: value})


# ---------------------------------------------------------------------- configs, builder, import


@pytest.mark.parametrize(("name", "dim", "builder"), [("demo", 263, "demo"), ("synthetic", 263, "synthetic"),
                                                      ("humanml3d", 263, None), ("kit", 251, None)])  # fmt: skip
def test_data_configs_instantiate_a_datamodule_with_their_feature_dim(tmp_path, name, dim, builder):
    cfg = OmegaConf.create({"paths": {"data_dir": str(tmp_path)}, "seed": 3, "model": {"downsampling_ratio": 4},
                            "data": OmegaConf.load(REPO / "conf" / "data" / f"{name}.yaml")})  # fmt: skip
    dm = instantiate(cfg.data, _convert_="all")
    assert isinstance(dm, MotionDataModule) and dm.feature_dim == cfg.data.feature_dim == dim
    assert dm.builder == builder and dm.data_dir.parent == tmp_path and dm.seed == 3 and dm.pad_multiple == 4


def test_prepare_data_calls_the_builder_with_its_kwargs(tmp_path, monkeypatch):
    calls = []

    def build(name, data_dir, **kwargs):
        calls.append((name, Path(data_dir), kwargs))
        write_motion_dir(Path(data_dir))
        return Path(data_dir)

    fake = type(sys)("datamodules.builders")
    fake.build = build
    monkeypatch.setitem(sys.modules, "datamodules.builders", fake)
    dm = make_dm(tmp_path / "built", builder="synthetic", builder_kwargs={"num_motions": 8})
    dm.setup("fit")  # standalone: setup builds the missing directory itself
    assert calls == [("synthetic", tmp_path / "built", {"num_motions": 8})]
    dm.prepare_data()
    assert len(calls) == 2 and len(dm.dataset("train")) > 0


def test_importing_datamodules_stays_light():
    code = "import sys, datamodules; assert 'lightning' not in sys.modules and 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_window_training_drops_the_partial_batch_and_whole_motions_keep_every_one(tmp_path):
    import numpy as np

    from datamodules import MotionDataModule

    root = tmp_path / "d"
    (root / "new_joint_vecs").mkdir(parents=True)
    rng = np.random.default_rng(0)
    names = [f"m{i:02d}" for i in range(10)]
    for name in names:
        np.save(
            root / "new_joint_vecs" / f"{name}.npy",
            rng.normal(size=(int(rng.integers(40, 90)), 263)).astype(np.float32),
        )
    for split in ("train", "val", "test"):
        (root / f"{split}.txt").write_text("\n".join(names) + "\n")
    sizes = {}
    for mode in ("window", "motion"):
        dm = MotionDataModule(data_dir=root, batch_size=4, mode=mode)
        dm.setup("fit")
        sizes[mode] = [len(b["name"]) for b in dm.train_dataloader()]
    assert sizes["window"] == [4, 4]
    assert sorted(sizes["motion"]) == [2, 4, 4]


@pytest.mark.parametrize("state", [{"epoch": 0}, {"epoch": "a", "batches": 1}, {"epoch": -1, "batches": 0}])
def test_a_bad_loader_state_is_refused_by_the_datamodule_as_by_the_sampler(data_dir, state):
    with pytest.raises(ValueError, match="sampler state"):
        make_dm(data_dir).load_state_dict({"train_loader": state})
