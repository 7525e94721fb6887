"""Instrumentation for benchmarks/fault_injection.py: a Lightning callback that tells the
harness where the training run is, so that it can kill it at a chosen moment.

Given to a real `motion-rvq-train` through `callbacks.extra=[{_target_:fault_probe.FaultProbe}]`
(with this directory on PYTHONPATH). It appends one line per event to $FAULT_PROBE_LOG:
`step_start N`, `step_end N`, `val_start N`, `val_batch N`, `write NAME` (a file about to be
fsynced, i.e. written but not yet renamed to its final name). To make the kill land inside a
phase rather than after it, it holds each validation batch for $FAULT_PROBE_VAL_HOLD seconds
and each file write, between its write and its rename, for $FAULT_PROBE_WRITE_HOLD seconds.
It reads and changes nothing of the training: the weights of a probed run are bitwise those of
an unprobed one.
"""

from __future__ import annotations

import os
import time
from typing import Any

import lightning as L


class FaultProbe(L.Callback):
    def __init__(self) -> None:
        self.path = os.environ.get("FAULT_PROBE_LOG")
        self.val_hold = float(os.environ.get("FAULT_PROBE_VAL_HOLD", "0"))
        self.write_hold = float(os.environ.get("FAULT_PROBE_WRITE_HOLD", "0"))
        self._fsync = os.fsync
        if self.path:
            os.fsync = self._announced_fsync  # atomic_write: write, fsync (here), rename

    def _emit(self, event: str) -> None:
        if self.path:
            with open(self.path, "a") as f:
                f.write(f"{event} {time.monotonic():.6f}\n")

    def _announced_fsync(self, fd: int) -> None:
        self._fsync(fd)
        try:
            name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            name = "?"
        self._emit(f"write {name}")
        if name.endswith(".tmp"):
            time.sleep(self.write_hold)

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        self._emit(f"step_start {trainer.global_step}")

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        self._emit(f"step_end {trainer.global_step}")

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._emit(f"val_start {trainer.global_step}")

    def on_validation_batch_start(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._emit(f"val_batch {trainer.global_step}")
        time.sleep(self.val_hold)
