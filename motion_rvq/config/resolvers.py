"""OmegaConf resolvers that the configs in conf/ use; registered when `motion_rvq` is imported."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

RUN_CONFIG = "config.yaml"  # the run's resolved config, in its run directory


def unless_null(value: Any, default: Any) -> Any:
    """`${mrvq.unless_null:${key},default}`: the key's value, or `default` where it is null.

    (`oc.select` gives the default only for a missing key, and `resume: null` exists.)
    """
    return default if value is None else value


def resume_dir_problem(value: Any) -> str | None:
    """Why `resume=value` names no run to continue (None: it does): the directory of an earlier
    motion-rvq-train run is one holding its config.yaml."""
    text = "" if value is None else str(value)
    if not text.strip():
        return "expected the directory of an earlier motion-rvq-train run, got an empty value"
    path = Path(text)
    if not path.exists():
        return "no such directory (expected the directory of an earlier motion-rvq-train run)"
    if not path.is_dir():
        return "is a file, not a directory (expected the directory of an earlier motion-rvq-train run)"
    if path.resolve().name == ".hydra" and (path.resolve().parent / RUN_CONFIG).is_file():
        return f"Hydra's record of a run, not the run (did you mean resume={path.parent}?)"
    if not (path / RUN_CONFIG).is_file():
        parent = f"; did you mean resume={path.parent}?" if (path.parent / RUN_CONFIG).is_file() else ""
        return f"no {RUN_CONFIG} there (expected the directory of an earlier motion-rvq-train run{parent})"
    return None


def resume_run_dir(value: Any, default: Any) -> Any:
    """`${mrvq.resume_run_dir:${resume},default}` (hydra.run.dir): the run directory `resume`
    names, or `default` (a fresh output directory) where it names none, so that a mistyped
    `resume=` leaves no files anywhere it points (the command then says what is wrong)."""
    return default if value is None or resume_dir_problem(value) is not None else value


def register() -> None:
    if not OmegaConf.has_resolver("mrvq.unless_null"):
        OmegaConf.register_new_resolver("mrvq.unless_null", unless_null)
    if not OmegaConf.has_resolver("mrvq.resume_run_dir"):
        OmegaConf.register_new_resolver("mrvq.resume_run_dir", resume_run_dir)


register()
