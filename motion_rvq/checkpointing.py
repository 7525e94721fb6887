"""Checkpoints that are always whole, load with `weights_only=True`, and fail with clear errors."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

from datamodules.io import atomic_write


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: unreadable, partial, or from another configuration."""


def load_checkpoint(
    path: str | os.PathLike, map_location: Any = "cpu", *, lightning: bool = True
) -> dict[str, Any]:
    """`torch.load(path, weights_only=True)`, with an error naming the file when it fails.

    lightning: also require a Lightning checkpoint (a dict with a 'state_dict').
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"checkpoint {path} does not exist (expected a .ckpt file written by motion-rvq-train)"
        )
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "weights_only" in str(e) or "Unsupported global" in str(e):
            reason = (
                "it needs pickle to load (arbitrary objects, not only tensors and primitives); "
                "motion-rvq never loads pickled checkpoints"
            )
        raise CheckpointError(
            f"checkpoint {path} cannot be read: {reason} (truncated, corrupted or not a "
            "motion-rvq checkpoint)"
        ) from None
    if lightning and (not isinstance(checkpoint, dict) or "state_dict" not in checkpoint):
        raise CheckpointError(f"checkpoint {path} has no 'state_dict': not a Lightning checkpoint")
    return checkpoint


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes each checkpoint beside its final name and renames it into place, after fsync.

    A file under a final checkpoint name is therefore always a whole checkpoint, also when the
    process is killed mid-write. Loads use `weights_only=True` and name the file on failure.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None
    ) -> None:
        atomic_write(path, lambda f: torch.save(checkpoint, f))

    def load_checkpoint(
        self, path: _PATH, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # Lightning also loads its own files through here (e.g. ddp_spawn's weights hand-over)
        return load_checkpoint(
            path, map_location=map_location if map_location is not None else "cpu", lightning=False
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
    return problems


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
    first = [directory / "last.ckpt", directory / "previous.ckpt"]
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
        path = Path(checkpoint_dir) / "last.ckpt"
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
