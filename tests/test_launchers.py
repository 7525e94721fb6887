"""Sweeps through Hydra's submitit launcher without SLURM: `+launcher=submitit_local` (the SLURM
config's twin on this machine) runs, stops on the signals a cluster sends and resumes for real;
`+launcher=slurm` renders its sbatch script up to the missing `sbatch`."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from cores import cores_each
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from motion_rvq.cli.common import CONFIG_DIR

TINY = ["debug=smoke", "callbacks.progress_bar=none"]
MAX_STEPS = 8
EVERY = 4  # periodic last.ckpt; a checkpoint at a step between two of them was written on a signal
LOCAL_SWEEP = [
    *TINY,
    f"trainer.max_steps={MAX_STEPS}",
    "trainer.val_check_interval=100",  # validated once, at the end
    f"callbacks.checkpoint.every_n_train_steps={EVERY}",
    "callbacks.num_render_motions=0",
    "eval_train_split=false",
    "model.num_quantizers=1,2",
    "+launcher=submitit_local",
]
SLURM_ONLY = {"partition", "signal_delay_s", "max_num_timeout"}  # conf/launcher/slurm.yaml's own keys


def statuses(sweep_dir: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(sweep_dir.glob("*/metrics.json"))}


def job_logs(sweep_dir: Path) -> set[Path]:
    """The stdout files of the submitit jobs run so far in the sweep."""
    return set((sweep_dir / ".submitit").glob("*/*_log.out"))


def text_of(paths: set[Path]) -> str:
    return "\n".join(p.read_text() for p in sorted(paths))


def ckpt_step(path: Path) -> int:
    return torch.load(path, weights_only=True, map_location="cpu")["global_step"]


def wait_for(condition, proc: subprocess.Popen, what: str, limit: float = 300) -> None:
    deadline = time.time() + limit  # a hang guard, not a figure
    while not condition():
        assert proc.poll() is None, f"the sweep ended before {what}"
        assert time.time() < deadline, f"no {what} after {limit} s"
        time.sleep(0.05)


class SignalAtStep(L.Callback):
    """Test-only (through `callbacks.extra`): sweep job n sends itself `signals[n]` at the end of
    step `step`, as a cluster would signal it from outside, but at a known step whatever the
    machine's speed. A resumed run starts past that step."""

    def __init__(self, step: int, signals: list[str]) -> None:
        self.step, self.signals = step, list(signals)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), getattr(signal, self.signals[int(Path(trainer.default_root_dir).name)]))


# job 0 gets submitit's signal before the time limit (SIGUSR2), job 1 a SIGTERM (a preemption)
SIGNALS = (
    f"callbacks.extra=[{{_target_:test_launchers.SignalAtStep,step:{EVERY + 1},signals:[SIGUSR2,SIGTERM]}}]"
)


@pytest.fixture(scope="module")
def signalled_sweep(tmp_path_factory, commands) -> dict:
    """A 2-job `-m ... +launcher=submitit_local` sweep whose jobs get the signals of a cluster
    between two periodic checkpoints (SignalAtStep); then the same command once more."""
    root = tmp_path_factory.mktemp("submitit")
    sw = root / "sw"
    argv = ["-m", *LOCAL_SWEEP, SIGNALS, f"hydra.sweep.dir={sw}"]
    tests = str(Path(__file__).resolve().parent)
    env = {"PYTHONPATH": os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH")) if p)}
    # the two jobs run at once here: each its half of the cores, as each SLURM job has cores of its own
    env["OMP_NUM_THREADS"] = str(cores_each(2))
    first = commands("motion-rvq-train", *argv, cwd=root / "cwd", check=False, env=env)
    first_logs = job_logs(sw)
    first = {
        "returncode": first.returncode,
        "stdout": first.stdout,
        "stderr": first.stderr,
        "statuses": statuses(sw),
        "logs": text_of(first_logs),
        "previous_0": ckpt_step(sw / "0" / "checkpoints" / "previous.ckpt"),
        "mtime_0": (sw / "0" / "metrics.json").stat().st_mtime_ns,
    }
    again = commands("motion-rvq-train", *argv, cwd=root / "cwd", check=False, env=env)
    return {
        "sw": sw,
        "first": first,
        "again": again,
        "again_logs": text_of(job_logs(sw) - first_logs),
        "statuses": statuses(sw),
    }


@pytest.mark.slow
def test_a_job_signalled_before_its_time_limit_stops_with_a_checkpoint_and_submitit_requeues_it(
    signalled_sweep,
):
    first, sw = signalled_sweep["first"], signalled_sweep["sw"]
    stopped = re.search(
        rf"{re.escape(str(sw / '0'))} stopped on SIGUSR2 at step (\d+) with last.ckpt written", first["logs"]
    )
    assert stopped, first["logs"][-3000:]
    step = int(stopped.group(1))
    assert EVERY < step < MAX_STEPS  # at the batch end after the signal, not a periodic checkpoint
    assert "Requeued job" in first["logs"]
    assert f"resuming the unfinished job in {sw / '0'}" in first["logs"]
    # the requeued job continued from that checkpoint (kept as previous.ckpt by the final save)
    assert first["previous_0"] == step
    assert first["statuses"]["0"]["status"] == "completed" and first["statuses"]["0"]["step"] == MAX_STEPS


@pytest.mark.slow
def test_a_submitit_sweep_with_a_sigterm_interrupted_job_exits_non_zero_naming_it(signalled_sweep):
    first, sw = signalled_sweep["first"], signalled_sweep["sw"]
    assert first["returncode"] == 1, first["stderr"][-3000:]
    assert f"sweep {sw}: 1 of 2 jobs completed, 1 not: 1 (interrupted)" in first["stdout"]
    job = first["statuses"]["1"]
    assert job["status"] == "interrupted" and EVERY < job["step"] < MAX_STEPS
    assert sorted(p.name for p in sw.iterdir() if p.is_dir() and not p.name.startswith(".")) == ["0", "1"]


@pytest.mark.slow
def test_rerunning_the_submitit_sweep_skips_the_completed_job_and_resumes_the_unfinished_one(
    signalled_sweep,
):
    again, sw, first = signalled_sweep["again"], signalled_sweep["sw"], signalled_sweep["first"]
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"sweep {sw}: 2 of 2 jobs completed" in again.stdout
    logs = signalled_sweep["again_logs"]
    assert f"{sw / '0'} is already completed; skipped" in logs
    assert f"resuming the unfinished job in {sw / '1'}" in logs
    assert (sw / "0" / "metrics.json").stat().st_mtime_ns == first["mtime_0"]  # not redone
    final = signalled_sweep["statuses"]["1"]
    assert final["status"] == "completed" and final["step"] == MAX_STEPS
    # it continued from the step SIGTERM stopped it at
    assert ckpt_step(sw / "1" / "checkpoints" / "previous.ckpt") == first["statuses"]["1"]["step"]


def launcher_config(*overrides: str) -> dict:
    """hydra.launcher of conf/train.yaml composed with `overrides`, unresolved."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="train", overrides=list(overrides), return_hydra_config=True)
    GlobalHydra.instance().clear()
    return {
        "launcher": OmegaConf.to_container(cfg.hydra.launcher, resolve=False),
        "callbacks": OmegaConf.to_container(cfg.hydra.callbacks, resolve=False),
    }


def test_the_local_twin_asks_for_what_the_slurm_jobs_ask_for_with_only_the_executor_differing():
    slurm = launcher_config("+launcher=slurm")
    local = launcher_config("+launcher=submitit_local")
    assert slurm["callbacks"] == local["callbacks"] and "requeue" in local["callbacks"]
    shared = {k: v for k, v in local["launcher"].items() if k != "_target_"}
    assert {k: slurm["launcher"][k] for k in shared} == shared
    assert shared["timeout_min"] == 1440 and shared["gpus_per_node"] == 1  # our values, not Hydra's defaults
    assert SLURM_ONLY <= set(slurm["launcher"]) and not SLURM_ONLY & set(local["launcher"])
    assert slurm["launcher"]["_target_"].endswith("SlurmLauncher")
    assert local["launcher"]["_target_"].endswith("LocalLauncher")
    # a setting given once reaches both
    tweaked = launcher_config("+launcher=submitit_local", "hydra.launcher.timeout_min=30")
    assert tweaked["launcher"]["timeout_min"] == 30


def test_the_slurm_launcher_renders_the_sbatch_parameters_asked_for(tmp_path, commands):
    """The real sweep command with +launcher=slurm, on a machine without SLURM: Hydra's submitit
    launcher and submitit build the job array's sbatch script and write it, then fail to find
    `sbatch`. `srun` is an empty stand-in on PATH, never run: submitit only checks that it exists."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "srun").chmod(0o755)
    sw = tmp_path / "sw"
    proc = commands(
        "motion-rvq-train", "-m", *TINY, "model.num_quantizers=1,2", "+launcher=slurm",
        "hydra.launcher.nodes=2", "hydra.launcher.tasks_per_node=4", "hydra.launcher.gpus_per_node=4",
        "hydra.launcher.partition=gpu", f"hydra.sweep.dir={sw}",
        check=False, env={"PATH": f"{bin_dir}{os.pathsep}{Path(sys.executable).parent}"},
    )  # fmt: skip
    assert proc.returncode != 0 and "No such file or directory: 'sbatch'" in proc.stderr, proc.stderr[-3000:]
    (script,) = (sw / ".submitit").glob(".submission_file_*.sh")
    flags = dict(re.findall(r"^#SBATCH --([\w-]+)=(.*)$", script.read_text(), re.M))
    expected = {
        "nodes": "2",
        "ntasks-per-node": "4",
        "gpus-per-node": "4",
        "signal": "USR2@120",
        "time": "1440",
        "cpus-per-task": "8",
        "mem": "32GB",
        "partition": "gpu",
        "array": "0-1%2",
    }
    assert {k: flags.get(k) for k in expected} == expected
    # each task runs submitit's job runner on the pickled launcher call
    assert (
        f"-m submitit.core._submit {sw / '.submitit' / '%j'}" in script.read_text().split("# command", 1)[1]
    )
