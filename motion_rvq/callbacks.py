"""Training concerns kept out of the model: metrics.json, exact resume of RNG states, media."""

from __future__ import annotations

import math
import os
import random
import shutil
import signal
import threading
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.distributed as dist

from datamodules.io import save_json_atomic

LAST_CKPT = "last.ckpt"
PREVIOUS_CKPT = "previous.ckpt"


def scalar_metrics(
    metrics: dict[str, Any], prefixes: tuple[str, ...] = ("train/", "val/")
) -> dict[str, float]:
    """The scalar entries of a Lightning metrics dict, as plain floats, sorted by name."""
    out = {}
    for key, value in metrics.items():
        if not key.startswith(prefixes):
            continue
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            value = value.item()
        if isinstance(value, (int, float)):
            out[key] = float(value) if math.isfinite(value) else str(value)
    return dict(sorted(out.items()))


def write_metrics(
    path: str | Path, status: str, step: int, metrics: dict[str, Any], error: str | None = None, **extra: Any
) -> None:
    """metrics.json of the contract: status, step, the metrics, and the error when failed."""
    payload: dict[str, Any] = {"status": status, "step": int(step), **scalar_metrics(metrics), **extra}
    if error is not None:
        payload["error"] = error
    save_json_atomic(path, payload)


class MetricsJson(L.Callback):
    """Writes `metrics.json` (status "running") when training starts (the step it starts from)
    and after every validation; the entry point writes the final "completed" or "failed" record."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.train_metrics: dict[str, Any] = {}

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        self.train_metrics = scalar_metrics(trainer.callback_metrics, ("train/",))

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            write_metrics(self.path, "running", trainer.global_step, {})

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        write_metrics(self.path, "running", trainer.global_step, self.collect(trainer))

    def collect(self, trainer: L.Trainer) -> dict[str, Any]:
        return {**self.train_metrics, **scalar_metrics(trainer.callback_metrics, ("val/",))}


class ValidateAtEnd(L.Callback):
    """Validation after the last training step too, inside the training loop, whatever
    `val_check_interval` says: the run's final figures are those of its final weights, logged
    at the final step, and the best checkpoint by the monitored metric is chosen among them (a
    run shorter than `val_check_interval` has one as well).

    Asking the trainer to stop after the last batch is what makes Lightning validate there (as
    it does for early stopping); the run ends at that step either way.
    """

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if is_last_batch(trainer, batch_idx):
            trainer.should_stop = True


def is_last_batch(trainer: L.Trainer, batch_idx: int) -> bool:
    """True at the end of the run's last training batch (`max_steps` reached, or the last batch
    of the last epoch)."""
    steps_done = trainer.max_steps > 0 and trainer.global_step >= trainer.max_steps
    epochs_done = (
        trainer.max_epochs is not None
        and trainer.max_epochs > 0
        and trainer.current_epoch >= trainer.max_epochs - 1
        and batch_idx + 1 >= trainer.num_training_batches
    )
    return steps_done or epochs_done


def rng_states() -> dict[str, Any]:
    """Every global RNG state, as tensors and primitives (loadable with weights_only=True)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 - the global state is what we save
    version, internal, gauss_py = random.getstate()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "python": {"version": version, "internal": list(internal), "gauss": gauss_py},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["kind"], keys, n["pos"], n["has_gauss"], n["gauss"]))  # noqa: NPY002
    p = states["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


class ExactResume(L.Callback):
    """Saves the global RNG states in each checkpoint and restores them when training resumes,
    right before the first resumed step, so a resumed run draws what the uninterrupted run drew
    (quantization dropout, dead-code restarts)."""

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def on_save_checkpoint(
        self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        checkpoint["rng_states"] = rng_states()

    def on_load_checkpoint(
        self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        self._pending = checkpoint.get("rng_states")

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._pending is not None:
            set_rng_states(self._pending)
            self._pending = None


class LastCheckpoint(L.Callback):
    """Writes `last.ckpt` every `every_n_train_steps` steps, at the end of the last batch, and
    when SIGTERM arrives; the checkpoint it replaces is kept as `previous.ckpt`.

    Always at the end of a training batch: from there Lightning resumes loop progress exactly,
    also on an epoch's last batch (a save after `fit` returns, or on validation end, resumes one
    batch off). Independent of validation, unlike a monitored ModelCheckpoint, which defers its
    saves until the monitored metric exists.

    SIGTERM (what SLURM sends before preemption or at the time limit): the handler only notes
    it; at the end of the batch that is running (after the rest of a running validation), the
    checkpoint is written and `Preempted` is raised, which the entry point turns into a clean
    exit. Under DDP the ranks agree on it each step (one all-reduce of a flag), so they stop at
    the same step. Lightning's own SIGTERM handling, which would stop without a checkpoint, is
    replaced for the duration of training.
    """

    def __init__(self, path: str | Path, every_n_train_steps: int) -> None:
        self.path = Path(path)
        self.previous = self.path.with_name(PREVIOUS_CKPT)
        self.every = int(every_n_train_steps)
        self.sigterm = False
        self.stopped_at: int | None = None
        self._old_handler: Any = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if threading.current_thread() is threading.main_thread():
            self._old_handler = signal.signal(signal.SIGTERM, self._on_sigterm)

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self.sigterm = True

    def _restore_handler(self) -> None:
        if self._old_handler is not None:
            signal.signal(signal.SIGTERM, self._old_handler)
            self._old_handler = None

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._restore_handler()

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        self._restore_handler()

    def _stop_requested(self, trainer: L.Trainer) -> bool:
        if trainer.world_size > 1 and dist.is_available() and dist.is_initialized():
            flag = torch.tensor([float(self.sigterm)], device=trainer.strategy.root_device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            return bool(flag.item())
        return self.sigterm

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        step = trainer.global_step
        periodic = self.every > 0 and step % self.every == 0
        last = is_last_batch(trainer, batch_idx)
        stop = self._stop_requested(trainer)
        if periodic or last or stop:
            self.save(trainer)
        if stop and not last:
            self.stopped_at = step
            raise Preempted(f"SIGTERM: stopped at step {step} with {self.path} written")

    def save(self, trainer: L.Trainer) -> None:
        """last.ckpt, keeping the one it replaces as previous.ckpt. At every moment last.ckpt is
        a whole checkpoint: the old one is linked to previous.ckpt first, then the new one is
        renamed over last.ckpt."""
        if trainer.is_global_zero and self.path.is_file():
            keep_copy(self.path, self.previous)
        trainer.save_checkpoint(self.path, weights_only=False)


class Preempted(SystemExit):
    """Training stopped on SIGTERM after writing its checkpoint (a clean exit, code 0, like
    Lightning's own SIGTERM exit)."""

    def __init__(self, message: str) -> None:
        super().__init__(0)
        self.message = message

    def __str__(self) -> str:
        return self.message


def keep_copy(src: Path, dst: Path) -> None:
    """`dst` becomes a whole copy of `src` in one rename (a hard link where the file system has
    them, else a copy), so a reader finds either the old `dst` or the new one."""
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
