"""TensorBoard with an HPARAMS entry per run, and the progress bar."""

from __future__ import annotations

from typing import Any

from lightning.pytorch.callbacks.progress import ProgressBar
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only

HP_METRICS = ("val/mpjpe_mm", "val/rec", "val/loss", "val/vel", "val/commit")


def flatten_config(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {"a.b": value}, values as TensorBoard accepts them (numbers, str, bool)."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_config(value, f"{name}."))
        elif isinstance(value, (int, float, str, bool)):
            flat[name] = value
        elif value is None:
            flat[name] = "null"
        else:
            flat[name] = str(value)
    return flat


class RunLogger(TensorBoardLogger):
    """TensorBoardLogger whose hyperparameters are the run's whole flattened config, declared in
    the HPARAMS tab with the validation metrics, so the jobs of a sweep compare there.

    Metric values come from the run's own scalars of the same tags (no extra sub-run).
    """

    def __init__(self, *args: Any, run_config: dict[str, Any] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._run_config = flatten_config({k: v for k, v in (run_config or {}).items() if k != "hydra"})
        self._hparams_written = False

    @rank_zero_only
    def log_hyperparams(self, params: Any = None, metrics: dict[str, Any] | None = None) -> None:
        super().log_hyperparams(params, metrics)  # keeps hparams.yaml as Lightning writes it
        if self._hparams_written:
            return
        from torch.utils.tensorboard.summary import hparams

        num_quantizers = int(self._run_config.get("model.num_quantizers", 0) or 0)
        metric_names = [*HP_METRICS, *(f"val/mpjpe_mm_depth{k}" for k in range(1, num_quantizers + 1))]
        exp, ssi, sei = hparams(self._run_config, dict.fromkeys(metric_names, 0.0))
        writer = self.experiment.file_writer
        for summary in (exp, ssi, sei):
            writer.add_summary(summary)
        self._hparams_written = True


class StepProgressBar(ProgressBar):
    """One rich bar over the whole run's optimizer steps (max_steps), with ETA, the loss, and
    the last validation MPJPE; step-based training has no meaningful epoch count."""

    def __init__(self) -> None:
        super().__init__()
        self._enabled = True
        self._progress = None
        self._task = None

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
        self._task = self._progress.add_task("train", total=total, completed=trainer.global_step, info="")

    def on_train_batch_end(
        self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if self._progress is None:
            return
        metrics = trainer.callback_metrics
        info = []
        if "train/loss" in metrics:
            info.append(f"loss {float(metrics['train/loss']):.4f}")
        if "val/mpjpe_mm" in metrics:
            info.append(f"val/mpjpe_mm {float(metrics['val/mpjpe_mm']):.1f}")
        self._progress.update(self._task, completed=trainer.global_step, info="  ".join(info))

    def on_train_end(self, trainer: Any, pl_module: Any) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=trainer.global_step)
            self._progress.stop()
            self._progress = None

    def on_exception(self, trainer: Any, pl_module: Any, exception: BaseException) -> None:
        self.on_train_end(trainer, pl_module)


def make_progress_bar(kind: str):
    """The progress bar callback for `callbacks.progress_bar` (rich | tqdm | none)."""
    if kind == "none":
        return None
    if kind == "tqdm":
        from lightning.pytorch.callbacks import TQDMProgressBar

        return TQDMProgressBar()
    if kind == "rich":
        return StepProgressBar()
    raise ValueError(f"callbacks.progress_bar={kind!r}: expected rich, tqdm or none")
