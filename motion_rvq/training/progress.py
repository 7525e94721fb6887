"""The console's progress bars (`callbacks.progress_bar`): one rich bar over the run's optimizer
steps with the loss and the last validation MPJPE, the log lines kept above it, or Lightning's
tqdm bar with the loss."""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.callbacks.progress import ProgressBar


class StepProgressBar(ProgressBar):
    """One rich bar over the whole run's optimizer steps (max_steps), with ETA, the loss, and
    the last validation MPJPE; step-based training has no meaningful epoch count."""

    def __init__(self) -> None:
        super().__init__()
        self._enabled = True
        self._progress = None
        self._task = None
        self._routed = LogsAboveBar({})
        self._refreshed = float("-inf")

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        if not self._enabled or not trainer.is_global_zero:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        self._progress = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
            refresh_per_second=4,
        )
        self._progress.start()
        self._routed = LogsAboveBar.route()
        self._task = self._progress.add_task("train", total=total, completed=trainer.global_step, info="")

    def _refresh(self, trainer: Any) -> None:
        if self._progress is None:
            return
        metrics = trainer.callback_metrics
        info = []
        if "train/loss" in metrics:
            info.append(f"loss {float(metrics['train/loss']):.4f}")
        if "val/mpjpe_mm" in metrics:
            info.append(f"val/mpjpe_mm {float(metrics['val/mpjpe_mm']):.1f}")
        self._progress.update(self._task, completed=trainer.global_step, info="  ".join(info))

    def on_train_batch_end(
        self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        # the bar redraws 4 times a second: the loss is read back (a device sync) as often, not per step
        now = time.monotonic()
        if now - self._refreshed >= 0.25:
            self._refreshed = now
            self._refresh(trainer)

    def on_validation_end(self, trainer: Any, pl_module: Any) -> None:
        self._refresh(trainer)  # validation comes after the batch's update: show its figure now

    def on_train_end(self, trainer: Any, pl_module: Any) -> None:
        if self._progress is not None:
            self._refresh(trainer)
            self._progress.stop()
            self._progress = None
            self._routed.restore()

    def on_exception(self, trainer: Any, pl_module: Any, exception: BaseException) -> None:
        self.on_train_end(trainer, pl_module)


class LogsAboveBar:
    """While a rich bar is live on a terminal, log records are printed above it, each on its own
    line. Rich redirects sys.stdout and sys.stderr for that, but a logging handler (Hydra's
    console handler) keeps the stream it was given and would write onto the bar's line:
    `route()` points such handlers at rich's redirected streams, `restore()` undoes it."""

    def __init__(self, saved: dict[logging.StreamHandler, Any]) -> None:
        self.saved = saved

    @classmethod
    def route(cls) -> LogsAboveBar:
        proxies = {}
        for proxy in (sys.stdout, sys.stderr):
            original = getattr(proxy, "rich_proxied_file", None)  # set only while rich redirects
            if original is not None:
                proxies[id(original)] = proxy
        saved = {}
        loggers = [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]
        for log in loggers:
            for handler in getattr(log, "handlers", []):
                if (
                    isinstance(handler, logging.StreamHandler)
                    and not isinstance(handler, logging.FileHandler)
                    and id(handler.stream) in proxies
                ):
                    saved[handler] = handler.setStream(proxies[id(handler.stream)])
        return cls(saved)

    def restore(self) -> None:
        for handler, stream in self.saved.items():
            handler.flush()
            handler.setStream(stream)
        self.saved = {}


class LossTQDMProgressBar(TQDMProgressBar):
    """Lightning's tqdm bar with the latest training loss, read back when the bar redraws (every
    `refresh_rate` steps). The loss is not logged with `prog_bar=True`: Lightning would read every
    progress-bar value back at every step, whatever bar is shown."""

    def get_metrics(self, trainer: Any, pl_module: Any) -> dict[str, Any]:
        items = super().get_metrics(trainer, pl_module)
        loss = trainer.callback_metrics.get("train/loss")
        if loss is not None:
            items["loss"] = f"{float(loss):.4f}"
        return items


def make_progress_bar(kind: str):
    """The progress bar callback for `callbacks.progress_bar` (rich | tqdm | none)."""
    if kind == "none":
        return None
    if kind == "tqdm":
        return LossTQDMProgressBar()
    if kind == "rich":
        return StepProgressBar()
    raise ValueError(f"callbacks.progress_bar={kind!r}: expected rich, tqdm or none")
