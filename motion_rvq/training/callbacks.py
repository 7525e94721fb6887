"""Callbacks of a training run: metrics.json, the final validation, exact resume of the RNG
states, the process group ended before a spawned rank exits."""

from __future__ import annotations

import atexit
import math
import random
import re
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from motion_rvq.atomic import save_json_atomic
from motion_rvq.training.checkpoints import is_last_batch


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
        # the latest step's tensors, read back only when metrics.json is written
        self.train_metrics = {k: v for k, v in trainer.callback_metrics.items() if k.startswith("train/")}

    def state_dict(self) -> dict[str, Any]:
        # in the checkpoint: a run resumed at its last step (killed in its final validation)
        # trains no step that would give them again, and its metrics.json still has them; read
        # back in one piece, as the checkpoint reads the weights anyway
        tensors = {
            k: v for k, v in self.train_metrics.items() if isinstance(v, torch.Tensor) and v.numel() == 1
        }
        values = (
            torch.stack([v.detach().reshape(()).double() for v in tensors.values()]).tolist()
            if tensors
            else []
        )
        read = {**self.train_metrics, **dict(zip(tensors, values, strict=True))}
        return {"train_metrics": scalar_metrics(read, ("train/",))}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.train_metrics = dict(state_dict.get("train_metrics") or {})

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            write_metrics(self.path, "running", trainer.global_step, {})

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        write_metrics(self.path, "running", trainer.global_step, self.collect(trainer))

    def collect(self, trainer: L.Trainer) -> dict[str, Any]:
        return {
            **latest_layers(scalar_metrics(self.train_metrics, ("train/",))),
            **scalar_metrics(trainer.callback_metrics, ("val/",)),
        }


def latest_layers(train: dict[str, float]) -> dict[str, float]:
    """The step's `train/*` figures without those of the quantizer layers that quantization
    dropout left out of it (`train/<name>_q<i>` for i >= `train/active_quantizers`): Lightning
    keeps each such value from the last step that used the layer, which is not this step's."""
    active = train.get("train/active_quantizers")
    if active is None:
        return train
    out = {}
    for key, value in train.items():
        match = re.search(r"_q(\d+)$", key)
        if match is None or int(match.group(1)) < active:
            out[key] = value
    return out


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


class EndProcessGroupAtExit(L.Callback):
    """Destroys the process group when a rank's process exits (registered at the end of fit).

    A rank that Lightning's spawn launcher started (`trainer=ddp_cpu`: ddp_spawn on gloo) leaves
    the group to the interpreter's shutdown, where with torch 2.13 the process aborts about one
    time in five ("terminate called without an active exception", SIGABRT) and the launcher
    fails a run that completed. At exit the rank has sent Lightning its results; elsewhere
    (one process, or a group already destroyed by `motion_rvq.runs.ddp`) it does nothing."""

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            atexit.unregister(_destroy_process_group)  # once per process, however many fits
            atexit.register(_destroy_process_group)


def _destroy_process_group() -> None:
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
