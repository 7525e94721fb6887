"""What the commands share: the config directory, required keys, one-line failures, and what a
command prints also written into its Hydra log file."""

from __future__ import annotations

import logging
import sys
import traceback
from pathlib import Path
from typing import NoReturn

from omegaconf import DictConfig

import motion_rvq.config.schema  # noqa: F401  (registers the structured configs that conf/ extends)
from motion_rvq.protocol import EvalConfigError

_PACKAGED_CONF = Path(__file__).resolve().parents[1] / "conf"  # an installed wheel's (pyproject.toml)
# else a checkout's or an editable install's conf/, beside the package
CONFIG_DIR = str(_PACKAGED_CONF if _PACKAGED_CONF.is_dir() else Path(__file__).resolve().parents[2] / "conf")


def require(cfg: DictConfig, key: str, example: str, command: str) -> str:
    """cfg[key] as a string, or an error saying how to pass it."""
    value = cfg.get(key)
    if value is None or str(value).strip() == "":
        raise EvalConfigError(f"{key} is required: {command} {key}={example} [overrides]")
    return str(value)


def report_failure(command: str, error: BaseException, run_dir: Path, traceback_log: bool = True) -> None:
    """One line on stderr naming the error; the traceback goes to run_dir/error.log."""
    log = run_dir / "error.log"
    where = ""
    try:
        if traceback_log:
            run_dir.mkdir(parents=True, exist_ok=True)
            log.write_text(traceback.format_exc())
            where = f" (traceback in {log})"
    except OSError:
        pass
    message = " ".join(str(error).split())
    said(f"{command} failed: {type(error).__name__}: {message}{where}", sys.stderr, logging.ERROR)


def said(text: str, stream=None, level: int = logging.INFO) -> None:
    """Print `text` (to stdout, or `stream`), and write it into the log files of the job Hydra
    runs (its train.log, eval.log), not a second time to the console: a log then ends as the
    command did (finished and where its results are, stopped, or failed)."""
    print(text, file=stream or sys.stdout)
    logger = logging.getLogger("motion_rvq")
    record = logger.makeRecord(logger.name, level, __file__, 0, text, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler) and level >= handler.level:
            handler.handle(record)


def fail(command: str, error: Exception, run_dir: Path) -> NoReturn:
    """Exit 1 with one line on stderr; the traceback goes to run_dir/error.log."""
    report_failure(command, error, run_dir)
    sys.exit(1)
