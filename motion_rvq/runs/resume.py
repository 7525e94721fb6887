"""A run directory met again: `resume=<run dir>` (the saved config, with the overrides that may
change), and a sweep job rerun by the same command (new, completed or unfinished)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from motion_rvq.atomic import save_text_atomic
from motion_rvq.config.resolvers import RUN_CONFIG, resume_dir_problem
from motion_rvq.config.schema import ConfigError
from motion_rvq.runs.sweeps import as_number, read_job
from motion_rvq.training.checkpoints import last_checkpoint

# Hydra's record of the run a directory holds (.hydra/{config,hydra,overrides}.yaml), copied
# here by its first session: Hydra rewrites those files for every command started there, also
# one refused for another config, which puts them back (`restore_hydra_record`)
HYDRA_RECORD = Path(".hydra") / "run"
HYDRA_FILES = (RUN_CONFIG, "hydra.yaml", "overrides.yaml")  # Hydra's config.yaml: the same name
WHERE_NOT_WHAT = ("paths.", "hydra.")  # config keys that say where a run is, not what it trains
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


def check_resume_dir(value: Any) -> None:
    """ConfigError naming `resume=value` and what is wrong where it names no earlier run."""
    problem = resume_dir_problem(value)
    if problem is not None:
        raise ConfigError(f"resume={value}: {problem}")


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
    differs between `cfg` and the `saved` config; a config group (`data=demo`) by the keys it
    changes; a group that sets keys across the config (`debug=smoke`, `experiment=...`, neither
    a key of the saved config nor of `cfg`) is a conflict as such: it cannot change on resume."""
    conflicts = []
    for key in override_keys(overrides):
        if key in RESUMABLE_OVERRIDES:
            continue
        if "." not in key and key not in saved and key not in cfg:
            conflicts.append(
                f"{key}: a config group that sets keys across the config: it cannot change on resume"
            )
            continue
        new = _plain(OmegaConf.select(cfg, key, default=None))
        old = _plain(OmegaConf.select(saved, key, default=None))
        if isinstance(new, dict) and isinstance(old, dict):
            new_flat, old_flat = _flat_dict(new, f"{key}."), _flat_dict(old, f"{key}.")
            conflicts += [
                f"{k}: saved {old_flat.get(k, '(nothing)')!r}, given {new_flat.get(k, '(nothing)')!r}"
                for k in sorted(set(new_flat) | set(old_flat))
                if k not in RESUMABLE_OVERRIDES and new_flat.get(k) != old_flat.get(k)
            ]
        elif new != old:
            conflicts.append(f"{key}: saved {old!r}, given {new!r}")
    return conflicts


def _flat_dict(node: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {"a.b": value} (lists are values)."""
    if not isinstance(node, dict):
        return {prefix[:-1]: node}
    out: dict[str, Any] = {}
    for key, value in node.items():
        out.update(_flat_dict(value, f"{prefix}{key}."))
    return out


def _flat(config: DictConfig) -> dict[str, Any]:
    return _flat_dict(OmegaConf.to_container(config, resolve=True))


def _resumable(key: str) -> bool:
    return key.startswith(WHERE_NOT_WHAT) or any(
        key == k or key.startswith(f"{k}.") for k in RESUMABLE_OVERRIDES
    )


def job_config_conflicts(cfg: DictConfig, saved: DictConfig) -> list[str]:
    """'key: saved X, given Y' for each key of the `saved` run's config that the job's config
    `cfg` gives another value or leaves out, whether the command line names it or not (a
    dropped override counts): the resumable keys and where the run is (paths) left out. Keys
    only `cfg` has (added by a later version) are not compared."""
    new, old = _flat(cfg), _flat(saved)
    return [
        f"{key}: saved {value!r}, given {new.get(key, '(nothing)')!r}"
        for key, value in old.items()
        if not _resumable(key) and (key not in new or new[key] != value)
    ]


def resume_config(cfg: DictConfig, run_dir: Path, overrides: list[str]) -> DictConfig:
    """The saved config of `run_dir`, with the command line's overrides that may change on resume.

    Any other override whose value differs from the saved run's is a conflict: one error lists
    every such key with both values.
    """
    saved_path = run_dir / RUN_CONFIG
    check_resume_dir(cfg.get("resume"))
    saved = OmegaConf.load(saved_path)
    conflicts = config_conflicts(cfg, saved, overrides)
    if conflicts:
        restore_hydra_record(run_dir)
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


def sweep_job_state(cfg: DictConfig, job_dir: Path) -> str:
    """What a sweep job finds in its directory when the sweep is run again: "new", "completed"
    (skip it) or "unfinished" (resume from its last.ckpt). A directory that holds a run of
    another config is an error, never overwritten."""
    saved_path = job_dir / RUN_CONFIG
    if not saved_path.is_file():
        return "new"
    conflicts = job_config_conflicts(cfg, OmegaConf.load(saved_path))
    if conflicts:
        restore_hydra_record(job_dir)
        raise RunDirConflict(
            f"{job_dir} already holds a run of another config (a different sweep in the same "
            "hydra.sweep.dir, or the same one with an override changed or left out?); nothing "
            "there was changed:\n  " + "\n  ".join(conflicts)
        )
    job = read_job(job_dir, job_dir.name)
    resumable = last_checkpoint(job_dir).is_file()
    if job.status == "completed":
        done = as_number(job.metrics.get("step"))
        more = done is not None and 0 < int(cfg.trainer.max_steps) and done < int(cfg.trainer.max_steps)
        return "unfinished" if more and resumable else "completed"
    return "unfinished" if resumable else "new"


def nothing_to_train(cfg: DictConfig, run_dir: Path) -> int | None:
    """The step of a completed run that `cfg` (its resume) asks nothing more of: trainer.max_steps
    at or below it, no checkpoint given to start from, and its final figures written (a run stopped
    in them has a "note" and resumes to compute them); else None."""
    job = read_job(run_dir, run_dir.name)
    done = as_number(job.metrics.get("step"))
    if job.status != "completed" or done is None or cfg.get("ckpt_path") or "note" in job.metrics:
        return None
    return int(done) if 0 < int(cfg.trainer.max_steps) <= int(done) else None


def save_run_config(cfg: DictConfig, run_dir: Path) -> None:
    """The run's resolved config, written once (a resumed run keeps the original), and a copy of
    Hydra's record of it (HYDRA_RECORD) where Hydra wrote one into the run directory."""
    path = run_dir / RUN_CONFIG
    if not path.exists():
        save_text_atomic(path, OmegaConf.to_yaml(cfg, resolve=True))
        for name in HYDRA_FILES:
            written = run_dir / ".hydra" / name
            if written.is_file() and not (run_dir / HYDRA_RECORD / name).exists():
                save_text_atomic(run_dir / HYDRA_RECORD / name, written.read_text())


def restore_hydra_record(run_dir: Path) -> None:
    """Put back the .hydra/ files of the run `run_dir` holds, which Hydra has just rewritten for a
    command that is refused there (runs from before this copy was kept: left as they are)."""
    for name in HYDRA_FILES:
        kept = run_dir / HYDRA_RECORD / name
        if kept.is_file():
            save_text_atomic(run_dir / ".hydra" / name, kept.read_text())
