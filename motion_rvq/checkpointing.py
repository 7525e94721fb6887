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
