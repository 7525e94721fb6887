"""Resident training data (data.resident): the train batches gathered from one tensor on the training
device are the DataLoader path's batches, bitwise, and resume and shard the same way."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch import LightningModule, Trainer
from test_datamodule import D, SaveAtStep, assert_same_batches, epoch_batches, make_dm, write_motion_dir

from datamodules import (
    InMemoryFeatures,
    MotionDataError,
    MotionDataModule,
    MotionDataWarning,
    ResidentBatches,
)
from datamodules.dataset import crop_start, crop_starts
from datamodules.resident import ResidentFeatures
from motion_rvq.config.checks import check_data
from motion_rvq.config.schema import ConfigError
from motion_rvq.training.callbacks import EndProcessGroupAtExit


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    write_motion_dir(tmp_path)  # 16 train motions of 40..199 frames, 4 of them shorter than 64
    return tmp_path


def both_paths(data_dir: Path, **kwargs) -> tuple[MotionDataModule, MotionDataModule]:
    return make_dm(data_dir, resident=False, **kwargs), make_dm(data_dir, resident=True, **kwargs)


# ---------------------------------------------------------------------- the same batches


@pytest.mark.parametrize(
    "settings",
    [
        {"mode": "window", "short_windows": "pad", "window_length": 64},
        {"mode": "window", "short_windows": "drop", "window_length": 64},
        {"mode": "window", "short_windows": "pad", "window_length": 50, "batch_size": 5, "drop_last": False},
        {"mode": "motion", "max_length": 150, "pad_multiple": 8},
        {"mode": "window", "short_windows": "pad", "window_length": 64, "mmap": True},
    ],
    ids=["window-pad", "window-drop", "partial-last-batch", "motion", "mmap"],
)
def test_resident_batches_equal_the_loaders_bitwise(data_dir, settings):
    loader, resident = both_paths(data_dir, seed=3, **settings)
    assert isinstance(resident.train_dataloader(), ResidentBatches)
    assert not isinstance(loader.train_dataloader(), ResidentBatches)
    expected, got = epoch_batches(loader, epochs=3), epoch_batches(resident, epochs=3)
    assert_same_batches(expected, got)  # names, lengths, masks and motions (torch.equal)
    for a, b in zip(expected, got, strict=True):
        assert a["motion"].dtype == b["motion"].dtype == torch.float32 and b["motion"].is_contiguous()
        assert a["length"].dtype == b["length"].dtype == torch.long and b["mask"].dtype == torch.bool
        assert b["padded"] == (not bool(b["mask"].all()))
        padding = b["motion"][~b["mask"]]  # (frames, D)
        assert not padding.view(torch.int32).any(), "padded frames are +0.0, bit for bit"
    if settings.get("short_windows") == "pad" and settings["mode"] == "window":
        assert any(not bool(b["mask"].all()) for b in got), "this test should pad some windows"


def test_resident_batches_equal_the_loaders_with_bad_files_left_out(data_dir):
    np.save(data_dir / "new_joint_vecs" / "train_004.npy", np.full((70, D), np.nan, dtype=np.float32))
    with pytest.warns(MotionDataWarning):
        loader, resident = both_paths(data_dir, seed=2, on_bad_file="skip")
        loader.setup("fit")
    with pytest.warns(MotionDataWarning):
        resident.setup("fit")
    assert len(resident.dataset("train")) == 15
    assert_same_batches(epoch_batches(loader), epoch_batches(resident))


def test_in_memory_features_end_with_the_zero_row_that_padding_is_gathered_from(data_dir):
    features = make_dm(data_dir).dataset("train").features
    assert features.padding_row == len(features.features) - 1 and not features.features[-1].any()
    assert InMemoryFeatures(torch.ones(4, 3), np.array([0, 2, 4])).features.shape == (5, 3)
    with pytest.raises(ValueError, match="the last all zero"):
        InMemoryFeatures(torch.ones(5, 3), np.array([0, 2, 4]))


def test_vectorised_crop_starts_are_crop_start_for_every_item():
    rng = np.random.default_rng(0)
    indices, spans = rng.integers(0, 1 << 40, 500), rng.integers(1, 300, 500)
    for seed, epoch in ((0, 0), (7, 3), ((1 << 63) + 5, 1 << 40)):
        want = [crop_start(seed, epoch, int(i), int(s)) for i, s in zip(indices, spans, strict=True)]
        assert crop_starts(seed, epoch, indices, spans).tolist() == want


def test_resident_batches_repeat_for_a_seed_and_change_with_the_seed_and_epoch(data_dir):
    def batches(seed: int) -> list[dict]:
        return epoch_batches(make_dm(data_dir, resident=True, seed=seed, window_length=32), epochs=2)

    first, again, other = batches(1), batches(1), batches(2)
    assert_same_batches(first, again)
    assert [b["name"] for b in first] != [b["name"] for b in other]
    assert [b["name"] for b in first[:4]] != [b["name"] for b in first[4:]], "epochs 0 and 1 differ"


def test_auto_is_resident_on_the_cpu_unless_the_features_are_memory_mapped(data_dir):
    assert make_dm(data_dir, resident="auto").resident_device() == torch.device("cpu")
    assert make_dm(data_dir, resident="auto", mmap=True).resident_device() is None
    assert make_dm(data_dir, resident=True, mmap=True).resident_device() == torch.device("cpu")
    assert make_dm(data_dir, resident=False).resident_device() is None
    assert MotionDataModule(data_dir).resident == "auto", "auto is the default"


def test_in_memory_features_on_the_cpu_are_used_without_a_copy(data_dir):
    dm = make_dm(data_dir, resident=True)
    store = ResidentFeatures.of(dm.dataset("train"), torch.device("cpu"), dm.feature_dim)
    assert store.frames.data_ptr() == dm.dataset("train").features.features.data_ptr()


# ---------------------------------------------------------------------- resuming


def test_resident_resume_mid_epoch_gives_exactly_the_remaining_batches(data_dir):
    whole = epoch_batches(make_dm(data_dir, resident=True, seed=4), epochs=3)  # 4 batches an epoch
    dm = make_dm(data_dir, resident=True, seed=4)
    batches = dm.train_dataloader()
    batches.batch_sampler.set_epoch(1)
    it = iter(batches)
    taken = [next(it) for _ in range(2)]
    assert_same_batches(taken, whole[4:6])
    assert dm.state_dict() == {"train_loader": {"epoch": 1, "batches": 2}}

    resumed = make_dm(data_dir, resident=True, seed=4)
    resumed.load_state_dict(dm.state_dict())
    loader = resumed.train_dataloader()
    assert_same_batches(list(loader), whole[6:8])
    loader.batch_sampler.set_epoch(2)
    assert_same_batches(list(loader), whole[8:12])  # the next epoch is whole again


def test_a_loader_state_resumes_the_resident_path_and_back(data_dir):
    whole = epoch_batches(make_dm(data_dir, resident=False, seed=6), epochs=1)
    state = {"train_loader": {"epoch": 0, "batches": 3}}
    for resident in (True, False):
        dm = make_dm(data_dir, resident=resident, seed=6)
        dm.load_state_dict(state)
        assert_same_batches(list(dm.train_dataloader()), whole[3:])


class _NameRecorder(LightningModule):
    """Records the names of each training batch; with `out_dir`, writes them and the kind of train
    loader per rank at the end."""

    def __init__(self, out_dir: str | None = None) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[list[str]] = []
        self.out_dir = out_dir

    def training_step(self, batch, batch_idx):
        self.seen.append(list(batch["name"]))
        return (self.weight * batch["motion"].mean()).sum()

    def on_train_end(self) -> None:
        if self.out_dir is not None:
            record = {"names": self.seen, "loader": type(self.trainer.train_dataloader).__name__}
            (Path(self.out_dir) / f"rank{self.global_rank}.json").write_text(json.dumps(record))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _trainer(steps: int, **kwargs) -> Trainer:
    return Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                   num_sanity_val_steps=0, **kwargs)  # fmt: skip


def _fit(data_dir: Path, steps: int, resident: bool, callbacks=(), ckpt_path=None) -> list[list[str]]:
    module, dm = _NameRecorder(), make_dm(data_dir, seed=5, resident=resident)
    trainer = _trainer(steps, callbacks=list(callbacks))
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    assert isinstance(trainer.train_dataloader, ResidentBatches) == resident
    return module.seen


@pytest.mark.parametrize("stop", [3, 4])  # mid-epoch, and on the last batch of epoch 0 (4 batches/epoch)
def test_lightning_fit_on_resident_data_resumes_with_exactly_the_remaining_batches(data_dir, tmp_path, stop):
    ckpt = tmp_path / "mid.ckpt"
    whole = _fit(data_dir, 7, resident=True, callbacks=[SaveAtStep(stop, ckpt)])
    assert whole == _fit(data_dir, 7, resident=False), "the loader path trains on the same batches"
    assert _fit(data_dir, 7, resident=True, ckpt_path=ckpt) == whole[stop:]


def test_a_real_training_on_resident_data_ends_bitwise_where_the_loaders_does(tmp_path):
    from motion_rvq.training.module import RVQVAEModule

    states = []
    for resident in (True, False):
        dm = MotionDataModule(data_dir=tmp_path / "synthetic", builder="synthetic",
                              builder_kwargs={"num_motions": 12}, batch_size=4, feature_dim=263,
                              resident=resident)  # fmt: skip
        dm.prepare_data()
        dm.setup("fit")
        torch.manual_seed(0)
        module = RVQVAEModule(model=dict(input_dim=263, output_dim=263, latent_dim=32, hidden_dim=64,
                                         num_embeddings=32), feature_dim=263, mean=dm.mean, std=dm.std)  # fmt: skip
        trainer = _trainer(4)
        trainer.fit(module, datamodule=dm)
        assert isinstance(trainer.train_dataloader, ResidentBatches) == resident and trainer.global_step == 4
        states.append(module.state_dict())
    for key, value in states[0].items():
        assert torch.equal(value, states[1][key]), key


# ---------------------------------------------------------------------- several processes


def _ddp_names(data_dir: Path, out_dir: Path, resident: bool) -> list[list[list[str]]]:
    """The names of each rank's batches in a real 2-process fit (ddp_spawn, gloo)."""
    out_dir.mkdir()
    trainer = _trainer(4, devices=2, strategy="ddp_spawn", callbacks=[EndProcessGroupAtExit()])
    trainer.fit(_NameRecorder(str(out_dir)), datamodule=make_dm(data_dir, seed=5, resident=resident))
    records = [json.loads((out_dir / f"rank{r}.json").read_text()) for r in range(2)]
    assert {r["loader"] for r in records} == {"ResidentBatches" if resident else "ResumableDataLoader"}
    return [r["names"] for r in records]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:.*isinstance.treespec")
def test_each_rank_draws_the_batches_its_distributed_loader_gives_it(data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("PL_GLOBAL_SEED", "11")  # what Lightning seeds its DistributedSampler with
    loader = _ddp_names(data_dir, tmp_path / "loader", resident=False)
    resident = _ddp_names(data_dir, tmp_path / "resident", resident=True)
    assert resident == loader
    epoch = [name for rank in resident for batch in rank[:2] for name in batch]  # 2 batches/rank/epoch
    assert sorted(epoch) == [f"train_{i:03d}" for i in range(16)], "the ranks share one epoch's motions"


# ---------------------------------------------------------------------- settings


@pytest.mark.parametrize("value", ["yes", 1, None, "true"])
def test_bad_resident_value_is_an_error_naming_the_key(tmp_path, value):
    with pytest.raises(MotionDataError, match=r"data\.resident=.*expected true, false or 'auto'"):
        MotionDataModule(tmp_path, resident=value)


def test_bad_resident_in_a_config_is_a_config_error_naming_the_key(compose):
    cfg = compose("train", "data=synthetic", "data.resident=sometimes", outside_run=True)
    with pytest.raises(ConfigError, match=r"data\.resident='sometimes'"):
        check_data(cfg)
    check_data(compose("train", "data=synthetic", "data.resident=false", outside_run=True))
