"""A sweep job that Hydra's submitit launcher runs (`+launcher=slurm`, `+launcher=submitit_local`),
signalled before its time limit or at a preemption: it stops at a batch end with its checkpoint
written, then submitit requeues it.

Submitit asks SLURM for a signal before the time limit (`--signal=USR2@<signal_delay_s>`; the
local executor sends it `signal_delay_s`, 30 s, before its timeout). Its own handler checkpoints
the launcher's call and requeues the job at once, wherever training is: the steps since the last
periodic `last.ckpt` are lost. `RequeueAfterCheckpoint` goes in between: during training the
signal asks `LastCheckpoint` for its SIGTERM stop (at the end of the running batch, `last.ckpt`
written, metrics.json "interrupted"), and when the job has returned, submitit's handler requeues
it; the requeued job finds its directory unfinished and resumes from that `last.ckpt`. Outside
training (setting up, the final evaluation) submitit's handler runs at once, as without it.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from motion_rvq.runs.ddp import launched_as_rank_zero
from motion_rvq.runs.resume import job_run_dir
from motion_rvq.runs.sweeps import read_job
from motion_rvq.training.checkpoints import LastCheckpoint


@dataclass
class _JobSignal:
    """This process's job: submitit's handler of its requeue signal, and whether it came."""

    number: int = 0
    submitit_handler: Any = None
    received: bool = False


# Kept here, not on the callback: submitit pickles the launcher, and the callbacks with it, to requeue.
_job = _JobSignal()


def requeue_signal() -> int:
    """The signal submitit's jobs get before the time limit (USR2, or $SUBMITIT_PREEMPT_SIGNAL)."""
    from submitit.core.job_environment import JobEnvironment

    return int(getattr(signal, "SIG" + JobEnvironment.USR_SIG))


def training_stop_handler() -> Any:
    """The SIGTERM handler of a `LastCheckpoint` while it trains (stop at the batch end with
    last.ckpt written); None when no training runs in this process."""
    handler = signal.getsignal(signal.SIGTERM)
    return handler if isinstance(getattr(handler, "__self__", None), LastCheckpoint) else None


def _on_requeue_signal(signum: int, frame: Any) -> None:
    _job.received = True
    stop = training_stop_handler()
    if stop is not None:
        stop(signal.SIGTERM, frame)
    else:
        _job.submitit_handler(signum, frame)


class RequeueAfterCheckpoint(Callback):
    """Hydra callback for jobs run by submitit: the signal before the time limit stops training
    with `last.ckpt` written, then submitit requeues the job (see the module's docstring).
    Does nothing in a process that submitit did not start."""

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        if not os.environ.get("SUBMITIT_EXECUTOR"):
            return
        number = requeue_signal()
        handler = signal.getsignal(number)
        if not callable(handler):  # submitit's handler is not there: leave the signal alone
            return
        _job.number, _job.submitit_handler, _job.received = number, handler, False
        signal.signal(number, _on_requeue_signal)

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        if _job.submitit_handler is None:
            return
        handler, received = _job.submitit_handler, _job.received
        signal.signal(_job.number, handler)
        _job.submitit_handler = None
        run_dir = job_run_dir(config, config.hydra.runtime.output_dir)
        if not received or not launched_as_rank_zero():
            return
        job = read_job(run_dir, run_dir.name)
        if job.status != "interrupted":  # completed meanwhile, or failed: nothing to continue
            return
        from submitit.core.utils import UncompletedJobError

        step = job.metrics.get("step", "?")
        name = signal.Signals(_job.number).name
        print(f"motion-rvq-train: {run_dir} stopped on {name} at step {step} with last.ckpt written")
        try:
            handler(_job.number, None)  # submitit: save the launcher's call, requeue the job, exit
        except UncompletedJobError as e:
            print(
                f"motion-rvq-train: {run_dir} was not requeued ({e}): rerun the same command to continue it"
            )
