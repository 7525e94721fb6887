"""The training step's scalars, written to the run's loggers in one piece.

Lightning's `self.log` costs some 0.5-0.8 ms of host time per key and step (each call walks the
whole state of the key's result metric, Lightning-AI/pytorch-lightning#20388): for the 21 scalars
of a step here (the loss terms, the active depth, each layer's perplexity and usage, the learning
rate) that is about 15 ms per step on a CPU, more than a whole GPU step. So a step's device values
are stacked into one tensor (no host read), and every `trainer.log_every_n_steps` optimizer steps
the steps gathered are read back at once (one `.tolist()`) and written to every logger, each step
at its own step. The latest step's values are in `trainer.callback_metrics` as tensors straight
away, for the callbacks that read them there (checkpoint monitors, early stopping, the progress
bar, metrics.json).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class StepScalars:
    """Scalars recorded per optimizer step (`record`) and written to the loggers (`flush`)."""

    def __init__(self) -> None:
        # step -> (names of the device values, the values stacked, the host values)
        self._pending: dict[int, tuple[list[str], Tensor, dict[str, float]]] = {}

    def record(self, trainer: Any, step: int, device: dict[str, Tensor], host: dict[str, float]) -> None:
        """This step's scalars: `device`, 0-d tensors (kept on their device), and `host`, Python
        numbers. A step recorded twice (gradient accumulation) keeps its last values, as Lightning's
        on-step logging does."""
        names = list(device)
        values = torch.stack([v.detach().float().reshape(()) for v in device.values()])
        self._pending[step] = (names, values, dict(host))
        if trainer is not None:
            latest = dict(zip(names, values.unbind(), strict=True))
            latest |= {k: torch.tensor(float(v)) for k, v in host.items()}
            trainer.callback_metrics.update(latest)

    def flush(self, trainer: Any, before: int | None = None) -> None:
        """Write the steps recorded before step `before` (every one when None) to the trainer's
        loggers, with one read of their values back to the host, on global rank 0 only."""
        steps = sorted(s for s in self._pending if before is None or s < before)
        entries = [(s, *self._pending.pop(s)) for s in steps]
        if not entries or trainer is None or not trainer.loggers or not trainer.is_global_zero:
            return
        flat = torch.cat([values for _, _, values, _ in entries]).tolist()  # the one host read
        start = 0
        for step, names, _, host in entries:
            metrics = dict(zip(names, flat[start : start + len(names)], strict=True)) | host
            start += len(names)
            for logger in trainer.loggers:
                logger.log_metrics(metrics, step=step)
        for logger in trainer.loggers:
            logger.save()

    def due(self, trainer: Any, step: int) -> bool:
        """Whether the steps before `step` are to be written now: every `log_every_n_steps`
        optimizer steps, and when training stops."""
        every = max(int(getattr(trainer, "log_every_n_steps", 1) or 1), 1)
        return step % every == 0 or bool(getattr(trainer, "should_stop", False))
