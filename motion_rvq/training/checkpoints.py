"""Everything about a run's checkpoints, in one place.

- Files: every checkpoint is written beside its final name and renamed into place
  (`AtomicCheckpointIO`), and read with `weights_only=True` with an error naming the file
  (`load_checkpoint`). A write that finds the disk full is `NoSpaceLeft`, naming the file and
  about how much room it needed; `no_space_left` recognises the other writes of a run
  (metrics.json, TensorBoard events) failing so.
- Which: `last.ckpt` every N steps, at the end and on SIGTERM, the one it replaces kept as
  `previous.ckpt` (`LastCheckpoint`); `best-stepNNNNNN.ckpt` by the monitored metric after each
  validation (`best_checkpoint`).
- Resume: which checkpoint `resume=<run dir>` continues from, and the fallback to the newest
  good one (`resume_checkpoint`); a checkpoint of another configuration is refused, naming the
  keys that differ (`check_compatible`).
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.distributed as dist
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

from motion_rvq import disk_full, distributed
from motion_rvq.atomic import atomic_write
from motion_rvq.config.schema import ConfigError
from motion_rvq.disk_full import NoSpaceLeft, checkpoint_bytes, is_disk_full
from motion_rvq.training.guard import NonFiniteLossError, nonfinite_state

CHECKPOINT_DIR = "checkpoints"
LAST_CKPT = "last.ckpt"
PREVIOUS_CKPT = "previous.ckpt"
BEST_CKPT = "best-step{step:06d}"  # ModelCheckpoint's filename pattern (no suffix)


def last_checkpoint(run_dir: str | os.PathLike) -> Path:
    """RUN_DIR/checkpoints/last.ckpt."""
    return Path(run_dir) / CHECKPOINT_DIR / LAST_CKPT


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: unreadable, partial, or from another configuration."""


def load_checkpoint(
    path: str | os.PathLike, map_location: Any = "cpu", *, lightning: bool = True
) -> dict[str, Any]:
    """`torch.load(path, weights_only=True)`, with an error naming the file when it fails.

    lightning: also require a Lightning checkpoint (a dict with a 'state_dict').
    """
    path = Path(path)
    if path.is_dir():
        inside = path if path.name == CHECKPOINT_DIR else path / CHECKPOINT_DIR  # a run's, or its run's
        raise CheckpointError(
            f"checkpoint {path} is a directory: expected a .ckpt file written by motion-rvq-train "
            f"(such as {inside / LAST_CKPT})"
        )
    if not path.is_file():
        raise CheckpointError(
            f"checkpoint {path} does not exist (expected a .ckpt file written by motion-rvq-train)"
        )
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if not _torch_file_start(path):  # a config.yaml, a metrics.json: no pickle in it at all
            reason = "it is neither a zip-format torch file nor a legacy torch pickle"
        elif "weights_only" in str(e) or "Unsupported global" in str(e):
            reason = (
                "it needs pickle to load (arbitrary objects, not only tensors and primitives); "
                "motion-rvq never loads pickled checkpoints"
            )
        elif "CUDA device" in str(e) and not torch.cuda.is_available():
            raise CheckpointError(
                f"checkpoint {path} cannot be loaded onto {map_location}: no CUDA device is available "
                "here (use the CPU: device=cpu, or map_location='cpu')"
            ) from None
        raise CheckpointError(
            f"checkpoint {path} cannot be read: {reason} (truncated, corrupted or not a "
            "motion-rvq checkpoint)"
        ) from None
    if lightning and (not isinstance(checkpoint, dict) or "state_dict" not in checkpoint):
        raise CheckpointError(f"checkpoint {path} has no 'state_dict': not a Lightning checkpoint")
    return checkpoint


def _torch_file_start(path: Path) -> bool:
    """Whether `path` begins as torch.save writes: a zip archive, or a legacy pickle (protocol 2+)."""
    try:
        with path.open("rb") as f:
            head = f.read(4)
    except OSError:
        return True  # let the load's own reason stand
    return head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"


def no_space_left(error: BaseException, run_dir: str | os.PathLike | None = None) -> NoSpaceLeft | None:
    """`error` as a NoSpaceLeft (`motion_rvq.disk_full`) if it is a write that found no space, the
    room needed at least a checkpoint's (`run_dir`'s last.ckpt, which the run writes next)."""
    return disk_full.no_space_left(error, last_checkpoint(run_dir) if run_dir is not None else None)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes each checkpoint beside its final name and renames it into place, after fsync.

    A file under a final checkpoint name is therefore always a whole checkpoint, also when the
    process is killed mid-write or the disk fills (`NoSpaceLeft`, the file under its final name
    left as it was). Loads use `weights_only=True` and name the file on failure.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None
    ) -> None:
        bad = nonfinite_state(checkpoint.get("state_dict") or {})
        if bad:  # a divergence the loss has not shown yet (it can stay finite while BatchNorm's
            # running statistics overflow): stop before the checkpoint would replace a good one
            shown = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
            raise NonFiniteLossError(
                f"the model's state is not finite at step {checkpoint.get('global_step', '?')} ({shown}): the "
                f"training diverged; {path} was not written, the checkpoints before it are untouched "
                "(lower optim.lr or enable gradient clipping)"
            )
        try:
            atomic_write(path, lambda f: torch.save(checkpoint, f))
        except (OSError, RuntimeError) as e:
            if not is_disk_full(e):
                raise
            raise NoSpaceLeft(path, checkpoint_bytes(checkpoint)) from e

    def load_checkpoint(
        self, path: _PATH, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # Lightning also loads its own files through here (e.g. ddp_spawn's weights hand-over)
        return load_checkpoint(
            path, map_location=map_location if map_location is not None else "cpu", lightning=False
        )


SOMETIMES_LOGGED = ("val/fid", "val/diversity")  # with an evaluator, every evaluator.every_n_val validations


class BestCheckpoint(L.pytorch.callbacks.ModelCheckpoint):
    """ModelCheckpoint that passes over a validation that did not log its monitor (val/fid, logged
    every evaluator.every_n_val validations) instead of failing the run."""

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.monitor is None or self.monitor in trainer.callback_metrics:
            super().on_validation_end(trainer, pl_module)
        elif not trainer.sanity_checking and not self.monitor.startswith(SOMETIMES_LOGGED):
            logged = sorted(k for k in trainer.callback_metrics if k.startswith(("val/", "train/")))
            raise ConfigError(
                f"callbacks.checkpoint.monitor={self.monitor!r}: this run logs no such metric, so no best "
                f"checkpoint could be chosen; expected one of {', '.join(logged)}"
            )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """A run directory moved or copied before it resumes: the record's paths are moved with it
        (ModelCheckpoint would drop the best score and keep a worse checkpoint beside the best)."""
        old, new = state_dict.get("dirpath"), self.dirpath
        if old and new and old != new:

            def moved(path: Any) -> Any:
                if isinstance(path, str) and path and Path(path).parent == Path(old):
                    return str(Path(new) / Path(path).name)
                return path

            state_dict = {
                **state_dict,
                "dirpath": new,
                "best_k_models": {moved(k): v for k, v in (state_dict.get("best_k_models") or {}).items()},
                **{
                    k: moved(state_dict.get(k))
                    for k in ("best_model_path", "kth_best_model_path", "last_model_path")
                },
            }
        super().load_state_dict(state_dict)
        self._adopt_later_best()

    def _adopt_later_best(self) -> None:
        """A best checkpoint on disk that the record does not know was saved by a validation after
        the checkpoint the run resumes from (a stop by a signal waits for a validation due at its
        step): it replaced the record's best, so it becomes the record (one best is kept)."""
        directory = Path(self.dirpath) if self.dirpath else None
        if directory is None or not directory.is_dir() or self.mode != "min":
            return
        for path in sorted(directory.glob(BEST_CKPT.split("{")[0] + "*.ckpt")):
            if str(path) in self.best_k_models:
                continue
            try:
                saved = load_checkpoint(path, lightning=False).get("callbacks") or {}
            except CheckpointError:
                continue
            record = next((v for k, v in saved.items() if str(k).startswith("ModelCheckpoint")), {})
            score = record.get("current_score")
            if score is not None and (self.best_model_score is None or score < self.best_model_score):
                self.best_model_score, self.best_model_path = score, str(path)
                self.best_k_models, self.kth_best_model_path, self.kth_value = (
                    {str(path): score},
                    str(path),
                    score,
                )

    def _should_remove_checkpoint(self, trainer: L.Trainer, previous: str, current: str) -> bool:
        """Also the best checkpoint a run resumed from (resume_fallback), which ModelCheckpoint
        keeps: one best in the directory, as the uninterrupted run has."""
        ours = self.dirpath is not None and Path(previous).parent == Path(self.dirpath)
        if ours and previous != current and Path(previous).name.startswith(BEST_CKPT.split("{")[0]):
            return True
        return super()._should_remove_checkpoint(trainer, previous, current)

    @property
    def state_key(self) -> str:
        """ModelCheckpoint's own key, so that checkpoints written before this class resume alike."""
        return "ModelCheckpoint" + super().state_key[len(type(self).__qualname__) :]


def best_checkpoint(run_dir: Path, monitor: str) -> L.pytorch.callbacks.ModelCheckpoint:
    """The best checkpoint by `monitor` (lower is better), chosen after each validation that logs it."""
    return BestCheckpoint(
        dirpath=str(run_dir / CHECKPOINT_DIR),
        filename=BEST_CKPT,
        auto_insert_metric_name=False,
        monitor=monitor,
        mode="min",
        save_top_k=1,
        save_last=False,  # last.ckpt is LastCheckpoint's
        every_n_train_steps=None,  # defaults: the best is chosen after each validation
        save_on_train_epoch_end=False,
    )


def save_best_if_none(trainer: L.Trainer, best: L.pytorch.callbacks.ModelCheckpoint, run_dir: Path) -> None:
    """A run validated only after `fit` (ModelCheckpoint saw no validation) still has its best."""
    if not best.best_model_path and trainer.global_step:
        name = BEST_CKPT.format(step=trainer.global_step)
        trainer.save_checkpoint(run_dir / CHECKPOINT_DIR / f"{name}.ckpt")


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


class LastCheckpoint(L.Callback):
    """Writes `last.ckpt` every `every_n_train_steps` steps, at the end of the last batch, and
    when SIGTERM arrives; the checkpoint it replaces is kept as `previous.ckpt`.

    Always at the end of a training batch: from there Lightning resumes loop progress exactly,
    also on an epoch's last batch (a save after `fit` returns, or on validation end, resumes one
    batch off). Independent of validation, unlike a monitored ModelCheckpoint, which defers its
    saves until the monitored metric exists.

    SIGTERM (what SLURM sends before preemption or at the time limit) and SIGINT (Ctrl-C): the
    handler only notes it; at the end of the batch that is running (after the rest of a running
    validation), the checkpoint is written, and `Preempted` is raised at the next batch's start,
    after a validation due at that step (which a resume does not repeat), which the entry point
    turns into an "interrupted" run (a second Ctrl-C stops at once, as Python's
    KeyboardInterrupt). Under DDP the ranks agree on it each step (one all-reduce of a flag, read
    one step later so that the host never waits for the device), so they stop at the same step,
    the one after the next. Lightning's own SIGTERM handling, which would stop without a checkpoint, is
    replaced for the duration of training.
    """

    def __init__(self, path: str | Path, every_n_train_steps: int) -> None:
        self.path = Path(path)
        self.previous = self.path.with_name(PREVIOUS_CKPT)
        self.every = int(every_n_train_steps)
        self.sigterm = False  # a stop was asked for (SIGTERM or SIGINT): `signal_name` says which
        self.signal_name = "SIGTERM"
        self.stopped_at: int | None = None
        self._ctrl_c = False
        self._old_handler: Any = None
        self._old_int_handler: Any = None
        self._agreed: distributed.AgreedLater | None = None  # DDP: the ranks' flags, one step old

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._agreed, self.stopped_at = None, None
        if threading.current_thread() is threading.main_thread():
            self._old_handler = signal.signal(signal.SIGTERM, self._on_sigterm)
            self._old_int_handler = signal.signal(signal.SIGINT, self._on_sigterm)

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        if signum == signal.SIGINT and self._ctrl_c:  # Ctrl-C again: do not wait for the batch end
            raise KeyboardInterrupt
        self._ctrl_c = self._ctrl_c or signum == signal.SIGINT
        if not self.sigterm:  # the first signal names the stop (ddp_spawn's ranks get two)
            self.signal_name = signal.Signals(signum).name
        self.sigterm = True

    def _restore_handler(self) -> None:
        if self._old_handler is not None:
            signal.signal(signal.SIGTERM, self._old_handler)
            self._old_handler = None
        if self._old_int_handler is not None:
            signal.signal(signal.SIGINT, self._old_int_handler)
            self._old_int_handler = None

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._restore_handler()

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        self._restore_handler()

    def _stop_requested(self, trainer: L.Trainer) -> bool:
        """Whether to stop at this step. Under DDP the ranks' flags of the step before, agreed
        with no wait for the device's queue (`distributed.AgreedLater`): a read of this step's
        would hold the host until the device has done all the work queued so far, every step."""
        if not (trainer.world_size > 1 and dist.is_available() and dist.is_initialized()):
            return self.sigterm
        stop = self._agreed is not None and self._agreed.read()
        self._agreed = distributed.AgreedLater(self.sigterm, trainer.strategy.root_device)
        return stop

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        step = trainer.global_step
        periodic = self.every > 0 and step % self.every == 0
        last = is_last_batch(trainer, batch_idx)
        stop = self._stop_requested(trainer)
        if periodic or last or stop:
            self.save(trainer)
        if stop and not last:  # stopped at the next batch's start: a validation due now runs first
            self.stopped_at = step

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        if self.stopped_at is not None:
            raise Preempted(f"{self.signal_name}: stopped at step {self.stopped_at} with {self.path} written")

    def save(self, trainer: L.Trainer) -> None:
        """last.ckpt, keeping the one it replaces as previous.ckpt. At every moment last.ckpt is
        a whole checkpoint: the old one is linked to previous.ckpt first, then the new one is
        renamed over last.ckpt."""
        if trainer.is_global_zero and self.path.is_file():
            keep_copy(self.path, self.previous)
        trainer.save_checkpoint(self.path, weights_only=False)


class Preempted(SystemExit):
    """Training stopped on SIGTERM or SIGINT after writing its checkpoint (a clean exit, code 0,
    like Lightning's own SIGTERM exit)."""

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
        try:
            shutil.copyfile(src, tmp)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            if is_disk_full(e):
                raise NoSpaceLeft(dst, src.stat().st_size) from e
            raise
    os.replace(tmp, dst)
