"""The ranks of a DDP training run: the process-group timeout that bounds a rank's wait for the
others, a lost rank said as users need it, and the ranks that a launcher starts as new processes
of motion-rvq-train."""

from __future__ import annotations

import inspect
import json
import os
import re
import subprocess
import threading
from datetime import timedelta
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, read_write

# Set while a run trains with a DDP strategy whose launcher starts the other ranks as new
# processes of this command: they read the job's exact config from it instead of the command
# line, so under `-m` they run their one job, never the whole sweep again.
DDP_CHILD_ENV = "MOTION_RVQ_DDP_JOB"

# ddp_timeout_s=null: how long a rank waits in a collective for the others. On CPU (gloo) a lost
# rank then stops the run in two minutes; on GPUs (NCCL) torch's own default stands (30 min),
# which leaves room for the long first steps of compiled or large models.
GLOO_TIMEOUT_S = 120.0


def launched_as_rank_zero() -> bool:
    """False in a process that a launcher started as another rank than 0 (Lightning's DDP
    launcher, torchrun, SLURM tasks): such a process writes none of the run's files."""
    return all(os.environ.get(key, "0") == "0" for key in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK"))


def child_job() -> tuple[DictConfig, Path] | None:
    """(config, run dir) of the job this process trains as a rank a DDP launcher started; None
    in any other process."""
    payload = os.environ.get(DDP_CHILD_ENV)
    if not payload or os.environ.get("LOCAL_RANK", "0") == "0":
        return None
    job = json.loads(payload)
    return OmegaConf.create(job["config"]), Path(job["run_dir"])


def process_group_timeout(timeout_s: float | None, accelerator: Any) -> timedelta:
    """The `ddp_timeout_s` setting as a timeout; None: GLOO_TIMEOUT_S where the ranks talk
    through gloo (`accelerator` cpu, or auto without a GPU), torch's default through NCCL."""
    if timeout_s is not None:
        return timedelta(seconds=float(timeout_s))
    import torch
    from torch.distributed.constants import default_pg_timeout

    gloo = accelerator == "cpu" or (accelerator in (None, "auto") and not torch.cuda.is_available())
    return timedelta(seconds=GLOO_TIMEOUT_S) if gloo else default_pg_timeout


def with_timeout(trainer_kwargs: dict[str, Any], timeout: timedelta) -> dict[str, Any]:
    """Lightning Trainer arguments whose `strategy`, when it names a strategy that takes a
    process-group timeout (ddp, ddp_spawn, ddp_fork, fsdp, ...), is that strategy built with
    `timeout` (a spawning DDP one as `StoppableSpawnDDP`); other arguments are returned as they
    are."""
    from lightning.pytorch.strategies import DDPStrategy, StrategyRegistry

    name = trainer_kwargs.get("strategy")
    if not isinstance(name, str) or name not in StrategyRegistry:
        return trainer_kwargs
    entry = StrategyRegistry[name]
    strategy = entry["strategy"]
    if "timeout" not in inspect.signature(strategy).parameters:
        return trainer_kwargs
    if strategy is DDPStrategy and entry["init_params"].get("start_method", "popen") != "popen":
        from motion_rvq.runs.spawned import StoppableSpawnDDP  # ddp_spawn, ddp_fork: stopped by signals

        strategy = StoppableSpawnDDP
    return {**trainer_kwargs, "strategy": strategy(**entry["init_params"], timeout=timeout)}


class RankLost(RuntimeError):
    """A rank of a DDP run was lost (its process ended, hung, or its machine went away), so the
    others could not go on."""


# How gloo, the TCP store and NCCL say that the other end of a collective is gone or silent
# (gloo's timeout says only "Application timeout caused pair closure").
_COLLECTIVES = re.compile(r"gloo|nccl|c10d|ProcessGroup|pair closure", re.I)
_GONE = re.compile(
    r"connection (?:closed|reset) by peer|broken pipe|connection refused|failed to recv|"
    r"socket closed|communicator was aborted",
    re.I,
)
_SILENT = re.compile(r"timed out|timeout", re.I)


def lost_rank(
    error: BaseException, step: int, world: int, rank: int, timeout: timedelta, run_dir: Path
) -> RankLost | None:
    """`error` as a RankLost when it says that another rank of a `world`-rank run in `run_dir`
    was lost at `step` (seen from `rank`): a spawned rank that ended (ddp_spawn), or a collective
    whose peer closed the connection or did not answer within `timeout`; None for any other
    error. The message says which rank, what was seen, and how to continue."""
    why = _lost(error, step, world, rank, timeout) if world > 1 else None
    if why is None:
        return None
    return RankLost(f"{why}; continue from the last checkpoint with: motion-rvq-train resume={run_dir}")


def _lost(error: BaseException, step: int, world: int, rank: int, timeout: timedelta) -> str | None:
    import torch.distributed as dist
    import torch.multiprocessing as mp

    if isinstance(error, mp.ProcessExitedException):  # seen by ddp_spawn's main process: no step
        how = f"killed by {error.signal_name}" if error.signal_name else f"exit code {error.exit_code}"
        return f"rank {error.error_index} of {world} ended ({how})"
    if isinstance(error, mp.ProcessRaisedException):  # a spawned rank's own error
        rank = error.error_index
    text = str(error)
    if not (isinstance(error, dist.DistError) or _COLLECTIVES.search(text)):
        return None
    who = f"rank {1 - rank} of 2" if world == 2 else f"another of the {world} ranks"
    gone = _GONE.search(text)
    if gone:
        return (
            f"lost {who} at step {step}: the connection to it closed ({gone.group(0).lower()}); its "
            "process ended or its machine went away"
        )
    if _SILENT.search(text):
        return (
            f"lost {who} at step {step}: no answer within ddp_timeout_s={timeout.total_seconds():g} s "
            "(it hung, or its machine cannot be reached)"
        )
    return None


class LaunchedRanks:
    """While the block runs: the job's resolved config in DDP_CHILD_ENV, for the ranks that a
    DDP launcher starts as new processes of this command (see `child_job`).

    Lightning's launcher leaves the ranks' variables (LOCAL_RANK, WORLD_SIZE, MASTER_PORT, ...)
    in this process and the process group open. After the block both are undone, so that the
    next job of a sweep run by this process launches its own ranks instead of waiting forever
    for the last job's. And Lightning builds the ranks' command line from Hydra's run.dir,
    which in a multirun is not the job's directory: it is set to the job's.

    The process group is closed after the block in every rank, also in ranks that torchrun or
    SLURM started: what rank 0 computes alone after training (the final figures) must not wait
    for ranks that have ended.
    """

    KEYS = (DDP_CHILD_ENV, "MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "WORLD_SIZE")

    def __init__(self, cfg: DictConfig, run_dir: Path, ckpt_path: str | None, trainer: Any = None) -> None:
        job = OmegaConf.to_container(cfg, resolve=True)
        self.trainer = trainer
        job["ckpt_path"] = ckpt_path
        job["resume"] = None
        self.run_dir = run_dir
        self.value = json.dumps({"run_dir": str(run_dir), "config": job})
        self.launching = "LOCAL_RANK" not in os.environ  # else torchrun, SLURM or a parent started us
        self.saved: dict[str, str | None] = {}

    def __enter__(self) -> None:
        if not self.launching:
            return
        self.saved = {key: os.environ.get(key) for key in self.KEYS}
        os.environ[DDP_CHILD_ENV] = self.value
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            run = HydraConfig.get().run
            with read_write(run):
                run.dir = str(self.run_dir)

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if self.launching:
            self._end_launched_ranks(failed=exc_type is not None)
            for key, value in self.saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()

    def _end_launched_ranks(self, failed: bool) -> None:
        """Wait for the ranks this job launched (a moment, after a failure; then kill them), and
        stop Lightning's watcher of them, which SIGKILLs this whole process when one of them
        exits non-zero: a failed job of a sweep must not take the sweep down with it."""
        launcher = getattr(getattr(self.trainer, "strategy", None), "launcher", None)
        procs = [p for p in getattr(launcher, "procs", None) or [] if isinstance(p, subprocess.Popen)]
        for thread in threading.enumerate():
            if type(thread).__name__ == "_ChildProcessObserver":
                thread._child_processes = []  # its next check then finds nothing to watch and ends
        for proc in procs:
            try:
                proc.wait(timeout=15 if failed else 120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
