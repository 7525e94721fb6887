"""Ranks that Lightning's spawn launcher starts (`trainer=ddp_cpu`: ddp_spawn), stopped by a
signal as one process is: after the running step, with `last.ckpt` written, and the stop
recorded by the launching process.

Lightning's launcher leaves three gaps there. SIGTERM to the launching process (`kill`,
`timeout`, a container's stop) killed it at once while its ranks trained on, so metrics.json
said "running" for good. A stop of the ranks themselves (SIGTERM to them, Ctrl-C) ended them
without a result, and the launching process waited for one forever, or (Ctrl-C) recorded the
stop before the ranks had written their checkpoint. Here the launching process passes the
signal on to its ranks and waits for them; rank 0 sends back where they stopped.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.strategies.launchers.multiprocessing import _MultiProcessingLauncher

from motion_rvq.training.callbacks import MetricsJson
from motion_rvq.training.checkpoints import LastCheckpoint, Preempted


class RanksStopped(Preempted):
    """The spawned ranks stopped on a signal: rank 0's step, the signal, the latest training
    scalars, and whether `last.ckpt` was written at that step (not after a second Ctrl-C)."""

    def __init__(
        self, message: str, step: int | None, signal_name: str, metrics: dict[str, float], written: bool
    ) -> None:
        super().__init__(message)
        self.step, self.signal_name, self.metrics, self.written = step, signal_name, metrics, written

    def __reduce__(self) -> tuple[Any, ...]:  # through the launcher's queue
        return RanksStopped, (self.message, self.step, self.signal_name, self.metrics, self.written)


class StoppableSpawnLauncher(_MultiProcessingLauncher):
    """Lightning's spawn launcher with the signal handling of the module's docstring."""

    def launch(self, function: Any, *args: Any, trainer: Any = None, **kwargs: Any) -> Any:
        with self._passing_signals_on():
            return super().launch(function, *args, trainer=trainer, **kwargs)

    def _recover_results_in_main_process(self, worker_output: Any, trainer: Any) -> None:
        if isinstance(worker_output, RanksStopped):
            raise worker_output
        super()._recover_results_in_main_process(worker_output, trainer)

    def _wrapping_function(self, process_idx: int, trainer: Any, function: Any, *rest: Any) -> None:
        try:
            super()._wrapping_function(process_idx, trainer, function, *rest)
        except (Preempted, KeyboardInterrupt) as stop:
            from lightning.pytorch.trainer.call import _interrupt

            _interrupt(trainer, stop)  # what Lightning does in one process: callbacks, loggers
            trainer._teardown()
            if process_idx == 0:
                rest[2].put(stopped_ranks(trainer, stop))  # (args, kwargs, return_queue, ...)
            if torch.distributed.is_initialized():  # not left to the interpreter's exit (it aborts)
                torch.distributed.destroy_process_group()

    @contextmanager
    def _passing_signals_on(self) -> Iterator[None]:
        """While the ranks run, SIGTERM and SIGINT to this process are passed on to them as
        SIGTERM (each rank then stops after its step; a rank that has one already keeps its
        own), once; this process goes on waiting for their result. Before they start, and
        after they end, the handlers that were there handle them."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
        passed_on = False

        def pass_on(signum: int, frame: Any) -> None:
            nonlocal passed_on
            alive = [p for p in getattr(self, "procs", None) or [] if p.is_alive()]
            if not alive:
                return call_handler(old[signal.Signals(signum)], signum, frame)
            if not passed_on:
                passed_on = True
                for process in alive:
                    try:
                        os.kill(process.pid, signal.SIGTERM)
                    except ProcessLookupError:
                        pass

        for sig in old:
            signal.signal(sig, pass_on)
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)


def stopped_ranks(trainer: Any, stop: BaseException) -> RanksStopped:
    """What rank 0 sends back to the launching process when the ranks stopped on `stop`."""
    last = next((c for c in trainer.callbacks if isinstance(c, LastCheckpoint)), None)
    recorder = next((c for c in trainer.callbacks if isinstance(c, MetricsJson)), None)
    metrics = recorder.collect(trainer) if recorder is not None else {}
    written = isinstance(stop, Preempted) and last is not None and last.stopped_at is not None
    step = last.stopped_at if written else None
    name = last.signal_name if last is not None else "SIGINT"
    return RanksStopped(str(stop), step, name, metrics, written)


def call_handler(handler: Any, signum: int, frame: Any) -> None:
    """What `handler` (as `signal.getsignal` gives it) does with `signum`: call it, or the default
    action (for SIGTERM, ending this process by it)."""
    if callable(handler):
        handler(signum, frame)
    elif handler == signal.SIG_DFL:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


class StoppableSpawnDDP(DDPStrategy):
    """DDPStrategy whose spawn (and fork) launcher is a `StoppableSpawnLauncher`."""

    def _configure_launcher(self) -> None:
        super()._configure_launcher()
        if type(self._launcher) is _MultiProcessingLauncher:
            self._launcher = StoppableSpawnLauncher(self, start_method=self._start_method)
