"""A run directory met again: `resume=<run dir>` (the saved config, with the overrides that may
change), and a sweep job rerun by the same command (new, completed or unfinished)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from motion_rvq.atomic import save_text_atomic
from motion_rvq.config.schema import ConfigError
from motion_rvq.runs.sweeps import read_job
from motion_rvq.training.checkpoints import last_checkpoint

RUN_CONFIG = "config.yaml"  # the run's resolved config, in its run directory
RESUMABLE_OVERRIDES = (
    "trainer.max_steps",
    "trainer.max_epochs",
    "trainer.val_check_interval",
    "resume",
    "resume_fallback",
    "ckpt_path",
    "callbacks.extra",
    "model.compile",
    "data.num_workers",
    "data.resident",
    "callbacks.progress_bar",
    "eval_train_split",
    "ddp_timeout_s",
)


class RunDirConflict(ConfigError):
    """The run directory holds a run of another config: nothing there may be touched."""


def job_run_dir(cfg: DictConfig, output_dir: str | Path) -> Path:
    """The directory a training job works in: `resume=`'s run directory, else Hydra's output
    directory for the job (`output_dir`)."""
    return Path(cfg.resume) if cfg.get("resume") else Path(output_dir)


def override_keys(overrides: Sequence[str]) -> list[str]:
    """The config keys that command-line overrides set (`+`, `++`, `~` dropped), hydra.* left out."""
    keys = [item.split("=", 1)[0].lstrip("+~") for item in overrides]
    return [key for key in keys if not key.startswith("hydra.")]


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def config_conflicts(cfg: DictConfig, saved: DictConfig, overrides: list[str]) -> list[str]:
    """'key: saved X, given Y' for each override (other than the resumable ones) whose value
    differs between `cfg` and the `saved` config."""
    conflicts = []
    for key in override_keys(overrides):
        if key in RESUMABLE_OVERRIDES:
            continue
        new = _plain(OmegaConf.select(cfg, key, default=None))
        old = _plain(OmegaConf.select(saved, key, default=None))
        if new != old:
            conflicts.append(f"{key}: saved {old!r}, given {new!r}")
    return conflicts


def resume_config(cfg: DictConfig, run_dir: Path, overrides: list[str]) -> DictConfig:
    """The saved config of `run_dir`, with the command line's overrides that may change on resume.

    Any other override whose value differs from the saved run's is a conflict: one error lists
    every such key with both values.
    """
    saved_path = run_dir / RUN_CONFIG
    if not saved_path.is_file():
        raise ConfigError(
            f"resume={run_dir}: no {RUN_CONFIG} there (expected the directory of an earlier "
            "motion-rvq-train run)"
        )
    saved = OmegaConf.load(saved_path)
    conflicts = config_conflicts(cfg, saved, overrides)
    if conflicts:
        raise ConfigError(
            f"resume={run_dir}: overrides conflict with the saved run's config ({saved_path}); "
            "remove them or start a new run:\n  " + "\n  ".join(conflicts)
        )
    keys = override_keys(overrides)
    for key in keys:
        if key in RESUMABLE_OVERRIDES and key not in ("resume", "ckpt_path"):
            OmegaConf.update(saved, key, OmegaConf.select(cfg, key), force_add=True)
    saved.resume = str(run_dir)
    saved.ckpt_path = cfg.get("ckpt_path")  # given explicitly; else the run's own checkpoints
    if "resume_fallback" in keys:
        saved.resume_fallback = cfg.get("resume_fallback")
    return saved


def sweep_job_state(cfg: DictConfig, job_dir: Path, overrides: list[str]) -> str:
    """What a sweep job finds in its directory when the sweep is run again: "new", "completed"
    (skip it) or "unfinished" (resume from its last.ckpt). A directory that holds a run of
    another config is an error, never overwritten."""
    saved_path = job_dir / RUN_CONFIG
    if not saved_path.is_file():
        return "new"
    conflicts = config_conflicts(cfg, OmegaConf.load(saved_path), overrides)
    if conflicts:
        raise RunDirConflict(
            f"{job_dir} already holds a run of another config (a different sweep in the same "
            "hydra.sweep.dir?):\n  " + "\n  ".join(conflicts)
        )
    if read_job(job_dir, job_dir.name).status == "completed":
        return "completed"
    return "unfinished" if last_checkpoint(job_dir).is_file() else "new"


def save_run_config(cfg: DictConfig, run_dir: Path) -> None:
    """The run's resolved config, written once (a resumed run keeps the original)."""
    path = run_dir / RUN_CONFIG
    if not path.exists():
        save_text_atomic(path, OmegaConf.to_yaml(cfg, resolve=True))
