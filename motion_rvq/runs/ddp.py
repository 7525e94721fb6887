"""The ranks of a DDP training run that a launcher starts as new processes of motion-rvq-train."""

from __future__ import annotations

import json
import os
import subprocess
import threading
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, read_write

# Set while a run trains with a DDP strategy whose launcher starts the other ranks as new
# processes of this command: they read the job's exact config from it instead of the command
# line, so under `-m` they run their one job, never the whole sweep again.
DDP_CHILD_ENV = "MOTION_RVQ_DDP_JOB"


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


class LaunchedRanks:
    """While the block runs: the job's resolved config in DDP_CHILD_ENV, for the ranks that a
    DDP launcher starts as new processes of this command (see `child_job`).

    Lightning's launcher leaves the ranks' variables (LOCAL_RANK, WORLD_SIZE, MASTER_PORT, ...)
    in this process and the process group open. After the block both are undone, so that the
    next job of a sweep run by this process launches its own ranks instead of waiting forever
    for the last job's. And Lightning builds the ranks' command line from Hydra's run.dir,
    which in a multirun is not the job's directory: it is set to the job's.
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
        if not self.launching:
            return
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
