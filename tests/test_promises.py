"""What the README promises and no other test ran: each through the console scripts as a user
types them (from an empty directory, no run-directory override), on tiny models and few steps.

eval with crop=random and its default 20 repeats; tokenize with split=train|val|all; the cosine
and step schedules after the linear warm-up; callbacks.extra; trainer=cpu; data=kit; SIGTERM to
a running training; a run killed before its first checkpoint started over with resume=; a
checkpoint that needs pickle refused everywhere without unpickling it; model.compile=true
(inductor) on the CPU.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

TESTS = Path(__file__).resolve().parent
HANG = 120.0  # seconds: a guard against a hang, never a figure


class StepLog(L.Callback):
    """A user's callback for `callbacks.extra`: appends `<global_step> <lr>` to `path` at the
    start of every training step (the learning rate that step uses)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        lr = trainer.optimizers[0].param_groups[0]["lr"]
        with open(self.path, "a") as f:
            f.write(f"{trainer.global_step} {lr!r}\n")


def step_log(path: Path) -> dict[int, float]:
    if not path.exists():
        return {}
    return {int(s): float(lr) for s, lr in (line.split() for line in path.read_text().splitlines() if line)}


def with_step_log(path: Path) -> list[str]:
    return [f"callbacks.extra=[{{_target_:test_promises.StepLog,path:'{path}'}}]"]


@pytest.fixture(scope="module")
def user_env() -> dict[str, str]:
    """What a user with a callback module of their own sets: its directory on PYTHONPATH."""
    return {"PYTHONPATH": os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p)}


def error_lines(stderr: str) -> list[str]:
    """stderr without Hydra/Lightning log lines: what the user is told."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("[")]


def wait_until(condition, proc: subprocess.Popen, what: str) -> None:
    start = time.monotonic()
    while not condition():
        assert proc.poll() is None, f"the run ended before {what}: exit {proc.returncode}"
        assert time.monotonic() - start < HANG, f"no {what} after {HANG:.0f} s: the run hangs"
        time.sleep(0.05)


def the_run_dir(cwd: Path) -> Path | None:
    found = sorted(p.parent for p in (cwd / "outputs").glob("*/*/.hydra"))
    return found[0] if len(found) == 1 else None


# ------------------------------------------------------------------ schedules, extra, trainer=cpu
WARMUP, STEPS, LR, MIN_RATIO = 3, 12, 2e-4, 0.1


@pytest.fixture(scope="module")
def cosine_run(commands, tiny_training, user_env, tmp_path_factory) -> tuple[Path, dict[int, float]]:
    """trainer=cpu, optim.schedule=cosine after a 3-step warm-up, a callback from callbacks.extra."""
    log = tmp_path_factory.mktemp("cosine") / "steps.log"
    ran = commands(
        "motion-rvq-train", *tiny_training, "trainer=cpu", f"trainer.max_steps={STEPS}",
        "trainer.val_check_interval=6", "optim.schedule=cosine", f"optim.warmup_steps={WARMUP}",
        f"optim.min_lr_ratio={MIN_RATIO}", f"optim.lr={LR}", *with_step_log(log), env=user_env,
    )  # fmt: skip
    return ran.run_dir, step_log(log)


def test_a_callback_given_in_callbacks_extra_runs_at_every_step(cosine_run):
    run_dir, steps = cosine_run
    assert sorted(steps) == list(range(STEPS))
    saved = (run_dir / "config.yaml").read_text()
    assert "test_promises.StepLog" in saved  # part of the run's config, so a resume has it too


def test_trainer_cpu_trains_on_the_cpu(cosine_run):
    import yaml

    run_dir, _ = cosine_run
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["trainer"]["accelerator"] == "cpu"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == STEPS
    state = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert all(v.device.type == "cpu" for v in state["state_dict"].values())


def test_the_warm_up_is_linear_and_the_cosine_schedule_follows_its_closed_form(cosine_run):
    _, steps = cosine_run
    for s, lr in steps.items():
        if s < WARMUP:
            want = LR * (s + 1) / WARMUP
        else:
            progress = (s - WARMUP) / (STEPS - WARMUP)
            want = LR * (MIN_RATIO + (1 - MIN_RATIO) * 0.5 * (1 + math.cos(math.pi * progress)))
        assert lr == pytest.approx(want, rel=1e-9), (s, lr, want)
    assert steps[WARMUP - 1] == pytest.approx(LR) and steps[STEPS - 1] < 0.15 * LR


def test_the_step_schedule_multiplies_by_gamma_at_each_milestone(commands, tiny_training, user_env, tmp_path):
    log = tmp_path / "steps.log"
    commands(
        "motion-rvq-train", *tiny_training, "trainer.max_steps=10", "trainer.val_check_interval=10",
        "optim.schedule=step", "optim.warmup_steps=2", "optim.milestones=[5,8]", "optim.gamma=0.5",
        f"optim.lr={LR}", *with_step_log(log), env=user_env, cwd=tmp_path / "cwd",
    )  # fmt: skip
    steps = step_log(log)
    want = {0: LR / 2, 1: LR, 2: LR, 3: LR, 4: LR, 5: LR / 2, 6: LR / 2, 7: LR / 2, 8: LR / 4, 9: LR / 4}
    assert steps == pytest.approx(want, rel=1e-9)


# --------------------------------------------------------------------------- eval and tokenize
@pytest.fixture(scope="module")
def checkpoint(cosine_run) -> Path:
    return cosine_run[0] / "checkpoints" / "last.ckpt"


def test_eval_with_random_crops_repeats_20_times_and_reports_their_interval(commands, checkpoint):
    ran = commands("motion-rvq-eval", f"ckpt_path={checkpoint}", "data=synthetic", "crop=random")
    result = json.loads((ran.run_dir / "eval.json").read_text())
    repeats = np.asarray(result["mpjpe_mm_repeats"])
    assert len(repeats) == 20 and len(set(repeats.tolist())) > 1  # each repeat its own crops
    assert result["mpjpe_mm"] == pytest.approx(float(repeats.mean()), rel=1e-9)
    assert result["mpjpe_mm_ci95"] > 0
    assert result["mpjpe_mm_ci95"] == pytest.approx(1.96 * float(repeats.std()) / math.sqrt(20), rel=1e-6)


SPLITS = ("train", "val", "all")


@pytest.fixture(scope="module")
def tokenized(commands, checkpoint) -> dict[str, Path]:
    """{split: the out_dir of `motion-rvq-tokenize ... split=<split> out_dir=tokens`}, relative to
    where the user is; the three commands run at once, each from its own empty directory."""
    ran = commands.together(*(
        ("motion-rvq-tokenize", f"ckpt_path={checkpoint}", "data=synthetic", "out_dir=tokens", f"split={split}")
        for split in SPLITS
    ))  # fmt: skip
    return {split: r.cwd / "tokens" for split, r in zip(SPLITS, ran, strict=True)}


@pytest.mark.parametrize("split", SPLITS)
def test_tokenize_writes_every_motion_of_the_split(tokenized, data_cache, split):
    from datamodules.dataset import read_split
    from motion_rvq.inference import load_tokens

    out = tokenized[split]
    index = json.loads((out / "index.json").read_text())
    data = data_cache / "synthetic"
    roles = ["train", "val", "test"] if split == "all" else [split]
    listed = {role: read_split(data, role) for role in roles}
    assert index["split"] == split
    assert sorted(index["names"]) == sorted(n for role in roles for n in listed[role])
    assert (
        len(index["names"]) == len(index["lengths"]) == len(index["splits"]) == sum(map(len, listed.values()))
    )
    for name, role in zip(index["names"], index["splits"], strict=True):
        assert name in listed[role]
    assert set(index["splits"]) == set(roles)
    assert sorted(p.stem for p in out.glob("*.npy")) == sorted(index["names"])
    for name, n in zip(index["names"][:3], index["token_lengths"][:3], strict=True):
        tokens = load_tokens(out / f"{name}.npy")
        assert tokens.dtype == np.int16 and tokens.shape == (6, n)


# --------------------------------------------------------------------------- data=kit
def test_data_kit_trains_on_a_kit_layout_directory(commands, tmp_path):
    from test_datamodule import write_motion_dir

    kit = tmp_path / "KIT-ML"
    write_motion_dir(kit, {"train": [80] * 8, "val": [70, 60], "test": [70, 60]}, dim=251)
    ran = commands(
        "motion-rvq-train", "data=kit", f"data.data_dir={kit}", "model.latent_dim=32", "model.hidden_dim=64",
        "model.num_embeddings=32", "data.batch_size=4", "data.num_workers=0", "trainer.max_steps=4",
        "trainer.val_check_interval=4", "callbacks.progress_bar=none", "callbacks.num_render_motions=1",
        cwd=tmp_path / "cwd",
    )  # fmt: skip
    metrics = json.loads((ran.run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == 4
    assert math.isfinite(metrics["val/mpjpe_mm"])
    state = torch.load(ran.run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["hyper_parameters"]["model"]["input_dim"] == 251
    assert state["state_dict"]["mean"].shape == (251,)
    assert np.load(kit / "Mean.npy").shape == (251,)  # computed from the train split and written


# --------------------------------------------------------------------------- SIGTERM and SIGKILL
def signalled_after_three_steps(commands, args: list[str], log: Path, cwd: Path, env: dict, signum: int):
    """`motion-rvq-train ARGS` with the step log, sent `signum` once three steps have started;
    (the process, its stdout, its stderr) once it has ended."""
    proc = commands.popen(
        "motion-rvq-train", *args, *with_step_log(log),
        cwd=cwd, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_until(lambda: len(step_log(log)) >= 3, proc, "three training steps")
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=HANG)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc, out, err


def test_sigterm_stops_after_the_running_step_with_a_checkpoint_at_that_step(
    commands, tiny_training, user_env, tmp_path
):
    log, cwd = tmp_path / "steps.log", tmp_path / "cwd"
    args = [*tiny_training, "trainer.max_steps=500", "trainer.val_check_interval=500",
            "callbacks.checkpoint.every_n_train_steps=1000"]  # fmt: skip
    proc, out, err = signalled_after_three_steps(commands, args, log, cwd, user_env, signal.SIGTERM)
    assert proc.returncode == 0, err[-3000:]
    run_dir = the_run_dir(cwd)
    started = max(step_log(log))
    state = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert state["global_step"] == metrics["step"] == started + 1 < 500  # the running step finished and saved
    assert metrics["status"] == "interrupted"
    assert "resume=" in out + err  # how to continue


def test_ctrl_c_stops_a_sweep_after_the_running_step_and_the_same_command_continues_it(
    commands, tiny_training, user_env, tmp_path
):
    """SIGINT (Ctrl-C) to a sweep: the running job stops after its step with its checkpoint
    ("interrupted", not failed), no later job starts, exit 130; rerunning the command resumes it."""
    log, cwd, sweep_dir = tmp_path / "steps.log", tmp_path / "cwd", tmp_path / "sweep"
    cwd.mkdir()
    args = ["-m", *tiny_training, "trainer.val_check_interval=300", "callbacks.checkpoint.every_n_train_steps=1000",
            "model.num_quantizers=1,2", f"hydra.sweep.dir={sweep_dir}"]  # fmt: skip
    proc, _, err = signalled_after_three_steps(
        commands, [*args, "trainer.max_steps=300"], log, cwd, user_env, signal.SIGINT
    )
    assert proc.returncode == 130, err[-3000:]
    metrics = json.loads((sweep_dir / "0" / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and metrics["step"] == max(step_log(log)) + 1 < 300
    assert "SIGINT" in metrics["note"] and not (sweep_dir / "1").exists()
    assert "stopped by SIGINT" in err and "rerun the same command to continue the sweep" in err
    again = commands("motion-rvq-train", *args, f"trainer.max_steps={metrics['step'] + 2}", cwd=cwd)
    assert "resuming the unfinished job" in again.stdout
    for job in ("0", "1"):
        done = json.loads((sweep_dir / job / "metrics.json").read_text())
        assert done["status"] == "completed" and done["step"] == metrics["step"] + 2


class CtrlCAfterTheFirstJob:
    """A Hydra callback (`+hydra.callbacks.<name>._target_=`): Ctrl-C to its own process as
    Hydra ends the sweep's first job, so that it lands in Hydra's code between two jobs; once
    (while `marker` does not exist)."""

    def __init__(self, marker: str) -> None:
        self.marker = Path(marker)

    def on_job_end(self, config, job_return, **kwargs) -> None:
        if not self.marker.exists():
            self.marker.touch()
            os.kill(os.getpid(), signal.SIGINT)

    def __getattr__(self, name: str):  # Hydra calls every other hook too
        return lambda *args, **kwargs: None


def test_ctrl_c_between_two_jobs_of_a_sweep_is_one_line_naming_the_sweep_dir_to_continue(
    commands, tiny_training, user_env, tmp_path
):
    """Ctrl-C where Hydra runs, between two jobs: one line, exit 130, not Hydra's traceback; it
    names the (time-stamped) sweep directory, and the command it gives continues the sweep."""
    callback = (
        f"+hydra.callbacks.ctrl_c={{_target_:test_promises.CtrlCAfterTheFirstJob,marker:'{tmp_path / 'm'}'}}"
    )
    args = ["-m", *tiny_training, "trainer.max_steps=2", "model.num_quantizers=1,2", callback]
    stopped = commands("motion-rvq-train", *args, env=user_env, check=False)
    assert stopped.returncode == 130, stopped.stderr[-3000:]
    assert "Traceback" not in stopped.stderr
    last = stopped.stderr.strip().splitlines()[-1]
    (sweep_dir,) = [p.relative_to(stopped.cwd) for p in (stopped.cwd / "multirun").glob("*/*")]
    assert last == (
        "motion-rvq-train: stopped by Ctrl-C (SIGINT); the jobs it completed are kept: "
        f"rerun the same command with hydra.sweep.dir={sweep_dir} to continue the sweep"
    )
    again = commands("motion-rvq-train", *args, f"hydra.sweep.dir={sweep_dir}", cwd=stopped.cwd, env=user_env)
    assert "already completed; skipped" in again.stdout
    assert f"sweep {sweep_dir}: 2 of 2 jobs completed" in again.stdout


class SignalAt(L.Callback):
    """A user's callback for `callbacks.extra`: sends SIGTERM to its own process as step `at`
    (counted from 0) starts, so that the signal lands in that very step."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.at:
            os.kill(os.getpid(), signal.SIGTERM)


def test_a_stop_in_a_step_with_a_validation_due_keeps_that_validation(
    commands, tiny_training, user_env, tmp_path
):
    """SIGTERM in step 8, where a validation is due: the run stops after that validation (which a
    resume does not repeat), so the resumed run's TensorBoard has every validation once and its
    best-checkpoint record knows a best saved there."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    common = [*tiny_training, "trainer.val_check_interval=4", "callbacks.checkpoint.every_n_train_steps=4"]
    stopped = commands(
        "motion-rvq-train", *common, "trainer.max_steps=12",
        "callbacks.extra=[{_target_:test_promises.SignalAt,at:7}]", env=user_env,
    )  # fmt: skip
    run = stopped.run_dir
    first = json.loads((run / "metrics.json").read_text())
    assert first["status"] == "interrupted" and first["step"] == 8 and "val/mpjpe_mm" in first
    commands("motion-rvq-train", f"resume={run}", env=user_env)  # its saved config has the callback
    shown = EventAccumulator(str(run / "tensorboard"))
    shown.Reload()
    assert [e.step for e in shown.Scalars("val/mpjpe_mm")] == [4, 8, 12]
    best = sorted((run / "checkpoints").glob("best-*.ckpt"))
    record = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["callbacks"]
    (record,) = [v for k, v in record.items() if k.startswith("ModelCheckpoint")]
    assert len(best) == 1 and record["best_model_path"] == str(best[0])


def test_a_run_killed_before_its_first_checkpoint_starts_over_with_resume(
    commands, tiny_training, user_env, tmp_path
):
    log, cwd = tmp_path / "steps.log", tmp_path / "cwd"
    proc = commands.popen(
        "motion-rvq-train", *tiny_training, "trainer.max_steps=1000", "trainer.val_check_interval=1000",
        "callbacks.checkpoint.every_n_train_steps=1000", *with_step_log(log),
        cwd=cwd, env={**os.environ, **user_env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_until(lambda: len(step_log(log)) >= 2, proc, "two training steps")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=HANG)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    run_dir = the_run_dir(cwd)
    assert run_dir is not None and not list(run_dir.glob("checkpoints/*.ckpt"))  # killed before any
    log.unlink()
    ran = commands("motion-rvq-train", f"resume={run_dir}", "trainer.max_steps=4", env=user_env)
    assert not (ran.cwd / "outputs").exists()  # in the same directory, no new one
    assert sorted(step_log(log)) == [0, 1, 2, 3]  # from the start
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == 4
    state = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["global_step"] == 4


# --------------------------------------------------------------------------- no unpickling
class OpensAFile:
    """Unpickling this object creates `marker` (pickle calls open(marker, "w")): a stand-in for
    the code a malicious checkpoint would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_checkpoint_that_needs_pickle_is_refused_everywhere_and_never_unpickled(
    commands, checkpoint, tiny_training, tmp_path
):
    from motion_rvq.inference import load_tokenizer
    from motion_rvq.training.checkpoints import CheckpointError

    marker = tmp_path / "unpickled"
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["extra"] = OpensAFile(marker)
    bad = tmp_path / "needs_pickle.ckpt"
    torch.save(ckpt, bad)
    run = tmp_path / "run"  # a run dir whose last.ckpt is that file
    shutil.copytree(checkpoint.parent.parent, run)
    config = run / "config.yaml"
    config.write_text(config.read_text().replace(str(checkpoint.parent.parent), str(run)))
    shutil.copy(bad, run / "checkpoints" / "last.ckpt")
    refused = dict(zip(("ckpt_path", "resume", "eval"), commands.together(
        ("motion-rvq-train", *tiny_training, f"ckpt_path={bad}"),
        ("motion-rvq-train", f"resume={run}", "trainer.max_steps=1000"),  # more steps: last.ckpt is read
        ("motion-rvq-eval", f"ckpt_path={bad}", "data=synthetic"),
        check=False,
    ), strict=True))  # fmt: skip
    for how, ran in refused.items():
        lines = error_lines(ran.stderr)
        assert ran.returncode != 0 and len(lines) == 1, (how, ran.stderr[-2000:])
        assert "pickle" in lines[0] and ("needs_pickle.ckpt" in lines[0] or "last.ckpt" in lines[0]), lines
        assert "Traceback" not in ran.stderr
    with pytest.raises(CheckpointError) as err:
        load_tokenizer(bad)
    assert str(bad) in str(err.value) and "pickle" in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()  # nothing was unpickled
    torch.load(bad, map_location="cpu", weights_only=False)  # the test can fail: pickle runs it
    assert marker.exists()


# --------------------------------------------------------------------------- torch.compile
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_model_compile_true_uses_inductor_on_the_cpu_with_the_same_outputs(tmp_path, monkeypatch):
    """The default backend, compiled for real (a cold cache under tmp_path): the whole step
    (forward and loss) in eval mode only, which keeps the compile to a few tens of seconds on 2 cores."""
    from torch._dynamo.utils import counters

    from motion_rvq.training.module import RVQVAEModule

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    tiny = dict(input_dim=263, output_dim=263, latent_dim=32, hidden_dim=64, num_embeddings=32)
    torch._dynamo.reset()
    counters.clear()
    try:
        compiled = RVQVAEModule(model={**tiny, "compile": True}, feature_dim=263)
        assert compiled.compile_backend == "inductor"
        compiled.configure_model()
        x = torch.randn(2, 263, 24)
        compiled.train()
        compiled._model_step(x, None, None)  # eager: initialises the codebooks
        plain = RVQVAEModule(model=tiny, feature_dim=263)
        plain.load_state_dict(compiled.state_dict())  # the same keys: strict
        compiled.eval()
        plain.eval()
        step = compiled._step_function()
        assert step is compiled._compiled_step
        with torch.no_grad():
            ours, theirs = step(x, None, None), plain._model_step(x, None, None)
        torch.testing.assert_close(ours[0], theirs[0], rtol=1e-4, atol=1e-5)  # the reconstruction
        torch.testing.assert_close(ours[1], theirs[1], rtol=1e-4, atol=1e-5)  # the loss
        assert counters["stats"]["unique_graphs"] >= 1  # the step went through dynamo
        assert any((tmp_path / "inductor").rglob("*.py"))  # and inductor wrote their kernels
    finally:
        torch._dynamo.reset()


def test_any_lightning_trainer_argument_is_set_as_trainer_arg(commands, tiny_training):
    """The README's `trainer.<arg>=` for a Trainer argument that conf/trainer does not list (no
    `+` needed); a key that is no Trainer argument is still one line and exit code 2."""
    ran, bad = commands.together(
        (
            "motion-rvq-train",
            *tiny_training,
            "trainer.max_steps=4",
            "trainer.accumulate_grad_batches=2",
            "logger.name=tb",
        ),
        ("motion-rvq-train", *tiny_training, "trainer.max_stepz=4"),
        check=False,
    )
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert "accumulate_grad_batches: 2\n" in (ran.run_dir / "config.yaml").read_text()
    assert json.loads((ran.run_dir / "metrics.json").read_text())["step"] == 4
    assert f"tensorboard --logdir {ran.run_dir / 'tb'}\n" in ran.stdout and (ran.run_dir / "tb").is_dir()
    assert bad.returncode == 2 and "unknown key 'max_stepz' in trainer" in bad.stderr


def test_paths_with_letters_outside_ascii_are_read_as_typed(commands, tiny_training, tmp_path):
    """`ckpt_path=/home/zoë/...` as the README's commands write it: Hydra's grammar refuses such a
    value unquoted (a lexer error); the commands quote it for Hydra."""
    here = tmp_path / "zoë"
    run = commands("motion-rvq-train", *tiny_training, "trainer.max_steps=2", cwd=here).run_dir
    evaluated = commands("motion-rvq-eval", f"ckpt_path={run}/checkpoints/last.ckpt", cwd=here)
    assert "eval.json" in evaluated.stdout and str(here) in evaluated.stdout
    again = commands("motion-rvq-train", f"resume={run}", "trainer.max_steps=3", cwd=here)
    assert json.loads((run / "metrics.json").read_text())["step"] == 3, again.stderr[-2000:]
