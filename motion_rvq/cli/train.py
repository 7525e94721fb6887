"""`motion-rvq-train` (and `python -m motion_rvq.train`): the Hydra app on conf/train.yaml.

Compose, check, train (`motion_rvq.training.fit.run_training`, which tests call in-process on a
composed config), write results, print where they are. A run directory met again (`resume=`, a
sweep rerun) is `motion_rvq.runs.resume`'s; the ranks a DDP launcher starts, `motion_rvq.runs.ddp`'s;
one job per run directory, `motion_rvq.runs.lock`'s.
"""

from __future__ import annotations

import logging
import os
import shlex
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from motion_rvq.cli.common import CONFIG_DIR, report_failure, said
from motion_rvq.config.checks import checked_hydra_main, validate_config
from motion_rvq.config.resolvers import RUN_CONFIG
from motion_rvq.config.schema import ConfigError
from motion_rvq.runs.ddp import child_job, launched_as_rank_zero
from motion_rvq.runs.lock import holding
from motion_rvq.runs.resume import (
    RunDirConflict,
    check_resume_dir,
    job_run_dir,
    nothing_to_train,
    restore_hydra_record,
    resume_config,
    save_run_config,
    sweep_job_state,
)
from motion_rvq.runs.sweeps import as_number, read_job, rerun_hint
from motion_rvq.training.checkpoints import (
    CHECKPOINT_DIR,
    CheckpointError,
    NoSpaceLeft,
    last_checkpoint,
)
from motion_rvq.training.fit import (
    METRICS_FILE,
    TRAIN_SPLIT_KEY,
    add_final_figures,
    record_failure,
    records_a_run,
    run_training,
)
from motion_rvq.training.resuming import pick_resume_checkpoint


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 60 else f"{seconds / 60:.1f} min"


def _summary(result: dict[str, Any], run_dir: Path, took: float, logger_name: str = "tensorboard") -> str:
    """The closing lines: where everything is, and what the two figures measure."""

    def figure(key: str) -> str:
        value = result.get(key)
        return f"{value:7.2f}" if isinstance(value, float) else "    n/a"

    lines = [
        f"motion-rvq-train finished in {_duration(took)} at step {result['step']}",
        f"  val/mpjpe_mm: {figure('val/mpjpe_mm')} mm  held out: the val split's motions, never trained on",
    ]
    if TRAIN_SPLIT_KEY in result:
        lines.append(
            f"  train split:  {figure(TRAIN_SPLIT_KEY)} mm  the same measure on the motions it trained on"
        )
    lines += [
        f"  checkpoints:  {run_dir / CHECKPOINT_DIR}",
        f"  tensorboard:  tensorboard --logdir {shlex.quote(str(run_dir / logger_name))}",
        f"  metrics:      {run_dir / METRICS_FILE}",
    ]
    return "\n".join(lines)


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    if cfg.get("resume") is not None:
        try:  # before the lock: a resume= that names no run writes nothing where it points
            if hydra_cfg.mode == RunMode.MULTIRUN:
                raise ConfigError(
                    f"resume={cfg.resume}: continues one run, not the jobs of a -m sweep (a sweep continues "
                    "when its own command is run again)"
                )
            check_resume_dir(cfg.resume)
        except ConfigError as e:
            report_failure("motion-rvq-train", e, Path(hydra_cfg.runtime.output_dir), traceback_log=False)
            sys.exit(1)
    run_dir = Path(
        os.path.abspath(job_run_dir(cfg, hydra_cfg.runtime.output_dir))
    )  # printed: absolute, as a new run's
    with one_job_in(run_dir):
        return train(cfg, run_dir, list(hydra_cfg.overrides.task), hydra_cfg.mode == RunMode.MULTIRUN)


@contextmanager
def one_job_in(run_dir: Path) -> Iterator[None]:
    """While the block runs, this job holds `run_dir`'s lock (`motion_rvq.runs.lock`); another
    job there already: one line naming it, exit code 1 (a sweep stops there). The ranks that a
    launcher started other than rank 0 take none: their job's launching rank holds it."""
    if not launched_as_rank_zero():
        yield
        return
    with holding(run_dir, "motion-rvq-train"):
        yield


def train(cfg: DictConfig, run_dir: Path, overrides: list[str], in_sweep: bool) -> float | None:
    """The job in `run_dir` (a new run, `resume=`, or a sweep job met again); the monitored
    figure, for a sweeper, or None."""
    start = time.perf_counter()
    try:
        if cfg.get("resume"):
            cfg = resume_config(cfg, run_dir, overrides)
            if (done := nothing_to_train(cfg, run_dir)) is not None:
                restore_hydra_record(run_dir)  # nothing of the run is touched
                said(f"motion-rvq-train: {run_dir} is already completed at step {done} (trainer.max_steps="
                     f"{cfg.trainer.max_steps}); nothing to train: a larger trainer.max_steps continues it")  # fmt: skip
                return monitored_value(cfg, read_job(run_dir, run_dir.name).metrics)
        else:
            absolute_data_dir(cfg)
            if in_sweep:
                state = sweep_job_state(cfg, run_dir)
                if state == "completed":
                    said(f"motion-rvq-train: {run_dir} is already completed; skipped")
                    return monitored_value(cfg, read_job(run_dir, run_dir.name).metrics)
                if state == "unfinished":
                    cfg.resume = str(run_dir)
                    said(f"motion-rvq-train: resuming the unfinished job in {run_dir}")
            elif (held := run_held_by(run_dir)) and not cfg.get("ckpt_path") and launched_as_rank_zero():
                restore_hydra_record(run_dir)
                where = "already holds a run" if held == run_dir else f"lies inside the run {held}"
                raise RunDirConflict(  # no failure record there: it is another run's place
                    f"hydra.run.dir={run_dir} {where} ({RUN_CONFIG} there); nothing was changed: "
                    f"continue it with motion-rvq-train resume={held}, or give another hydra.run.dir"
                )
        validate_config(cfg)
        if launched_as_rank_zero():
            save_run_config(cfg, run_dir)
        result = add_final_figures(cfg, run_dir, run_training(cfg, run_dir))
    except RunDirConflict as e:  # stop the whole sweep: every job would meet another run's files
        print(f"motion-rvq-train failed: {e}", file=sys.stderr)
        sys.exit(1)
    except Exception as e:
        writer = launched_as_rank_zero()  # the other ranks of torchrun or SLURM write nothing
        write = writer and may_record_failure(run_dir / METRICS_FILE, e)
        if writer and cfg.get("resume") and isinstance(e, (ConfigError, CheckpointError)):
            restore_hydra_record(run_dir)  # refused: Hydra's rewrite of the run's .hydra/ undone
        full = record_failure(run_dir / METRICS_FILE, e, run_dir, write=write)
        if full is not None:
            said(f"motion-rvq-train failed: {no_space_advice(full, run_dir)}", sys.stderr, logging.ERROR)
        else:
            traceback_log = writer and not isinstance(e, (ConfigError, CheckpointError))  # refusals: one line
            report_failure("motion-rvq-train", e, run_dir, traceback_log=traceback_log)
        if in_sweep:
            return None  # the sweep goes on; SweepStatus makes the sweep command exit non-zero
        sys.exit(1)
    if result["status"] == "interrupted":
        name = result.get("signal", "SIGTERM")
        again = (
            f"{rerun_hint()} to continue the sweep (completed jobs are skipped, this one resumes)"
            if in_sweep
            else f"continue with: motion-rvq-train resume={run_dir}"
        )
        written = "checkpoint written" if result.get("checkpoint_written") else "its last checkpoint kept"
        said(f"motion-rvq-train stopped by {name} at step {result['step']}; {written}; {again}", sys.stderr)
        stop_the_sweep_on(name, in_sweep)
        return None
    if launched_as_rank_zero():
        said(_summary(result, run_dir, time.perf_counter() - start, str(cfg.logger.name)))
    if result.get("signal"):  # in the final figures: the run is complete, the figures cut short
        said(f"motion-rvq-train: {result['note']}", sys.stderr, logging.WARNING)
        stop_the_sweep_on(result["signal"], in_sweep)
    return monitored_value(cfg, result)


def run_held_by(run_dir: Path) -> Path | None:
    """The run directory that `run_dir` is, or lies inside, or None: a new run goes into neither
    (inside one it would write into that run's TensorBoard run). `run_dir` is one where its
    RUN_CONFIG is; a directory above it, where a run's config, .hydra/ and metrics.json are."""
    if (run_dir / RUN_CONFIG).is_file():
        return run_dir
    for directory in run_dir.parents:
        if all((directory / name).exists() for name in (RUN_CONFIG, ".hydra", METRICS_FILE)):
            return directory
    return None


def stop_the_sweep_on(name: str, in_sweep: bool) -> None:
    """Exit where `name` (SIGINT, SIGTERM) means to stop everything: Ctrl-C always; SIGTERM in a
    sweep whose jobs run in this process (no later job may start)."""
    if name == "SIGINT" or (in_sweep and jobs_run_in_this_process()):
        sys.exit(130 if name == "SIGINT" else 143)


def absolute_data_dir(cfg: DictConfig) -> None:
    """A relative `data.data_dir` made absolute (from the directory the command runs in), as
    config.yaml and the checkpoint keep it: resume, eval and tokenize then find the data from
    anywhere."""
    data_dir = OmegaConf.select(cfg, "data.data_dir")
    if data_dir is not None and not Path(str(data_dir)).expanduser().is_absolute():
        cfg.data.data_dir = str(Path(str(data_dir)).expanduser().absolute())


def jobs_run_in_this_process() -> bool:
    """Whether Hydra's launcher runs the sweep's jobs one after another in this process (the
    basic launcher), so that a signal meant for the sweep reaches the job that is running only."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return False
    target = str(HydraConfig.get().launcher.get("_target_", ""))
    return target.endswith("BasicLauncher")


def may_record_failure(metrics_path: Path, error: Exception) -> bool:
    """Whether a failure before training (a refused config, resume or checkpoint) is written to
    `metrics_path`: where there is none yet, or where it records an earlier failure of the same
    kind; never over the record of a run that ran (completed, interrupted, running)."""
    if not metrics_path.is_file():
        return True
    return isinstance(error, ConfigError) and not records_a_run(metrics_path)


def monitored_value(cfg: DictConfig, metrics: dict[str, Any]) -> float | None:
    """What a sweeper (a search) minimises: the final value of the monitored metric
    (`callbacks.checkpoint.monitor`, val/mpjpe_mm by default); None when the job has none, or
    none that is finite (a failed job returns None too)."""
    return as_number(metrics.get(str(cfg.callbacks.checkpoint.monitor)))


def no_space_advice(full: NoSpaceLeft, run_dir: Path) -> str:
    """What a run stopped by a full disk tells its user: the file and the room it needed, what
    could not be recorded, the last good checkpoint and how to continue from it."""
    parts = [str(full)]
    if full.unwritten is not None:
        parts.append(f"{full.unwritten} could not be written either (it may still say 'running')")
    try:
        path, step, _ = pick_resume_checkpoint(run_dir / CHECKPOINT_DIR, fallback=True)
    except CheckpointError:
        path, step = None, None
    if path is None:
        parts.append("no checkpoint was written yet: free some space, then start the run again")
    else:
        fallback = "" if path == last_checkpoint(run_dir) else " resume_fallback=true"
        parts.append(
            f"the last good checkpoint is {path} (step {step}); free some space, then continue with: "
            f"motion-rvq-train resume={run_dir}{fallback}"
        )
    return "; ".join(parts)


# For a rank other than 0 that torchrun or SLURM started (every node runs the same command into
# the same run directory): Hydra writes neither .hydra/ nor train.log there; rank 0 writes those.
OTHER_RANK_HYDRA = (
    "hydra.output_subdir=null",
    "hydra.job_logging.root.handlers=[console]",
    "~hydra.job_logging.handlers.file",
)


def cli() -> None:
    """`motion-rvq-train`: a rank started by a DDP launcher trains its job (the launching rank's
    exact config and run dir, whatever the command line says); otherwise the command line's keys
    are checked (one line per mistake) and Hydra runs `main` (in a rank other than 0 that torchrun
    or SLURM started, writing nothing into the run directory: OTHER_RANK_HYDRA)."""
    job = child_job()
    if job is None:
        if not launched_as_rank_zero():
            sys.argv += OTHER_RANK_HYDRA
        checked_hydra_main("motion-rvq-train", CONFIG_DIR, "train", main)
        return
    try:
        run_training(*job)
    except Exception as e:
        rank = os.environ.get("LOCAL_RANK", "?")
        print(
            f"motion-rvq-train (rank {rank}) failed: {type(e).__name__}: {' '.join(str(e).split())}",
            file=sys.stderr,
        )
        sys.exit(1)
