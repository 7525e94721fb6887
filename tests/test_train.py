"""Real tiny trainings through the training command on data=synthetic, in subprocesses."""

from __future__ import annotations

import glob
import json
import os
import signal
import time
from pathlib import Path
from typing import ClassVar

import lightning as L
import pytest
import torch
from shared_runs import SMOKE_RUN, copy_run


@pytest.fixture(scope="module")
def train(commands, tiny_training):
    """train(*overrides, steps=12, check=True, cwd=None) -> the finished `motion-rvq-train` run,
    tiny, from an empty directory (`.run_dir` is where it wrote); no validation pictures and no
    train-split figure (tiny_training), which these tests do not read (the smoke run has both)."""

    def run(*overrides: str, steps: int = 12, check: bool = True, cwd: Path | None = None):
        tiny = [*tiny_training, f"trainer.max_steps={steps}"]
        return commands("motion-rvq-train", *tiny, *overrides, check=check, cwd=cwd)

    return run


def state(run_dir: Path, name: str = "last.ckpt") -> dict:
    return torch.load(run_dir / "checkpoints" / name, map_location="cpu", weights_only=True)


def metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def scalar_tags(run_dir: Path) -> tuple[set[str], set[str], set[str], set[str]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars, images, histograms, plugins = set(), set(), set(), set()
    for path in glob.glob(str(run_dir / "tensorboard" / "events.out.tfevents.*")):
        acc = EventAccumulator(path, size_guidance={"images": 0, "histograms": 0})
        acc.Reload()
        tags = acc.Tags()
        scalars |= set(tags["scalars"])
        images |= set(tags["images"])
        histograms |= set(tags["histograms"])
        try:
            plugins |= set(acc.PluginTagToContent("hparams"))
        except KeyError:  # no hparams in this event file
            pass
    return scalars, images, histograms, plugins


def test_a_smoke_training_writes_checkpoints_tensorboard_and_metrics(smoke_run):
    proc, run = smoke_run
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert glob.glob(str(run / "checkpoints" / "best-step*.ckpt"))
    m = metrics(run)
    assert m["status"] == "completed" and m["step"] == 7
    for key in ("val/mpjpe_mm", "val/rec", "val/perplexity_q0", "val/usage_q5", "train/loss",
                "train_split/mpjpe_mm"):  # fmt: skip
        assert isinstance(m[key], float), key
    assert 0 <= m["val/usage_q0"] <= 1
    assert (run / "config.yaml").is_file() and (run / ".hydra" / "config.yaml").is_file()
    out = proc.stdout
    assert "val/mpjpe_mm" in out and str(run / "checkpoints") in out and str(run / "tensorboard") in out


def session_ends(run_dir: Path) -> list[str]:
    """The HPARAMS session-end statuses in a run's TensorBoard event files, in writing order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import api_pb2, metadata

    ends = []
    for path in sorted(glob.glob(str(run_dir / "tensorboard" / "events.out.tfevents.*"))):
        acc = EventAccumulator(path)
        acc.Reload()
        try:
            content = acc.PluginTagToContent("hparams")
        except KeyError:  # no hparams in this event file
            content = {}
        if metadata.SESSION_END_INFO_TAG in content:
            end = metadata.parse_session_end_info_plugin_data(content[metadata.SESSION_END_INFO_TAG])
            ends.append(api_pb2.Status.Name(end.status))
    return ends


def test_tensorboard_has_every_fixed_tag_histograms_image_and_hparams(smoke_run):
    _, run = smoke_run
    assert session_ends(run) == ["STATUS_SUCCESS"]
    scalars, images, histograms, hparams = scalar_tags(run)
    need = {
        "train/loss",
        "train/rec",
        "train/global",
        "train/vel",
        "train/commit",
        "train/active_quantizers",
        "train/lr",  # the learning rate, logged with the train group
        "val/loss",
        "val/rec",
        "val/global",
        "val/vel",
        "val/commit",
        "val/mpjpe_mm",
    }
    need |= {f"train/perplexity_q{i}" for i in range(6)} | {f"train/usage_q{i}" for i in range(6)}
    need |= {f"val/{k}_q{i}" for k in ("perplexity", "usage", "dead_codes") for i in range(6)}
    need |= {f"val/mpjpe_mm_depth{k}" for k in range(1, 7)}
    assert not need - scalars, sorted(need - scalars)
    assert {f"val/code_usage_q{i}" for i in range(6)} <= histograms
    assert "val/skeletons" in images
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= hparams  # the HPARAMS tab has this run


def test_every_checkpoint_loads_with_weights_only(smoke_run):
    _, run = smoke_run
    paths = list((run / "checkpoints").glob("*.ckpt"))
    assert len(paths) >= 2
    for path in paths:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        assert {"state_dict", "optimizer_states", "rng_states", "hyper_parameters"} <= set(ckpt)
        assert "mean" in ckpt["state_dict"] and "std" in ckpt["state_dict"]


def assert_same_run(a: Path, b: Path) -> None:
    sa, sb = state(a), state(b)
    assert sa["global_step"] == sb["global_step"]
    assert set(sa["state_dict"]) == set(sb["state_dict"])
    for key, value in sa["state_dict"].items():
        assert torch.equal(value, sb["state_dict"][key]), key
    for ga, gb in zip(
        sa["optimizer_states"][0]["state"].values(), sb["optimizer_states"][0]["state"].values(), strict=True
    ):
        assert all(torch.equal(ga[k], gb[k]) for k in ga)
    ma, mb = metrics(a), metrics(b)
    assert {k: v for k, v in ma.items() if k.startswith(("train/", "val/"))} == {
        k: v for k, v in mb.items() if k.startswith(("train/", "val/"))
    }


FIRST = {"last.ckpt": 8, "previous.ckpt": 6}  # the end of an epoch (4 batches each), and mid-epoch


@pytest.fixture(scope="module")
def straight_and_first(commands, tiny_training) -> tuple[Path, Path]:
    """The run directories of two tiny runs, trained at once: an uninterrupted run of 12 steps,
    the reference of the resumed ones, and their first part, 8 steps with a checkpoint every 2
    steps: its last.ckpt at step 8 and its previous.ckpt at step 6 (FIRST; both written at the
    end of a training batch, as every checkpoint is)."""
    straight, first = commands.together(
        ("motion-rvq-train", *tiny_training, "trainer.max_steps=12"),
        ("motion-rvq-train", *tiny_training, "trainer.max_steps=8",
         "callbacks.checkpoint.every_n_train_steps=2"),
    )  # fmt: skip
    return straight.run_dir, first.run_dir


@pytest.fixture(scope="module")
def resumed_runs(commands, tiny_training, straight_and_first) -> dict[str, Path]:
    """{checkpoint of the first part: the run directory of the 12-step run resumed from it}, the
    two resumed at once."""
    first = straight_and_first[1] / "checkpoints"
    ran = commands.together(*(
        ("motion-rvq-train", *tiny_training, "trainer.max_steps=12", f"ckpt_path={first / name}") for name in FIRST
    ))  # fmt: skip
    return {name: r.run_dir for name, r in zip(FIRST, ran, strict=True)}


@pytest.mark.slow
@pytest.mark.parametrize("name", FIRST)
def test_a_resumed_run_ends_bitwise_identical_to_the_uninterrupted_run(
    straight_and_first, resumed_runs, name
):
    straight_run, first_run = straight_and_first
    assert state(first_run, name)["global_step"] == FIRST[name]
    assert_same_run(straight_run, resumed_runs[name])


@pytest.mark.slow
def test_resume_continues_in_the_run_dir_with_its_saved_config(smoke_run, commands, tmp_path):
    run = copy_run(smoke_run[1], tmp_path / "run")  # a finished run of 7 steps
    events_before = len(glob.glob(str(run / "tensorboard" / "events.*")))
    proc = commands(
        "motion-rvq-train", f"resume={run}", "trainer.max_steps=12", "callbacks.progress_bar=none"
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert metrics(run)["step"] == 12 and state(run)["global_step"] == 12
    saved_model = state(run)["hyper_parameters"]["model"]
    assert saved_model["num_embeddings"] == 32  # the saved config, not the default
    assert state(run)["hyper_parameters"]["data_name"] == "synthetic"  # the first session's data=, not demo
    assert len(glob.glob(str(run / "tensorboard" / "events.*"))) > events_before


def test_a_completed_run_resumed_with_nothing_to_train_is_left_as_it_is(smoke_run, commands, tmp_path):
    """resume= of a completed run at or past its trainer.max_steps validated again, cut the last
    validation out of its TensorBoard events and wrote new ones, and said "finished"."""
    run = copy_run(smoke_run[1], tmp_path / "run")  # completed at step 7
    files = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != "train.log"}
    for more in ([], ["trainer.max_steps=5"]):
        proc = commands("motion-rvq-train", f"resume={run}", *more)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert f"{run} is already completed at step 7" in proc.stdout and "nothing to train" in proc.stdout
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != "train.log"} == files


def test_a_new_run_from_a_checkpoint_with_nothing_left_to_train_is_refused(smoke_run, commands, tmp_path):
    """It printed "finished" and a checkpoints/ that was never written; resume= of it then
    trained from step 0."""
    last = smoke_run[1] / "checkpoints" / "last.ckpt"  # step 7
    proc = commands("motion-rvq-train", *SMOKE_RUN[:-1], f"ckpt_path={last}", check=False)
    assert proc.returncode == 1
    assert (
        f"ckpt_path={last}: the checkpoint is at step 7, trainer.max_steps=7 leaves nothing to train"
        in proc.stderr
    )


def test_a_fallback_resume_from_the_best_checkpoint_keeps_one_best(commands):
    """Lightning never deletes the checkpoint a fit resumed from: after resume_fallback took the
    best one, it stayed beside the next best. (The demo data's model improves from step 20 to 30.)"""
    every = ["callbacks.progress_bar=none", "trainer.val_check_interval=10", "eval_train_split=false"]
    first = commands("motion-rvq-train", "trainer.max_steps=20", *every)
    run = first.run_dir
    for name in ("last.ckpt", "previous.ckpt"):
        (run / "checkpoints" / name).unlink(missing_ok=True)
    (old,) = glob.glob(str(run / "checkpoints" / "best-*.ckpt"))
    proc = commands("motion-rvq-train", f"resume={run}", "trainer.max_steps=30", "resume_fallback=true")
    assert f"resuming from {old}" in proc.stdout + proc.stderr
    best = glob.glob(str(run / "checkpoints" / "best-*.ckpt"))
    assert best == [str(run / "checkpoints" / "best-step000030.ckpt")], best


def test_a_copied_run_dir_resumes_with_its_best_checkpoint_record(smoke_run, commands, tmp_path):
    """ModelCheckpoint drops its record where the directory moved: the resumed copy would keep the
    old best beside a new one, and compare the next validations with nothing."""
    run = copy_run(smoke_run[1], tmp_path / "copy")
    assert len(glob.glob(str(run / "checkpoints" / "best-*.ckpt"))) == 1
    commands("motion-rvq-train", f"resume={run}", "trainer.max_steps=12", "callbacks.progress_bar=none")
    best = glob.glob(str(run / "checkpoints" / "best-*.ckpt"))
    assert len(best) == 1, best  # save_top_k=1 over the whole run, the copy's own files
    (record,) = [v for k, v in state(run)["callbacks"].items() if k.startswith("ModelCheckpoint")]
    assert record["dirpath"] == str(run / "checkpoints") and record["best_model_path"] == best[0]


@pytest.mark.slow
def test_a_run_killed_after_its_last_checkpoint_resumes_with_its_training_figures(
    smoke_run, commands, tmp_path
):
    """Killed in the final validation (last.ckpt at the last step, metrics.json still running):
    the resumed run trains no step, and its metrics.json still has every train/* value, from the
    checkpoint, as the uninterrupted run has them."""
    run = copy_run(smoke_run[1], tmp_path / "run")
    finished = metrics(run)
    assert state(run)["global_step"] == finished["step"] == 7
    (run / "metrics.json").write_text(json.dumps({"status": "running", "step": 7}))
    commands("motion-rvq-train", f"resume={run}", "callbacks.progress_bar=none")
    resumed = metrics(run)
    assert resumed["status"] == "completed" and resumed["step"] == 7
    train = {k: v for k, v in finished.items() if k.startswith("train/")}
    assert train and {k: v for k, v in resumed.items() if k.startswith("train/")} == train
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    shown = EventAccumulator(str(run / "tensorboard"))  # as TensorBoard shows the run
    shown.Reload()
    steps = [e.step for e in shown.Scalars("val/mpjpe_mm")]
    assert steps == sorted(set(steps)) and steps[-1] == 7  # validated again at 7, shown once


def test_resume_refuses_conflicting_overrides_listing_each(tmp_path, commands):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("model:\n  num_embeddings: 32\n  decay: 0.99\nseed: 1\n")
    record = '{"status": "completed", "step": 600, "val/mpjpe_mm": 124.88}\n'
    (run / "metrics.json").write_text(record)
    proc = commands(
        "motion-rvq-train",
        f"resume={run}",
        "model.num_embeddings=64",
        "model.decay=0.9",
        "seed=1",
        "trainer.max_steps=99",
        "debug=smoke",
        check=False,
    )
    assert proc.returncode != 0
    assert "model.num_embeddings: saved 32, given 64" in proc.stderr
    assert "debug: a config group that sets keys across the config: it cannot change on resume" in proc.stderr
    assert "model.decay: saved 0.99, given 0.9" in proc.stderr
    assert "seed" not in proc.stderr.split("conflict", 1)[1]  # same value: no conflict
    assert "Traceback" not in proc.stderr
    assert (run / "metrics.json").read_text() == record  # the run's record is not a refusal's


def test_a_resume_that_names_no_run_and_a_new_run_into_a_run_dir_are_refused_touching_nothing(
    smoke_run, commands, tmp_path
):
    run = copy_run(smoke_run[1], tmp_path / "run")
    (tmp_path / "afile").write_text("mine")

    def files() -> dict:  # but what Hydra writes where a command starts: its train.log, and .hydra/
        hydra = run / "checkpoints" / ".hydra"  # (hydra.run.dir=<run>/checkpoints)
        return {
            p: p.read_bytes()
            for p in tmp_path.rglob("*")
            if p.is_file() and p.name != "train.log" and not p.is_relative_to(hydra)
        }

    before = files()
    cases = {
        "resume=": "expected the directory of an earlier motion-rvq-train run, got an empty value",
        f"resume={tmp_path / 'afile'}": "is a file, not a directory",
        f"resume={tmp_path / 'nowhere'}": "no such directory",
        f"resume={run / 'checkpoints'}": f"no config.yaml there (expected the directory of an earlier "
        f"motion-rvq-train run; did you mean resume={run}?)",
        f"hydra.run.dir={run}": f"already holds a run (config.yaml there); nothing was changed: continue "
        f"it with motion-rvq-train resume={run}",
        f"resume={run / '.hydra'}": f"Hydra's record of a run, not the run (did you mean resume={run}?)",
        f"hydra.run.dir={run / 'checkpoints'}": f"lies inside the run {run} (config.yaml there); nothing was changed",
        f"ckpt_path={tmp_path / 'nowhere.ckpt'}": f"checkpoint {tmp_path / 'nowhere.ckpt'} does not exist",
    }
    calls = [
        *(("motion-rvq-train", "debug=smoke", "trainer.max_steps=1", arg) for arg in list(cases)[:-1]),
        ("motion-rvq-train", f"resume={run}", list(cases)[-1]),  # a refused resume of the run itself
        ("motion-rvq-train", "-m", f"resume={run}"),  # resume= in a sweep: not how a sweep continues
    ]
    # those into the run itself one at a time: at once, one would find the run's lock held by another
    into_run = {i for i, call in enumerate(calls) if call[-1] in (f"hydra.run.dir={run}", list(cases)[-1])}
    elsewhere = iter(commands.together(*(c for i, c in enumerate(calls) if i not in into_run), check=False))
    ran = [commands(*c, check=False) if i in into_run else next(elsewhere) for i, c in enumerate(calls)]
    cases["-m"] = f"resume={run}: continues one run, not the jobs of a -m sweep"
    for (arg, expected), proc in zip(cases.items(), ran, strict=True):
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 1 and len(lines) == 1 and expected in lines[0], (arg, proc.stderr[-1500:])
    assert files() == before  # .hydra/ too: put back as the run's first session wrote it
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.slow
def test_the_same_seed_gives_the_same_metrics_and_another_seed_does_not(commands, smoke_run):
    _, run = smoke_run
    again = commands("motion-rvq-train", *SMOKE_RUN).run_dir
    other = commands("motion-rvq-train", *SMOKE_RUN, "seed=43").run_dir
    assert metrics(again) == metrics(run)
    assert metrics(other)["val/mpjpe_mm"] != metrics(run)["val/mpjpe_mm"]


@pytest.mark.parametrize("log_every", [1, 10])
def test_a_non_finite_loss_stops_training_naming_the_step_and_term(train, log_every):
    """Read back at every step (the CPU default) or every 10 (as trainer=gpu reads every 50): the
    same step named, and no checkpoint written after it."""
    proc = train(
        "optim.lr=1e30",
        "optim.warmup_steps=0",
        "callbacks.checkpoint.every_n_train_steps=1",
        f"trainer.log_every_n_steps={log_every}",
        steps=30,
        check=False,
    )
    run = proc.run_dir
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "not finite at step 1:" in last and "Traceback" not in proc.stderr
    m = metrics(run)
    assert m["status"] == "failed" and "not finite at step 1:" in m["error"]
    ckpt = state(run)  # the last good checkpoint loads
    assert ckpt["global_step"] == 1  # the model after step 0's update: none later was written
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
    assert session_ends(run) == ["STATUS_FAILURE"]  # the HPARAMS tab, where a sweep's jobs compare


class PoisonedBatch(L.Callback):
    """Through cfg.callbacks.extra: turns the motion of step `STEP`'s batch into NaN and keeps, in
    `seen`, the parameters and AdamW's state before that step and after it."""

    STEP = 3
    seen: ClassVar[dict[str, dict]] = {}

    @staticmethod
    def snapshot(trainer, module) -> dict:
        optimizer = trainer.optimizers[0]
        return {
            "params": [p.detach().clone() for p in module.parameters()],
            "moments": [{k: v.clone() for k, v in optimizer.state[p].items()} for p in module.parameters()],
        }

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.STEP:
            self.seen["before"] = self.snapshot(trainer, pl_module)
            batch["motion"].fill_(float("nan"))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.STEP + 1:  # the poisoned step is done
            self.seen["after"] = self.snapshot(trainer, pl_module)


def test_in_a_real_fit_a_non_finite_step_leaves_the_weights_and_optimizer_state_untouched(fit_with_callback):
    """Through Lightning's loop, not only the optimizer alone: the flag reaches the fused AdamW
    that Lightning steps, which skips the update on the device; the check, at the next scalars'
    read, names the step and stops the run."""
    from motion_rvq.training.guard import NonFiniteLossError

    PoisonedBatch.seen = seen = {}
    with pytest.raises(NonFiniteLossError, match=f"not finite at step {PoisonedBatch.STEP}: loss=nan"):
        fit_with_callback(f"{__name__}.PoisonedBatch", "trainer.max_steps=20")
    before, after = seen["before"], seen["after"]
    assert all(torch.isfinite(p).all() for p in after["params"])
    for p, q in zip(before["params"], after["params"], strict=True):
        assert torch.equal(p, q)  # the update skipped, on the device
    for m, n in zip(before["moments"], after["moments"], strict=True):
        assert m.keys() == n.keys() and all(torch.equal(m[k], n[k]) for k in m)


def test_a_monitor_the_run_does_not_log_stops_it_at_the_first_validation(fit_with_callback):
    from motion_rvq.config.schema import ConfigError

    with pytest.raises(
        ConfigError, match=r"monitor='val/mpjpe': this run logs no such metric.*val/mpjpe_mm,"
    ):
        fit_with_callback("lightning.pytorch.callbacks.Callback", "trainer.max_steps=2",
                          "callbacks.checkpoint.monitor=val/mpjpe")  # fmt: skip


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_in_the_final_figures_leaves_a_complete_run_saying_what_is_missing(
    monkeypatch, tmp_path, signum
):
    """The run is complete; SIGTERM (which would kill the process) or Ctrl-C while the train-split
    figure is computed cuts only that short, and metrics.json says so and how to get it."""
    from omegaconf import OmegaConf

    from motion_rvq.training import fit

    def interrupted(cfg, run_dir):
        os.kill(os.getpid(), signum)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("the signal was not handled")

    monkeypatch.setattr(fit, "final_split_figures", interrupted)
    (tmp_path / "metrics.json").write_text(json.dumps({"status": "completed", "step": 3}))
    before = {sig: signal.signal(sig, default) for sig, default in  # as in a user's shell (not pytest's)
              ((signal.SIGTERM, signal.SIG_DFL), (signal.SIGINT, signal.default_int_handler))}  # fmt: skip
    try:
        result = fit.add_final_figures(OmegaConf.create({}), tmp_path, {"status": "completed", "step": 3})
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # put back
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    name = signal.Signals(signum).name
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert result["signal"] == name and saved["status"] == "completed" and saved["step"] == 3
    assert saved["note"].startswith(f"{name}: the final figures were not computed; motion-rvq-train resume=")


class OverflowingStatistics(L.Callback):
    """After step 3 a BatchNorm's running variance overflows, as in a divergence whose loss is
    still finite (a learning rate of 1e12): the next checkpoint (step 4) must not be written."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == 3:
            pl_module.model.encoder.blocks[1].norm.running_var.fill_(float("inf"))


def test_a_model_state_gone_non_finite_stops_the_run_before_its_checkpoint(fit_with_callback, tmp_path):
    from motion_rvq.training.guard import NonFiniteLossError

    with pytest.raises(
        NonFiniteLossError,
        match=r"state is not finite at step 4 \(model\.encoder\.blocks\.1\.norm\.running_var\)",
    ):
        fit_with_callback(f"{__name__}.OverflowingStatistics", "trainer.max_steps=8",
                          "callbacks.checkpoint.every_n_train_steps=2")  # fmt: skip
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["global_step"] == 2  # the good one before it, untouched
    assert all(torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point())


def test_the_fused_adamw_skips_a_non_finite_step_on_the_device_and_the_check_names_it():
    from motion_rvq.training.guard import LossGuard, NonFiniteLossError
    from motion_rvq.training.module import adamw

    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(3))]
    opt = adamw(params, lr=0.1, weight_decay=0.1)
    assert opt.defaults["fused"]
    guard = LossGuard()

    def step(n: int, loss: float) -> None:
        for p in params:
            p.grad = torch.randn_like(p)
        parts = {"loss": torch.tensor(loss), "rec": torch.tensor(loss), "commit": torch.tensor(0.5)}
        guard.before_update(opt, n, parts, on_device=True)  # no host read: the flag goes to the kernel
        opt.step()

    step(0, 1.0)
    weights = [p.detach().clone() for p in params]
    moments = [{k: v.clone() for k, v in opt.state[p].items()} for p in params]
    step(1, float("nan"))
    for p, w, m in zip(params, weights, moments, strict=True):
        assert torch.equal(p, w)  # the update skipped, the optimizer state as it was
        assert all(torch.equal(opt.state[p][k], v) for k, v in m.items())
    guard.check(before=1)  # step 0 was fine
    with pytest.raises(NonFiniteLossError, match=r"not finite at step 1: loss=nan, rec=nan \("):
        guard.check()
    step(2, 1.0)  # a finite step updates again
    assert not torch.equal(params[0], weights[0])

    plain = LossGuard()  # an optimizer that cannot skip by itself: the check is a host read, now
    loop = torch.optim.AdamW(params, lr=0.1, foreach=False)
    with pytest.raises(NonFiniteLossError, match="not finite at step 7: loss=inf"):
        plain.before_update(loop, 7, {"loss": torch.tensor(float("inf"))}, on_device=True)


def test_metrics_json_has_the_final_figures_of_the_layers_the_final_step_used(commands):
    """Quantization dropout at every step (p=1): the final step used 4 of 6 layers (this seed),
    and metrics.json has those layers' train/*_q{i} only, not the values that Lightning keeps
    of the others from an earlier step."""
    ran = commands("motion-rvq-train", "debug=smoke", "trainer.max_steps=3", "model.quantization_dropout=1.0")
    final = metrics(ran.run_dir)
    active = final["train/active_quantizers"]
    layers = {
        int(k.rsplit("_q", 1)[1]) for k in final if k.startswith(("train/perplexity_q", "train/usage_q"))
    }
    assert active == 4 and layers == set(range(4))
    assert {f"val/perplexity_q{i}" for i in range(6)} <= final.keys()  # validation uses every layer
