"""Which checkpoint a resumed run starts from, and whether it fits the model: `resume=`'s choice
among a run's checkpoints (last.ckpt, else with `resume_fallback` the newest whole one that
fits), the mismatches that make a checkpoint another model's, and the step a checkpoint holds."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch

from motion_rvq.training.checkpoints import (
    CHECKPOINT_DIR,
    LAST_CKPT,
    PREVIOUS_CKPT,
    CheckpointError,
    load_checkpoint,
)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for key, value in d.items():
        out.update(_flatten(value, f"{prefix}{key}."))
    return {k.rstrip("."): v for k, v in out.items()}


def incompatibilities(checkpoint: dict[str, Any], module: torch.nn.Module, limit: int = 8) -> list[str]:
    """Why `checkpoint` cannot continue training `module`: the model config keys that differ
    (from the checkpoint's hyper_parameters), then the state_dict keys that are missing,
    unexpected or of another shape. Empty when it fits."""
    problems = []
    saved_hp = checkpoint.get("hyper_parameters") or {}
    current_hp = dict(getattr(module, "hparams", {}) or {})
    if isinstance(saved_hp.get("model"), dict) and isinstance(current_hp.get("model"), dict):
        old, new = _flatten(saved_hp["model"]), _flatten(current_hp["model"])
        for key in sorted(set(old) | set(new)):
            if old.get(key) != new.get(key):
                problems.append(f"model.{key}: checkpoint {old.get(key)!r}, config {new.get(key)!r}")
    saved = checkpoint.get("state_dict") or {}
    current = module.state_dict()
    shapes = [
        f"{k}: checkpoint {tuple(saved[k].shape)}, model {tuple(current[k].shape)}"
        for k in current
        if k in saved and isinstance(saved[k], torch.Tensor) and saved[k].shape != current[k].shape
    ]
    missing = [k for k in current if k not in saved]
    unexpected = [k for k in saved if k not in current]
    for label, keys in (("shape", shapes), ("missing", missing), ("unexpected", unexpected)):
        if keys:
            more = f" (+{len(keys) - limit} more)" if len(keys) > limit else ""
            problems.append(f"{label} state_dict keys: " + "; ".join(keys[:limit]) + more)
    if not problems:
        problems += other_statistics(saved, current)
    return problems


def other_statistics(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """The data statistics (the `mean`, `std` buffers) where those saved differ from those of the
    data the run reads now: its features would be normalised by the one and the checkpoint's
    reconstructions read back by the other."""
    differing = []
    for key in ("mean", "std"):
        old, new = saved.get(key), current.get(key)
        if isinstance(old, torch.Tensor) and isinstance(new, torch.Tensor) and old.shape == new.shape:
            if not torch.allclose(old.double(), new.double(), rtol=1e-5, atol=1e-7):
                differing.append(f"{key} (by up to {(old.double() - new.double()).abs().max().item():.3g})")
    if not differing:
        return []
    return [
        "the training data's statistics (Mean.npy, Std.npy in data.data_dir) are not the checkpoint's: "
        f"{' and '.join(differing)}; the data changed since it was written: put back the run's "
        "files, or start a new run"
    ]


def check_compatible(path: str | os.PathLike, checkpoint: dict[str, Any], module: torch.nn.Module) -> None:
    """CheckpointError naming the file and every mismatching key, if `checkpoint` (loaded from
    `path`) was written for another configuration than `module`'s."""
    problems = incompatibilities(checkpoint, module)
    if problems:
        raise CheckpointError(
            f"checkpoint {path} was written for another configuration: " + "; ".join(problems)
        )


def checkpoint_step(checkpoint: dict[str, Any]) -> int:
    return int(checkpoint.get("global_step", 0) or 0)


def resume_candidates(checkpoint_dir: str | os.PathLike) -> list[Path]:
    """A run's checkpoints in the order resume tries them: last.ckpt, previous.ckpt, then the
    others (the best ones), newest file first."""
    directory = Path(checkpoint_dir)
    first = [directory / LAST_CKPT, directory / PREVIOUS_CKPT]
    others = sorted(
        (p for p in directory.glob("*.ckpt") if p not in first),
        key=lambda p: p.stat().st_mtime,
        reverse=True,
    )
    return [p for p in first if p.is_file()] + others


def choose_resume_checkpoint(
    checkpoint_dir: str | os.PathLike, module: torch.nn.Module | None = None, fallback: bool = False
) -> tuple[Path | None, list[str]]:
    """The checkpoint to resume a run from, and what was wrong with those passed over.

    Without `fallback` that is last.ckpt, which must be whole and fit `module` (CheckpointError
    otherwise, saying how to fall back). With `fallback`, the newest (by step) readable and
    fitting one of `resume_candidates`. (None, []) when the run has written no checkpoint yet.
    """
    path, _, rejected = pick_resume_checkpoint(checkpoint_dir, module, fallback)
    return path, rejected


def pick_resume_checkpoint(
    checkpoint_dir: str | os.PathLike, module: torch.nn.Module | None = None, fallback: bool = False
) -> tuple[Path | None, int | None, list[str]]:
    """`choose_resume_checkpoint`, with the chosen checkpoint's step (each file is read once)."""
    candidates = resume_candidates(checkpoint_dir)
    if not candidates:
        return None, None, []
    if not fallback:
        path = Path(checkpoint_dir) / LAST_CKPT
        try:
            return path, _usable_step(path, module), []
        except CheckpointError as e:
            raise CheckpointError(
                f"{e}; resume_fallback=true resumes from the newest good checkpoint of the run instead "
                f"({', '.join(p.name for p in candidates if p != path) or 'there is none'})"
            ) from None
    good: list[tuple[int, Path]] = []
    rejected: list[str] = []
    for path in candidates:
        try:
            good.append((_usable_step(path, module), path))
        except CheckpointError as e:
            rejected.append(str(e))
    if not good:
        raise CheckpointError(f"no usable checkpoint in {checkpoint_dir}: " + " | ".join(rejected))
    step, path = max(good, key=lambda item: item[0])  # the first listed among equal steps
    return path, step, rejected


def _usable_step(path: Path, module: torch.nn.Module | None) -> int:
    """The step of the checkpoint at `path`; CheckpointError if it is unreadable or does not
    fit `module`."""
    checkpoint = load_checkpoint(path)
    if module is not None:
        check_compatible(path, checkpoint, module)
    return checkpoint_step(checkpoint)


def resume_checkpoint(
    run_dir: Path, module: Any, fallback: bool, rank_zero: bool = True
) -> tuple[str | None, int | None]:
    """The checkpoint that `resume=run_dir` continues from and its step (see
    `choose_resume_checkpoint`); (None, None), with a warning, when the run was stopped before
    its first checkpoint. A last.ckpt
    passed over by the fallback is renamed to last.ckpt.bad, so that it never becomes the
    previous.ckpt of a later save."""
    log = logging.getLogger(__name__)
    directory = run_dir / CHECKPOINT_DIR
    path, step, rejected = pick_resume_checkpoint(directory, module, fallback=fallback)
    if path is None:
        log.warning(
            "resume: %s holds no checkpoint yet (stopped before the first one); training from step 0",
            directory,
        )
        return None, None
    for problem in rejected:
        log.warning("resume_fallback: passed over %s", problem)
    last = directory / LAST_CKPT
    if path != last and last.is_file() and rank_zero:
        os.replace(last, last.with_name(f"{LAST_CKPT}.bad"))
    if rejected:
        log.warning("resume_fallback: resuming from %s (step %d)", path, step)
    elif path != last:
        log.warning("resume: %s is missing; resuming from %s (step %d)", last, path, step)
    return str(path), step


def remove_partial_writes(directory: Path) -> None:
    """Delete the temporary files of checkpoint writes that a kill interrupted (never a file
    under a final name: those are whole)."""
    for path in directory.glob(".*.tmp") if directory.is_dir() else []:
        path.unlink(missing_ok=True)


def saved_step(path: Path) -> int:
    """The step of a saved checkpoint (0 if there is none): after a spawn-launched fit
    (ddp_spawn) the main process's trainer has the trained weights back but not the loop's
    progress."""
    return checkpoint_step(load_checkpoint(path)) if path.is_file() else 0
