"""What a user sees of a training: TensorBoard's tags, steps and HPARAMS table, run names of a
sweep, the best checkpoint, metrics.json from the start, the progress bar and the validation
picture. Real tiny runs of the command from empty directories, read back from the event files."""

from __future__ import annotations

import io
import json
import logging
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from shared_runs import SMOKE, copy_run


# --------------------------------------------------------------------------- reading TensorBoard
def event_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("events.out.tfevents.*"))


def as_tensorboard_shows(run: Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars of a run directory as TensorBoard shows them: its event files read in order as
    one run, each session's purge_step applied."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_tensorboard(run: Path) -> dict:
    """One TensorBoard run directory: {"scalars": {tag: [(step, value)]}, "images": {tag: [step]},
    "hparams": [names in the table's order], "values": {name: value}}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import metadata

    out: dict = {"scalars": {}, "images": {}, "hparams": [], "values": {}}
    for path in event_files(run):
        acc = EventAccumulator(str(path), size_guidance={"images": 0, "scalars": 0, "histograms": 1})
        acc.Reload()
        tags = acc.Tags()
        for tag in tags["scalars"]:
            out["scalars"].setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
        for tag in tags["images"]:
            out["images"].setdefault(tag, []).extend(e.step for e in acc.Images(tag))
        try:
            content = acc.PluginTagToContent("hparams")
        except KeyError:  # no hparams in this event file
            content = {}
        if "_hparams_/experiment" in content:
            experiment = metadata.parse_experiment_plugin_data(content["_hparams_/experiment"])
            out["hparams"] = [info.name for info in experiment.hparam_infos]
        if "_hparams_/session_start_info" in content:
            start = metadata.parse_session_start_info_plugin_data(content["_hparams_/session_start_info"])
            for name, value in start.hparams.items():
                out["values"][name] = getattr(value, value.WhichOneof("kind"))
    return out


def best_checkpoint(run_dir: Path) -> tuple[int, float]:
    """(step in its name, the val/mpjpe_mm it was chosen by) of the run's one best checkpoint."""
    (path,) = (run_dir / "checkpoints").glob("best-step*.ckpt")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    (state,) = [v for k, v in ckpt["callbacks"].items() if k.startswith("ModelCheckpoint")]
    assert state["monitor"] == "val/mpjpe_mm"
    step = int(re.fullmatch(r"best-step(\d+)\.ckpt", path.name).group(1))
    assert ckpt["global_step"] == step
    return step, float(state["current_score"])


def is_bookkeeping(name: str) -> bool:
    return name.split(".")[0] in ("callbacks", "paths", "logger", "hydra", "resume", "ckpt_path")


# --------------------------------------------------------------------------- one run
# smoke_run (tests/shared_runs.py): debug=smoke for 7 steps (validations at 5 and 7), with the
# rich progress bar


def test_tensorboard_logs_the_learning_rate_under_train_and_no_epoch(smoke_run):
    _, run_dir = smoke_run
    tb = read_tensorboard(run_dir / "tensorboard")
    assert "train/lr" in tb["scalars"] and "lr" not in tb["scalars"]
    assert "epoch" not in tb["scalars"] and "step" not in tb["scalars"]
    assert all(tag.startswith(("train/", "val/")) for tag in tb["scalars"]), sorted(tb["scalars"])
    assert [s for s, _ in tb["scalars"]["train/loss"]] == list(range(7))  # the loss after s updates
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert "train/lr" in metrics and "lr" not in metrics


def test_validation_scalars_images_checkpoints_and_metrics_share_the_step(smoke_run):
    _, run_dir = smoke_run
    tb = read_tensorboard(run_dir / "tensorboard")
    val = tb["scalars"]["val/mpjpe_mm"]
    assert [s for s, _ in val] == [5, 7]  # after 5 steps, then after the last one (not every 5)
    assert tb["images"]["val/skeletons"] == [5, 7]
    for tag in ("val/rec", "val/usage_q0", "val/mpjpe_mm_depth1"):
        assert [s for s, _ in tb["scalars"][tag]] == [5, 7], tag
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == 7
    assert metrics["val/mpjpe_mm"] == pytest.approx(val[-1][1], rel=1e-6)  # the final validation


def test_the_best_checkpoint_is_the_minimum_of_the_logged_validations(smoke_run):
    _, run_dir = smoke_run
    val = read_tensorboard(run_dir / "tensorboard")["scalars"]["val/mpjpe_mm"]
    best_step, best_score = best_checkpoint(run_dir)
    step, value = min(val, key=lambda item: item[1])
    assert best_step == step
    assert best_score == pytest.approx(value, rel=1e-6)


def test_the_progress_bar_ends_on_the_final_figure_and_lightning_stop_line_is_gone(smoke_run):
    ran, run_dir = smoke_run
    output = ran.stdout + ran.stderr
    shown = re.findall(r"val/mpjpe_mm (\d+\.\d)\b", output)
    assert shown, output[-2000:]
    final = json.loads((run_dir / "metrics.json").read_text())["val/mpjpe_mm"]
    assert shown[-1] == f"{final:.1f}"
    assert "`Trainer.fit` stopped" not in output


def test_train_log_ends_as_the_command_did_and_says_each_split_once(smoke_run):
    """train.log (what a sweep job or a batch job leaves) ended mid-run, without the closing
    lines; the final train-split figure's second read of the splits logged their counts again."""
    ran, run_dir = smoke_run
    log = (run_dir / "train.log").read_text()
    closing = ran.stdout[ran.stdout.index("motion-rvq-train finished in") :].rstrip()
    assert log.rstrip().endswith(closing), log[-1500:]
    for split in ("train", "val"):
        assert len(re.findall(rf"{split} split: \d+ of \d+ listed motions kept", log)) == 1, log


def test_hparams_lead_with_the_overrides_then_model_loss_optim_without_bookkeeping(smoke_run):
    _, run_dir = smoke_run
    tb = read_tensorboard(run_dir / "tensorboard")
    names = tb["hparams"]
    assert names[:2] == ["debug", "trainer.max_steps"]  # as given; callbacks.* overrides left out
    assert tb["values"]["trainer.max_steps"] == 7 and tb["values"]["debug"] == "smoke"
    assert not [n for n in names if is_bookkeeping(n)]
    first = {
        section: next(i for i, n in enumerate(names) if n.startswith(section))
        for section in ("model.", "loss.", "optim.", "data.")
    }
    assert first["model."] < first["loss."] < first["optim."] < first["data."]
    assert set(tb["values"]) == set(names)


# --------------------------------------------------------------------------- a sweep
# smoke_sweep (tests/shared_runs.py): two jobs shorter than val_check_interval (5), each of which
# must still have its best checkpoint


def test_sweep_jobs_are_tensorboard_runs_named_by_their_swept_overrides(smoke_sweep):
    _, sweep_dir = smoke_sweep
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    tb = EventMultiplexer().AddRunsFromDirectory(str(sweep_dir))
    runs = sorted(tb.Runs())
    assert runs == ["0/tensorboard/model.num_quantizers=1", "1/tensorboard/model.num_quantizers=2"], runs
    for job, layers in (("0", 1), ("1", 2)):
        run = read_tensorboard(sweep_dir / job / "tensorboard" / f"model.num_quantizers={layers}")
        assert run["hparams"][0] == "model.num_quantizers"  # the swept key first
        assert run["values"]["model.num_quantizers"] == layers
        assert run["hparams"][1:3] == ["debug", "trainer.max_steps"]
        assert not [n for n in run["hparams"] if is_bookkeeping(n)]


def test_a_run_shorter_than_val_check_interval_has_its_best_checkpoint(smoke_sweep):
    _, sweep_dir = smoke_sweep
    for job in ("0", "1"):
        metrics = json.loads((sweep_dir / job / "metrics.json").read_text())
        assert metrics["status"] == "completed" and metrics["step"] == 3
        step, score = best_checkpoint(sweep_dir / job)
        assert step == 3 and score == pytest.approx(metrics["val/mpjpe_mm"], rel=1e-6)


def test_the_sweep_is_still_summarised_by_job_directory(smoke_sweep, commands, tmp_path):
    sweep_dir = copy_run(smoke_sweep[1], tmp_path / "sweep")
    commands("motion-rvq-summarize", str(sweep_dir))
    text = (sweep_dir / "summary.csv").read_text()
    assert text.count("\n0,") == 1 and text.count("\n1,") == 1, text[:500]


def test_a_resumed_sweep_job_continues_in_its_tensorboard_run(smoke_sweep, commands, tmp_path):
    sweep_dir = copy_run(smoke_sweep[1], tmp_path / "sweep")
    job = sweep_dir / "1"
    run = job / "tensorboard" / "model.num_quantizers=2"
    before = len(event_files(run))
    commands("motion-rvq-train", f"resume={job}", "trainer.max_steps=5")
    assert len(event_files(run)) == before + 1
    assert not event_files(job / "tensorboard")  # no second run beside it
    for view in (read_tensorboard(run)["scalars"], as_tensorboard_shows(run)):  # each file, and as one run
        assert sorted(s for s, _ in view["train/loss"]) == list(range(5))  # once each
        # the validation at the resumed step ran before its checkpoint and is not repeated: it stays
        assert sorted(s for s, _ in view["val/mpjpe_mm"]) == [3, 5]
    assert json.loads((job / "metrics.json").read_text())["step"] == 5


def test_resuming_drops_only_what_the_killed_session_logged_past_its_checkpoint(tmp_path):
    """drop_events_past on a real event file: the events after the step and the training scalars
    at it go, the validation at it stays, and a torn last record (killed mid-write) is cut off."""
    from torch.utils.tensorboard import SummaryWriter

    from motion_rvq.training.logging import drop_events_past

    writer = SummaryWriter(str(tmp_path))
    for step in range(8):
        writer.add_scalar("train/loss", float(step), step)
        if step % 3 == 0:
            writer.add_scalar("val/mpjpe_mm", 100.0 - step, step)
    writer.close()
    (events,) = event_files(tmp_path)
    events.write_bytes(events.read_bytes() + b"\x20\x00\x00\x00\x00\x00\x00\x00torn")
    drop_events_past(events, 3)
    for view in (read_tensorboard(tmp_path)["scalars"], as_tensorboard_shows(tmp_path)):
        assert [s for s, _ in view["train/loss"]] == [0, 1, 2]
        assert [s for s, _ in view["val/mpjpe_mm"]] == [0, 3]


# --------------------------------------------------------------------------- in-process pieces
def test_metrics_json_says_running_from_the_start_of_training(tmp_path, compose):
    """A run stopped before its first validation leaves a metrics.json with its status."""
    import lightning as L
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from motion_rvq.training.callbacks import MetricsJson
    from motion_rvq.training.module import RVQVAEModule

    seen = {}

    class StopAtStart(L.Callback):
        def on_train_start(self, trainer, pl_module):
            seen.update(json.loads((tmp_path / "metrics.json").read_text()))
            raise RuntimeError("stopped before the first step")

    cfg = compose("train", *SMOKE, outside_run=True)
    trainer = L.Trainer(
        max_steps=3,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        callbacks=[MetricsJson(tmp_path / "metrics.json"), StopAtStart()],
    )
    module = RVQVAEModule(model=OmegaConf.to_container(cfg.model, resolve=True))
    with pytest.raises(RuntimeError, match="before the first step"):
        trainer.fit(module, datamodule=instantiate(cfg.data, _convert_="all"))
    assert seen == {"status": "running", "step": 0}


def test_swept_overrides_are_those_the_sweep_command_does_not_give_as_they_are():
    from motion_rvq.training.logging import run_name, swept_overrides

    sweep = ["+sweep=depth", "debug=smoke", "loss.vel_weight=0,1"]
    job = ["model.num_quantizers=4", "+sweep=depth", "debug=smoke", "loss.vel_weight=1"]
    assert swept_overrides(job, sweep) == ["model.num_quantizers=4", "loss.vel_weight=1"]
    assert swept_overrides(job, None) == []
    assert (
        run_name(["model.num_quantizers=4", "loss.vel_weight=1"])
        == "model.num_quantizers=4,loss.vel_weight=1"
    )
    assert run_name(["data.data_dir=/a/../b"]) == "data.data_dir=_a_.._b"  # one directory, never a path


def test_a_search_over_many_keys_names_its_runs_within_a_file_name(tmp_path):
    """Eight swept floats spelled out run past the 255 bytes a file name may have: the run name
    is cut, ends in a hash of the whole (two jobs never share a run), and TensorBoard writes there."""
    from torch.utils.tensorboard import SummaryWriter

    from motion_rvq.training.logging import RUN_NAME_BYTES, run_name

    keys = ["optim.lr", "loss.global_weight", "loss.vel_weight", "loss.commit_weight", "model.decay",
            "model.commitment_cost", "model.quantization_dropout", "optim.weight_decay"]  # fmt: skip
    first = run_name([f"{k}=0.{i}00012345678901234" for i, k in enumerate(keys)])
    second = run_name([f"{k}=0.{i}00012345678901235" for i, k in enumerate(keys)])
    assert first != second and len(first.encode()) <= RUN_NAME_BYTES and first.startswith("optim.lr=0.0000")
    assert first == run_name([f"{k}=0.{i}00012345678901234" for i, k in enumerate(keys)])
    writer = SummaryWriter(str(tmp_path / first))
    writer.add_scalar("train/loss", 1.0, 0)
    writer.close()
    assert list((tmp_path / first).glob("events.out.tfevents.*"))


def test_table_hparams_order_and_group_choices():
    from motion_rvq.training.logging import flatten_config, table_hparams

    flat = flatten_config(
        {
            "callbacks": {"progress_bar": "none"},
            "paths": {"data_dir": "/x"},
            "trainer": {"max_steps": 10, "log_every_n_steps": 1},
            "data": {"batch_size": 8, "data_dir": "/x/synthetic"},
            "optim": {"lr": 1e-3},
            "loss": {"vel_weight": 2.0},
            "model": {"num_quantizers": 6, "num_embeddings": 32},
            "seed": 42,
            "resume": None,
        }
    )
    table = table_hparams(flat, ["model.num_embeddings=32", "data=synthetic", "callbacks.progress_bar=none"])
    assert list(table) == [
        "model.num_embeddings",
        "data",
        "model.num_quantizers",
        "loss.vel_weight",
        "optim.lr",
        "data.batch_size",
        "seed",
        "trainer.max_steps",
    ]
    assert table["data"] == "synthetic" and table["model.num_embeddings"] == 32


def test_resume_finds_the_tensorboard_run_written_before(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from motion_rvq.training.logging import tensorboard_version

    root = tmp_path / "tensorboard"
    assert tensorboard_version(root, "model.num_quantizers=2", resuming=True) == "model.num_quantizers=2"
    with SummaryWriter(str(root / "model.num_quantizers=2")) as writer:
        writer.add_scalar("train/loss", 1.0, 0)
    assert tensorboard_version(root, "", resuming=True) == "model.num_quantizers=2"
    assert tensorboard_version(root, "", resuming=False) == ""


def drifting_pair(drift: float) -> tuple[np.ndarray, np.ndarray]:
    """A standing SMPL-22-like figure (T, 22, 3) in metres and a reconstruction that drifts
    sideways by `drift` metres over the motion and floats 0.3 m up."""
    rng = np.random.default_rng(0)
    pose = np.concatenate(
        [rng.uniform(-0.25, 0.25, (22, 1)), rng.uniform(0.0, 1.7, (22, 1)), rng.uniform(-0.1, 0.1, (22, 1))],
        axis=1,
    )
    gt = np.repeat(pose[None], 40, axis=0)
    rec = gt.copy()
    rec[..., 0] += np.linspace(0.0, drift, 40)[:, None]
    rec[..., 1] += 0.3
    return gt, rec


def test_the_skeleton_view_holds_a_drifting_reconstruction():
    from motion_rvq.render import _row_view

    gt, rec = drifting_pair(drift=2.0)
    frames = np.array([0, 13, 26, 39])
    both = np.stack([gt[frames, :, 0], rec[frames, :, 0]])
    centres = (both.min(axis=(0, 2)) + both.max(axis=(0, 2))) / 2
    half, bottom, top = _row_view([gt, rec], frames, centres, aspect=1.3)
    for motion in (gt, rec):
        x = motion[frames, :, 0] - centres[:, None]
        assert np.abs(x).max() < half
        assert bottom < motion[frames, :, 1].min() and motion[frames, :, 1].max() < top
    assert (top - bottom) / (2 * half) == pytest.approx(1.3)  # fills the panel: no squeezed view


def test_the_validation_picture_is_large_with_a_legend(tmp_path):
    from motion_rvq.render import GT_COLOR, RECON_COLOR, draw_comparison

    gt, rec = drifting_pair(drift=2.0)
    image = draw_comparison([gt, gt], [rec, gt], names=["drifting", "exact"])
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[1] >= 800  # legible when scaled
    top = image[: image.shape[0] // 20]  # the legend's strip
    for color in (GT_COLOR, RECON_COLOR):
        rgb = np.array([int(color[i : i + 2], 16) for i in (1, 3, 5)])
        assert (np.abs(top.astype(int) - rgb).sum(-1) < 40).sum() > 50, color
    from PIL import Image

    Image.fromarray(image).save(tmp_path / "val_skeletons.png")  # a valid picture


def test_log_records_print_above_a_live_rich_bar(capsys):
    from rich.console import Console
    from rich.progress import Progress

    from motion_rvq.training.progress import LogsAboveBar

    log = logging.getLogger("motion_rvq.test_bar")
    handler = logging.StreamHandler(sys.stdout)  # as Hydra's console handler: the stream it was given
    log.addHandler(handler)
    log.propagate = False
    screen = io.StringIO()
    try:
        with Progress(console=Console(file=screen, force_terminal=True, width=80)) as progress:
            progress.add_task("train", total=10)
            routed = LogsAboveBar.route()
            log.warning("a line of its own")
            routed.restore()
        assert handler.stream is sys.stdout
    finally:
        log.removeHandler(handler)
    assert "a line of its own" in screen.getvalue()  # printed by rich, above the bar
    assert "a line of its own" not in capsys.readouterr().out  # not written past rich onto the bar


def test_step_scalars_reach_tensorboard_at_every_step_with_one_self_log(tmp_path, compose):
    """With log_every_n_steps=3 and gradient accumulation, every optimizer step's scalars are
    written once, at their own step, with the last micro-batch's values (as the callbacks saw
    them in callback_metrics), the last steps on train end; nothing goes through Lightning's
    self.log in training (its progress-bar values are read back at every step)."""
    import lightning as L
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from motion_rvq.training.logging import RunLogger
    from motion_rvq.training.module import RVQVAEModule

    seen: dict[int, float] = {}
    keys = []

    class Watch(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if batch_idx % 2 == 1:  # the micro-batch that ended an optimizer step
                seen[trainer.global_step - 1] = float(trainer.callback_metrics["train/loss"])
            keys.append(sorted(pl_module.trainer._results.keys()))

    cfg = compose("train", *SMOKE, "model.quantization_dropout=0.0", outside_run=True)
    trainer = L.Trainer(
        max_steps=7,
        accumulate_grad_batches=2,
        log_every_n_steps=3,
        logger=RunLogger(save_dir=str(tmp_path), name="tb", version=""),
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        limit_val_batches=0,
        callbacks=[Watch()],
    )
    module = RVQVAEModule(model=OmegaConf.to_container(cfg.model, resolve=True))
    trainer.fit(module, datamodule=instantiate(cfg.data, _convert_="all"))
    scalars = read_tensorboard(tmp_path / "tb")["scalars"]
    loss = scalars["train/loss"]
    assert [s for s, _ in loss] == list(range(7))
    assert dict(loss) == pytest.approx(seen, rel=1e-6)
    layers = module.model.num_quantizers
    assert {f"train/perplexity_q{i}" for i in range(layers)} <= set(scalars)
    assert [s for s, _ in scalars["train/active_quantizers"]] == list(range(7))
    assert all(v == layers for _, v in scalars["train/active_quantizers"])
    assert all(k == [] for k in keys), keys[0]


def test_a_checkpoint_writes_the_step_scalars_before_it(tmp_path, compose):
    """Scalars still waiting for their log interval are written when a checkpoint is saved: a run
    that dies after it and resumes from it has every step's scalars before it."""
    import lightning as L
    from hydra.utils import instantiate
    from lightning.pytorch.callbacks import ModelCheckpoint
    from omegaconf import OmegaConf

    from motion_rvq.training.logging import RunLogger
    from motion_rvq.training.module import RVQVAEModule

    class Die(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == 6:
                raise RuntimeError("killed at step 6")

    cfg = compose("train", *SMOKE, outside_run=True)
    trainer = L.Trainer(
        max_steps=9,
        log_every_n_steps=100,
        logger=RunLogger(save_dir=str(tmp_path), name="tb", version=""),
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        callbacks=[ModelCheckpoint(dirpath=tmp_path / "ckpt", every_n_train_steps=4, save_top_k=-1), Die()],
    )
    module = RVQVAEModule(model=OmegaConf.to_container(cfg.model, resolve=True))
    with pytest.raises(RuntimeError, match="killed at step 6"):
        trainer.fit(module, datamodule=instantiate(cfg.data, _convert_="all"))
    steps = [s for s, _ in read_tensorboard(tmp_path / "tb")["scalars"]["train/loss"]]
    assert steps == [0, 1, 2, 3]


def test_the_tqdm_bar_shows_the_training_loss(tmp_path, compose, capfd):
    """callbacks.progress_bar=tqdm: the loss is not logged with prog_bar=True (Lightning would read
    it back at every step), so the bar takes it from callback_metrics when it redraws."""
    import lightning as L
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from motion_rvq.training.module import RVQVAEModule
    from motion_rvq.training.progress import make_progress_bar

    cfg = compose("train", *SMOKE, outside_run=True)
    bar = make_progress_bar("tqdm")
    trainer = L.Trainer(
        max_steps=3,
        logger=False,
        callbacks=[bar],
        enable_checkpointing=False,
        enable_model_summary=False,
        limit_val_batches=0,
    )
    module = RVQVAEModule(model=OmegaConf.to_container(cfg.model, resolve=True))
    trainer.fit(module, datamodule=instantiate(cfg.data, _convert_="all"))
    shown = bar.get_metrics(trainer, module)
    assert shown["loss"] == f"{float(trainer.callback_metrics['train/loss']):.4f}"
    assert re.search(r"loss=\d+\.\d{4}", capfd.readouterr().out)  # Lightning's tqdm writes to stdout
