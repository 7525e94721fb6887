"""One training run: build the datamodule, the LightningModule, the callbacks, the logger and the
Trainer from a composed config, fit, and write the run's results (metrics.json)."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import logging
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from datamodules.datamodule import MotionDataWarning
from motion_rvq.atomic import save_json_atomic
from motion_rvq.config.checks import validate_config
from motion_rvq.config.schema import ConfigError, EvaluatorConfig, build
from motion_rvq.evaluator import evaluator_files, load_evaluator
from motion_rvq.inference import load_tokenizer, resolve_device
from motion_rvq.metrics import bits_per_second
from motion_rvq.protocol import first_crops, read_eval_split, run_protocol
from motion_rvq.runs.data import data_choice, make_datamodule
from motion_rvq.runs.ddp import (
    LaunchedRanks,
    launched_as_rank_zero,
    lost_rank,
    process_group_timeout,
    with_timeout,
)
from motion_rvq.runs.spawned import RanksStopped
from motion_rvq.training.callbacks import (
    EndProcessGroupAtExit,
    ExactResume,
    MetricsJson,
    ValidateAtEnd,
    write_metrics,
)
from motion_rvq.training.checkpoints import (
    CHECKPOINT_DIR,
    AtomicCheckpointIO,
    LastCheckpoint,
    NoSpaceLeft,
    Preempted,
    best_checkpoint,
    last_checkpoint,
    load_checkpoint,
    no_space_left,
    save_best_if_none,
)
from motion_rvq.training.logging import quiet_lightning_tips, run_logger
from motion_rvq.training.media import ValidationMedia
from motion_rvq.training.module import RVQVAEModule
from motion_rvq.training.progress import make_progress_bar
from motion_rvq.training.resuming import (
    check_compatible,
    checkpoint_step,
    remove_partial_writes,
    resume_checkpoint,
    saved_step,
)

METRICS_FILE = "metrics.json"
TRAIN_SPLIT_KEY = "train_split/mpjpe_mm"


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks for reuse instead of handing them back to the system.

    Every training step allocates and frees the same multi-megabyte activations; by default glibc
    returns large blocks (mmap, heap trimming) and the next step faults each 4 KB page back in,
    thousands of faults per step on a CPU. Linux with glibc only, else nothing changes; returns
    whether it applied. Process-wide: `motion-rvq-train` calls it once before training."""
    if sys.platform != "linux":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    kept = mallopt(m_mmap_threshold, 256 << 20) or mallopt(m_mmap_threshold, 32 << 20)
    return bool(kept) and bool(mallopt(m_trim_threshold, 1 << 30))


def validation_evaluator(cfg: DictConfig, feature_dim: int) -> Any:
    """The user's text-to-motion evaluator for val/fid (`cfg.evaluator`), or None when none is set."""
    node = cfg.get("evaluator")
    settings = build(EvaluatorConfig, {} if node is None else OmegaConf.to_container(node, resolve=True))
    if not settings.given:
        return None
    files = evaluator_files(
        settings.dir, settings.checkpoint, settings.mean_path, settings.std_path, str(settings.dataset),
        feature_dim=feature_dim,
    )  # fmt: skip
    return load_evaluator(files, "cpu", bool(settings.trust_checkpoint))


def ddp_timeout(cfg: DictConfig) -> timedelta:
    """How long a rank waits for the others in a collective (`ddp_timeout_s`, or its default
    for the accelerator: `motion_rvq.runs.ddp.process_group_timeout`)."""
    return process_group_timeout(cfg.get("ddp_timeout_s"), OmegaConf.select(cfg, "trainer.accelerator"))


def trainer_arguments(cfg: DictConfig) -> dict[str, Any]:
    """`cfg.trainer` as Lightning Trainer arguments, a DDP strategy (ddp, ddp_spawn, ...) built
    with the process-group timeout `ddp_timeout`."""
    return with_timeout(OmegaConf.to_container(cfg.trainer, resolve=True), ddp_timeout(cfg))


def check_accelerator(cfg: DictConfig) -> None:
    """A GPU asked for where none is visible: a ConfigError naming the key, before anything is
    built (Lightning's own error names none)."""
    accelerator = str(OmegaConf.select(cfg, "trainer.accelerator", default="auto"))
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(
            f"trainer.accelerator={accelerator!r}: no CUDA GPU is visible on this machine "
            "(trainer=cpu, or trainer.accelerator=cpu, runs here)"
        )


def run_training(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train as `cfg` says, in `run_dir`; returns the final metrics (also in metrics.json)."""
    check_accelerator(cfg)
    quiet_lightning_tips()
    keep_freed_memory()
    run_dir = Path(run_dir)
    metrics_path = run_dir / METRICS_FILE
    trainer = None
    metrics_cb = MetricsJson(metrics_path)
    last_cb = LastCheckpoint(last_checkpoint(run_dir), int(cfg.callbacks.checkpoint.every_n_train_steps))
    rank_zero = launched_as_rank_zero()
    try:
        validate_config(cfg)
        if rank_zero:
            remove_partial_writes(run_dir / CHECKPOINT_DIR)
            if not metrics_path.is_file():  # a run killed before its first validation has one too
                write_metrics(metrics_path, "running", 0, {})
        ckpt_path = cfg.get("ckpt_path")
        if ckpt_path:
            checkpoint = load_checkpoint(ckpt_path)  # fail early, naming the file, if it cannot be used
        L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        datamodule = instantiate(cfg.data, _convert_="all")
        datamodule.prepare_data()
        datamodule.setup("fit")
        module = RVQVAEModule(
            model=OmegaConf.to_container(cfg.model, resolve=True),
            loss=OmegaConf.to_container(cfg.loss, resolve=True),
            optim=OmegaConf.to_container(cfg.optim, resolve=True),
            feature_dim=int(datamodule.feature_dim),
            skeleton=datamodule.skeleton,
            fps=datamodule.fps,
            mean=datamodule.mean,
            std=datamodule.std,
            data=OmegaConf.to_container(cfg.data, resolve=True),  # so eval and tokenize find it
            data_name=data_choice(cfg),
            num_examples=int(cfg.callbacks.num_render_motions),
            evaluator=validation_evaluator(cfg, int(datamodule.feature_dim)),
            fid_every_n_val=int(OmegaConf.select(cfg, "evaluator.every_n_val", default=1)),
        )
        resumed_step = None
        if ckpt_path:
            check_compatible(ckpt_path, checkpoint, module)
            resumed_step = checkpoint_step(checkpoint)
            del checkpoint
            if 0 < int(cfg.trainer.max_steps) <= resumed_step:  # else "finished", and no checkpoint written
                raise ConfigError(
                    f"ckpt_path={ckpt_path}: the checkpoint is at step {resumed_step}, trainer.max_steps="
                    f"{cfg.trainer.max_steps} leaves nothing to train: give trainer.max_steps above {resumed_step}"
                )
        elif cfg.get("resume"):
            ckpt_path, resumed_step = resume_checkpoint(
                run_dir, module, bool(cfg.get("resume_fallback")), rank_zero
            )
        logger = run_logger(cfg, run_dir, bool(ckpt_path or cfg.get("resume")), resumed_step)
        best_cb = best_checkpoint(run_dir, cfg.callbacks.checkpoint.monitor)
        callbacks = [
            metrics_cb,
            ExactResume(),
            best_cb,
            last_cb,
            ValidateAtEnd(),
            ValidationMedia(),
            EndProcessGroupAtExit(),
            *(instantiate(extra) for extra in cfg.callbacks.get("extra") or []),
        ]
        bar = make_progress_bar(cfg.callbacks.progress_bar)
        if bar is not None:
            callbacks.append(bar)
        trainer = L.Trainer(
            **trainer_arguments(cfg),
            logger=logger,
            callbacks=callbacks,
            plugins=[AtomicCheckpointIO()],
            default_root_dir=str(run_dir),
            enable_progress_bar=bar is not None,
        )
        with LaunchedRanks(cfg, run_dir, ckpt_path, trainer):
            try:
                trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path or None, weights_only=True)
            except Preempted as stop:
                step, name, metrics, written = stopped_where(stop, trainer, last_cb, metrics_cb, run_dir)
                if trainer.is_global_zero:
                    done = (
                        "after writing checkpoints/last.ckpt" if written else "with its last checkpoint kept"
                    )
                    note = f"{name}: stopped {done}; resume to continue"
                    write_metrics(metrics_path, "interrupted", step, metrics, note=note)
                return {"status": "interrupted", "step": step, "signal": name, "checkpoint_written": written}
            if trainer.interrupted:
                raise RuntimeError("training was interrupted")
            # no step trained in this session (a run resumed at its last step): validate here;
            # else ValidateAtEnd did at the last step (in ddp_spawn's ranks, whose progress this
            # process does not get back: the saved step says)
            trained_to = trainer.global_step or saved_step(last_checkpoint(run_dir))
            if trained_to == (resumed_step or 0):  # the same launched ranks validate
                trainer.validate(module, datamodule=datamodule, verbose=False, weights_only=True)
                save_best_if_none(trainer, best_cb, run_dir)
        final = {**metrics_cb.collect(trainer)}
        step = trainer.global_step or saved_step(last_checkpoint(run_dir))
        if trainer.is_global_zero and rank_zero:
            write_metrics(metrics_path, "completed", step, final)
        return {"status": "completed", "step": step, **final}
    except BaseException as e:
        step = trainer.global_step if trainer is not None else 0
        metrics = metrics_cb.collect(trainer) if trainer is not None else {}
        if ctrl_c(e):  # outside the steps (setting up, a validation, twice), where Lightning exits
            signal.signal(signal.SIGINT, signal.default_int_handler)  # Lightning left it ignored
            step = max(step, saved_step(last_checkpoint(run_dir)))  # ddp_spawn: the ranks' progress
            if rank_zero and not recorded_since(metrics_path, step):
                write_metrics(metrics_path, "interrupted", step, metrics,
                              note="SIGINT: stopped; resume to continue from checkpoints/last.ckpt")  # fmt: skip
            return {"status": "interrupted", "step": step, "signal": "SIGINT"}
        lost = None  # a rank that died or hung, said as users need it
        if trainer is not None:
            lost = lost_rank(e, step, trainer.world_size, trainer.global_rank, ddp_timeout(cfg), run_dir)
        write = rank_zero and (
            trainer is not None or not records_a_run(metrics_path)
        )  # a refusal: not over a run's
        full = record_failure(metrics_path, lost or e, run_dir, step, metrics, write=write)
        if full is not None and full is not e:
            raise full from e
        if lost is not None:
            raise lost from e
        raise


def stopped_where(
    stop: Preempted, trainer: L.Trainer, last_cb: LastCheckpoint, metrics_cb: MetricsJson, run_dir: Path
) -> tuple[int, str, dict[str, Any], bool]:
    """(step, signal, latest figures, whether last.ckpt was written at that step) of a stop by a
    signal: this process's, or what ddp_spawn's rank 0 sent back (`RanksStopped`)."""
    if isinstance(stop, RanksStopped):
        step = stop.step if stop.step is not None else saved_step(last_checkpoint(run_dir))
        return step, stop.signal_name, stop.metrics, stop.written
    return last_cb.stopped_at or trainer.global_step, last_cb.signal_name, metrics_cb.collect(trainer), True


def ctrl_c(error: BaseException) -> bool:
    """Whether `error` is Ctrl-C: a KeyboardInterrupt, or the exit Lightning makes of one (code 1,
    raised while it handles the KeyboardInterrupt)."""
    if isinstance(error, KeyboardInterrupt):
        return True
    return type(error) is SystemExit and error.code == 1 and isinstance(error.__context__, KeyboardInterrupt)


def read_record(metrics_path: Path) -> dict[str, Any] | None:
    """metrics.json as a dict, or None where it is missing or unreadable."""
    try:
        record = json.loads(metrics_path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def records_a_run(metrics_path: Path) -> bool:
    """Whether metrics.json is the record of a run that ran (completed, interrupted, running),
    which a command refused before training (a bad ckpt_path, say) must not replace."""
    record = read_record(metrics_path)
    return record is not None and record.get("status") != "failed"


def recorded_since(metrics_path: Path, step: int) -> bool:
    """Whether metrics.json already records this stop: "interrupted" at `step` or later, which the
    launching process must not overwrite with an earlier step."""
    record = read_record(metrics_path)
    return (
        record is not None and record.get("status") == "interrupted" and int(record.get("step", -1)) >= step
    )


def record_failure(
    metrics_path: Path, error: BaseException, run_dir: Path, step: int = 0,
    metrics: dict[str, Any] | None = None, write: bool = True,
) -> NoSpaceLeft | None:  # fmt: skip
    """metrics.json says "failed" with `error` (when `write`), a full disk said as users need it
    (`no_space_left`: the file, the room needed). Returns that NoSpaceLeft (with `unwritten` set
    when metrics.json could not be written either), or None for another error."""
    full = no_space_left(error, run_dir)
    reason = full if full is not None else error
    if write:
        try:
            write_metrics(
                metrics_path, "failed", step, metrics or {}, error=f"{type(reason).__name__}: {reason}"
            )
        except OSError:
            if full is None:
                raise
            full = NoSpaceLeft(full.path, full.needed, unwritten=metrics_path)
    return full


def final_split_figures(cfg: DictConfig, run_dir: Path) -> dict[str, float]:
    """What metrics.json adds after a completed run: `bits_per_second` of the tokens, and with
    `eval_train_split` the final model's MPJPE on the train split (whole motions, by the
    protocol of motion-rvq-eval), beside the held-out val/mpjpe_mm."""
    model = cfg.model
    figures = {
        "bits_per_second": bits_per_second(
            int(model.num_quantizers),
            int(model.num_embeddings),
            float(cfg.data.get("fps") or 20.0),
            int(model.downsampling_ratio),
        )
    }
    last = last_checkpoint(run_dir)
    if cfg.get("eval_train_split") and last.is_file():
        gc.collect()  # the training's trainer, module and data: let go in reference cycles
        tokenizer = load_tokenizer(last, map_location=resolve_device("auto"))
        dm = make_datamodule(cfg)
        with already_said():  # the splits' counts and skipped files: logged as the training read them
            motions = read_eval_split(dm, "train").motions
        starts, crops = first_crops(np.asarray([len(m) for m in motions]), int(dm.max_length))
        order = np.arange(len(motions))
        result = run_protocol(tokenizer, motions, starts, crops, order, batch_size=32, details=False)
        figures[TRAIN_SPLIT_KEY] = result["mpjpe_mm"]
    return figures


@contextlib.contextmanager
def already_said() -> Iterator[None]:
    """The data's info lines and MotionDataWarnings held back: a second read of the same splits."""
    data_log = logging.getLogger("datamodules")
    level = data_log.level
    data_log.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MotionDataWarning)
            yield
    finally:
        data_log.setLevel(level)


class SignalStop(Exception):
    """SIGTERM or SIGINT arrived where the run does no more than compute figures."""


@contextlib.contextmanager
def stop_on_signal() -> Iterator[None]:
    """Within it SIGTERM and SIGINT raise SignalStop (named so), where the default would kill the
    process (SIGTERM) or raise KeyboardInterrupt past the run's record (SIGINT); a handler that
    another party installed (submitit's, a user's) is left as it is."""

    def stop(signum: int, frame: Any) -> None:
        raise SignalStop(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    defaults = {signal.SIGTERM: signal.SIG_DFL, signal.SIGINT: signal.default_int_handler}
    old = {
        sig: signal.signal(sig, stop) for sig, default in defaults.items() if signal.getsignal(sig) is default
    }
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def add_final_figures(cfg: DictConfig, run_dir: Path, result: dict[str, Any]) -> dict[str, Any]:
    """`result` with `final_split_figures`, also written into the run's metrics.json."""
    if result.get("status") != "completed" or not launched_as_rank_zero():
        return result
    path = run_dir / METRICS_FILE
    try:
        with stop_on_signal():
            figures = final_split_figures(cfg, run_dir)
    except SignalStop as e:  # the run is complete; only these figures are cut short
        note = f"{e}: the final figures were not computed; motion-rvq-train resume={run_dir} computes them"
        saved = json.loads(path.read_text()) if path.is_file() else {}
        save_json_atomic(path, {**saved, "note": note})
        return {**result, "note": note, "signal": str(e)}
    saved = json.loads(path.read_text()) if path.is_file() else {}
    save_json_atomic(path, {**saved, **figures})
    return {**result, **figures}
