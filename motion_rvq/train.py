"""`motion-rvq-train` (and `python -m motion_rvq.train`): the Hydra app on conf/train.yaml.

Compose, seed, instantiate, fit, write results. The logic lives in `run_training`, which tests
call in-process on a composed config.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from motion_rvq.config_checks import ConfigError, checked_hydra_main, validate_config

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")
RUN_CONFIG = "config.yaml"
# Set while a run trains with a DDP strategy whose launcher starts the other ranks as new
# processes of this command: they read the job's exact config from it instead of the command
# line, so under `-m` they run their one job, never the whole sweep again.
DDP_CHILD_ENV = "MOTION_RVQ_DDP_JOB"
RESUMABLE_OVERRIDES = (
    "trainer.max_steps",
    "trainer.max_epochs",
    "trainer.val_check_interval",
    "resume",
    "resume_fallback",
    "ckpt_path",
    "callbacks.extra",
    "model.compile",
    "data.num_workers",
    "callbacks.progress_bar",
    "eval_train_split",
)
TRAIN_SPLIT_KEY = "train_split/mpjpe_mm"


def run_training(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train as `cfg` says, in `run_dir`; returns the final metrics (also in metrics.json)."""
    import lightning as L
    from hydra.utils import instantiate

    from motion_rvq.callbacks import (
        ExactResume,
        LastCheckpoint,
        MetricsJson,
        Preempted,
        ValidateAtEnd,
        write_metrics,
    )
    from motion_rvq.checkpointing import (
        AtomicCheckpointIO,
        check_compatible,
        checkpoint_step,
        load_checkpoint,
    )
    from motion_rvq.logging import (
        RunLogger,
        hydra_overrides,
        make_progress_bar,
        run_name,
        tensorboard_version,
    )
    from motion_rvq.media import ValidationMedia
    from motion_rvq.module import RVQVAEModule

    quiet_lightning_tips()
    run_dir = Path(run_dir)
    metrics_path = run_dir / "metrics.json"
    trainer = None
    metrics_cb = MetricsJson(metrics_path)
    last_cb = LastCheckpoint(
        run_dir / "checkpoints" / "last.ckpt", int(cfg.callbacks.checkpoint.every_n_train_steps)
    )
    rank_zero = launched_as_rank_zero()
    try:
        validate_config(cfg)
        if rank_zero:
            remove_partial_writes(run_dir / "checkpoints")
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
        )
        resumed_step = None
        if ckpt_path:
            check_compatible(ckpt_path, checkpoint, module)
            resumed_step = checkpoint_step(checkpoint)
            del checkpoint
        elif cfg.get("resume"):
            ckpt_path, resumed_step = resume_checkpoint(
                run_dir, module, bool(cfg.get("resume_fallback")), rank_zero
            )
        # A sweep job's TensorBoard run is named after its swept overrides; a resumed run
        # continues in the TensorBoard run it wrote before.
        job_overrides, swept = hydra_overrides()
        tb_root = run_dir / cfg.logger.name
        version = tensorboard_version(tb_root, run_name(swept), resuming=bool(ckpt_path or cfg.get("resume")))
        # TensorBoard drops what an interrupted earlier session logged past the resumed step
        # (all of it when the run starts over: killed before its first checkpoint)
        purge_step = resumed_step
        if purge_step is None and any((tb_root / version).glob("events.out.tfevents.*")):
            purge_step = 0
        purge = {} if purge_step is None else {"purge_step": purge_step}
        logger = RunLogger(
            save_dir=str(run_dir),
            name=cfg.logger.name,
            version=version,
            default_hp_metric=False,
            run_config=OmegaConf.to_container(cfg, resolve=True),
            overrides=[*swept, *(o for o in job_overrides if o not in swept)],
            **purge,
        )
        ckpt_cfg = cfg.callbacks.checkpoint
        checkpoint_cb = L.pytorch.callbacks.ModelCheckpoint(
            dirpath=str(run_dir / "checkpoints"),
            filename="best-step{step:06d}",
            auto_insert_metric_name=False,
            monitor=ckpt_cfg.monitor,
            mode="min",
            save_top_k=1,
            save_last=False,  # last.ckpt is LastCheckpoint's
            every_n_train_steps=None,  # defaults: the best is chosen after each validation
            save_on_train_epoch_end=False,
        )
        callbacks = [
            metrics_cb,
            ExactResume(),
            checkpoint_cb,
            last_cb,
            ValidateAtEnd(),
            ValidationMedia(int(cfg.callbacks.num_render_motions)),
            *(instantiate(extra) for extra in cfg.callbacks.get("extra") or []),
        ]
        bar = make_progress_bar(cfg.callbacks.progress_bar)
        if bar is not None:
            callbacks.append(bar)
        trainer_kwargs = OmegaConf.to_container(cfg.trainer, resolve=True)
        trainer = L.Trainer(
            **trainer_kwargs,
            logger=logger,
            callbacks=callbacks,
            plugins=[AtomicCheckpointIO()],
            default_root_dir=str(run_dir),
            enable_progress_bar=bar is not None,
        )
        with LaunchedRanks(cfg, run_dir, ckpt_path, trainer):
            try:
                trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path or None, weights_only=True)
            except Preempted:
                step = last_cb.stopped_at or trainer.global_step
                if trainer.is_global_zero:
                    write_metrics(
                        metrics_path,
                        "interrupted",
                        step,
                        metrics_cb.collect(trainer),
                        note="SIGTERM: stopped after writing checkpoints/last.ckpt; resume to continue",
                    )
                return {"status": "interrupted", "step": step}
            if trainer.interrupted:
                raise RuntimeError("training was interrupted")
            if not _validated_at(trainer, trainer.global_step):  # the same launched ranks validate
                trainer.validate(module, datamodule=datamodule, verbose=False, weights_only=True)
                if not checkpoint_cb.best_model_path and trainer.global_step:  # ModelCheckpoint saw none
                    trainer.save_checkpoint(
                        run_dir / "checkpoints" / f"best-step{trainer.global_step:06d}.ckpt"
                    )
        final = {**metrics_cb.collect(trainer)}
        step = trainer.global_step or _saved_step(run_dir / "checkpoints" / "last.ckpt")
        if trainer.is_global_zero and rank_zero:
            write_metrics(metrics_path, "completed", step, final)
        return {"status": "completed", "step": step, **final}
    except BaseException as e:
        step = trainer.global_step if trainer is not None else 0
        metrics = metrics_cb.collect(trainer) if trainer is not None else {}
        if rank_zero:
            write_metrics(metrics_path, "failed", step, metrics, error=f"{type(e).__name__}: {e}")
        raise


def data_choice(cfg: DictConfig) -> str:
    """The data group option of this run (demo, synthetic, humanml3d, ...) as Hydra chose it; the
    data's builder or directory name outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    from motion_rvq.inference import data_label

    choice = HydraConfig.get().runtime.choices.get("data") if HydraConfig.initialized() else None
    return data_label(cfg.data, choice)


def launched_as_rank_zero() -> bool:
    """False in a process that a launcher started as another rank than 0 (Lightning's DDP
    launcher, torchrun, SLURM tasks): such a process writes none of the run's files."""
    return all(os.environ.get(key, "0") == "0" for key in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK"))


def remove_partial_writes(directory: Path) -> None:
    """Delete the temporary files of checkpoint writes that a kill interrupted (never a file
    under a final name: those are whole)."""
    for path in directory.glob(".*.tmp") if directory.is_dir() else []:
        path.unlink(missing_ok=True)


def resume_checkpoint(
    run_dir: Path, module: Any, fallback: bool, rank_zero: bool = True
) -> tuple[str | None, int | None]:
    """The checkpoint that `resume=run_dir` continues from and its step (see
    `choose_resume_checkpoint`); (None, None), with a warning, when the run was stopped before
    its first checkpoint. A last.ckpt
    passed over by the fallback is renamed to last.ckpt.bad, so that it never becomes the
    previous.ckpt of a later save."""
    from motion_rvq.checkpointing import pick_resume_checkpoint

    log = logging.getLogger(__name__)
    directory = run_dir / "checkpoints"
    path, step, rejected = pick_resume_checkpoint(directory, module, fallback=fallback)
    if path is None:
        log.warning(
            "resume: %s holds no checkpoint yet (stopped before the first one); training from step 0",
            directory,
        )
        return None, None
    for problem in rejected:
        log.warning("resume_fallback: passed over %s", problem)
    last = directory / "last.ckpt"
    if path != last and last.is_file() and rank_zero:
        os.replace(last, last.with_name("last.ckpt.bad"))
    if rejected:
        log.warning("resume_fallback: resuming from %s", path)
    return str(path), step


class LaunchedRanks:
    """While the block runs: the job's resolved config in DDP_CHILD_ENV, for the ranks that a
    DDP launcher starts as new processes of this command (see `run_ddp_child`).

    Lightning's launcher leaves the ranks' variables (LOCAL_RANK, WORLD_SIZE, MASTER_PORT, ...)
    in this process and the process group open. After the block both are undone, so that the
    next job of a sweep run by this process launches its own ranks instead of waiting forever
    for the last job's. And Lightning builds the ranks' command line from Hydra's run.dir,
    which in a multirun is not the job's directory: it is set to the job's.
    """

    KEYS = (DDP_CHILD_ENV, "MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "WORLD_SIZE")

    def __init__(self, cfg: DictConfig, run_dir: Path, ckpt_path: str | None, trainer: Any = None) -> None:
        job = OmegaConf.to_container(cfg, resolve=True)
        self.trainer = trainer
        job["ckpt_path"] = ckpt_path
        job["resume"] = None
        self.run_dir = run_dir
        self.value = json.dumps({"run_dir": str(run_dir), "config": job})
        self.launching = "LOCAL_RANK" not in os.environ  # else torchrun, SLURM or a parent started us
        self.saved: dict[str, str | None] = {}

    def __enter__(self) -> None:
        if not self.launching:
            return
        self.saved = {key: os.environ.get(key) for key in self.KEYS}
        os.environ[DDP_CHILD_ENV] = self.value
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            from omegaconf import read_write

            run = HydraConfig.get().run
            with read_write(run):
                run.dir = str(self.run_dir)

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if not self.launching:
            return
        self._end_launched_ranks(failed=exc_type is not None)
        for key, value in self.saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()

    def _end_launched_ranks(self, failed: bool) -> None:
        """Wait for the ranks this job launched (a moment, after a failure; then kill them), and
        stop Lightning's watcher of them, which SIGKILLs this whole process when one of them
        exits non-zero: a failed job of a sweep must not take the sweep down with it."""
        import subprocess
        import threading

        launcher = getattr(getattr(self.trainer, "strategy", None), "launcher", None)
        procs = [p for p in getattr(launcher, "procs", None) or [] if isinstance(p, subprocess.Popen)]
        for thread in threading.enumerate():
            if type(thread).__name__ == "_ChildProcessObserver":
                thread._child_processes = []  # its next check then finds nothing to watch and ends
        for proc in procs:
            try:
                proc.wait(timeout=15 if failed else 120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def run_ddp_child(payload: str) -> None:
    """A rank started by Lightning's DDP launcher: train the job of the payload (the launching
    rank's exact config and run dir), whatever the command line says."""
    job = json.loads(payload)
    rank = os.environ.get("LOCAL_RANK", "?")
    run_dir = Path(job["run_dir"])
    try:
        run_training(OmegaConf.create(job["config"]), run_dir)
    except Exception as e:
        print(
            f"motion-rvq-train (rank {rank}) failed: {type(e).__name__}: {' '.join(str(e).split())}",
            file=sys.stderr,
        )
        sys.exit(1)


class _DropTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        # "`Trainer.fit` stopped: `max_steps=10` reached.": the closing lines say where it stopped
        return "Tip:" not in message and not message.startswith("`Trainer.fit` stopped")


def quiet_lightning_tips() -> None:
    """One console handler (Hydra's), and no advertising: Lightning adds a handler of its own and
    recommends services at start-up (nor its line on why fit stopped, printed under the bar)."""
    for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
        log = logging.getLogger(name)
        for handler in list(log.handlers):
            if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
                log.removeHandler(handler)
        log.propagate = True
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(_DropTips())
    warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")  # inside Lightning


def report_failure(command: str, error: BaseException, run_dir: Path, traceback_log: bool = True) -> None:
    """One line on stderr naming the error; the traceback goes to run_dir/error.log."""
    log = run_dir / "error.log"
    where = ""
    try:
        if traceback_log:
            run_dir.mkdir(parents=True, exist_ok=True)
            log.write_text(traceback.format_exc())
            where = f" (traceback in {log})"
    except OSError:
        pass
    message = " ".join(str(error).split())
    print(f"{command} failed: {type(error).__name__}: {message}{where}", file=sys.stderr)


def _saved_step(path: Path) -> int:
    """The step of a saved checkpoint: after a spawn-launched fit (ddp_spawn) the main process's
    trainer has the trained weights back but not the loop's progress."""
    from motion_rvq.checkpointing import checkpoint_step, load_checkpoint

    return checkpoint_step(load_checkpoint(path)) if path.is_file() else 0


def _validated_at(trainer: Any, step: int) -> bool:
    return getattr(trainer.lightning_module, "last_validated_step", None) == step


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 60 else f"{seconds / 60:.1f} min"


def _summary(result: dict[str, Any], run_dir: Path, took: float) -> str:
    """The closing lines: where everything is, and what the two figures measure."""

    def figure(key: str) -> str:
        value = result.get(key)
        return f"{value:7.2f}" if isinstance(value, float) else "    n/a"

    lines = [
        f"motion-rvq-train finished in {_duration(took)} at step {result['step']}",
        f"  val/mpjpe_mm: {figure('val/mpjpe_mm')} mm  held out: the val split's motions, never trained on",
    ]
    if TRAIN_SPLIT_KEY in result:
        lines.append(
            f"  train split:  {figure(TRAIN_SPLIT_KEY)} mm  the same measure on the motions it trained on"
        )
    lines += [
        f"  checkpoints:  {run_dir / 'checkpoints'}",
        f"  tensorboard:  tensorboard --logdir {run_dir / 'tensorboard'}",
        f"  metrics:      {run_dir / 'metrics.json'}",
    ]
    return "\n".join(lines)


def final_split_figures(cfg: DictConfig, run_dir: Path) -> dict[str, float]:
    """What metrics.json adds after a completed run: `bits_per_second` of the tokens, and with
    `eval_train_split` the final model's MPJPE on the train split (whole motions, by the
    protocol of motion-rvq-eval), beside the held-out val/mpjpe_mm."""
    from motion_rvq.metrics import bits_per_second

    model = cfg.model
    figures = {
        "bits_per_second": bits_per_second(
            int(model.num_quantizers),
            int(model.num_embeddings),
            float(cfg.data.get("fps") or 20.0),
            int(model.downsampling_ratio),
        )
    }
    last = run_dir / "checkpoints" / "last.ckpt"
    if cfg.get("eval_train_split") and last.is_file():
        import numpy as np

        from motion_rvq.eval import (
            first_crops,
            make_datamodule,
            read_eval_split,
            resolve_device,
            run_protocol,
        )
        from motion_rvq.inference import load_tokenizer

        tokenizer = load_tokenizer(last, map_location=resolve_device("auto"))
        dm = make_datamodule(cfg)
        motions = read_eval_split(dm, "train").motions
        starts, crops = first_crops(np.asarray([len(m) for m in motions]), int(dm.max_length))
        order = np.arange(len(motions))
        result = run_protocol(tokenizer, motions, starts, crops, order, batch_size=32, details=False)
        figures[TRAIN_SPLIT_KEY] = result["mpjpe_mm"]
    return figures


def add_final_figures(cfg: DictConfig, run_dir: Path, result: dict[str, Any]) -> dict[str, Any]:
    """`result` with `final_split_figures`, also written into the run's metrics.json."""
    from datamodules.io import save_json_atomic

    if result.get("status") != "completed" or not launched_as_rank_zero():
        return result
    figures = final_split_figures(cfg, run_dir)
    path = run_dir / "metrics.json"
    saved = json.loads(path.read_text()) if path.is_file() else {}
    save_json_atomic(path, {**saved, **figures})
    return {**result, **figures}


class RunDirConflict(ConfigError):
    """The run directory holds a run of another config: nothing there may be touched."""


def _override_keys(overrides: list[str]) -> list[str]:
    keys = []
    for item in overrides:
        key = item.split("=", 1)[0].lstrip("+~")
        if not key.startswith("hydra."):
            keys.append(key)
    return keys


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def config_conflicts(cfg: DictConfig, saved: DictConfig, overrides: list[str]) -> list[str]:
    """'key: saved X, given Y' for each override (other than the resumable ones) whose value
    differs between `cfg` and the `saved` config."""
    conflicts = []
    for key in _override_keys(overrides):
        if key in RESUMABLE_OVERRIDES:
            continue
        new = _plain(OmegaConf.select(cfg, key, default=None))
        old = _plain(OmegaConf.select(saved, key, default=None))
        if new != old:
            conflicts.append(f"{key}: saved {old!r}, given {new!r}")
    return conflicts


def resume_config(cfg: DictConfig, run_dir: Path, overrides: list[str]) -> DictConfig:
    """The saved config of `run_dir`, with the command line's overrides that may change on resume.

    Any other override whose value differs from the saved run's is a conflict: one error lists
    every such key with both values.
    """
    saved_path = run_dir / RUN_CONFIG
    if not saved_path.is_file():
        raise ConfigError(
            f"resume={run_dir}: no {RUN_CONFIG} there (expected the directory of an earlier "
            "motion-rvq-train run)"
        )
    saved = OmegaConf.load(saved_path)
    conflicts = config_conflicts(cfg, saved, overrides)
    if conflicts:
        raise ConfigError(
            f"resume={run_dir}: overrides conflict with the saved run's config ({saved_path}); "
            "remove them or start a new run:\n  " + "\n  ".join(conflicts)
        )
    for key in _override_keys(overrides):
        if key in RESUMABLE_OVERRIDES and key not in ("resume", "ckpt_path"):
            OmegaConf.update(saved, key, OmegaConf.select(cfg, key), force_add=True)
    saved.resume = str(run_dir)
    saved.ckpt_path = cfg.get("ckpt_path")  # given explicitly; else the run's own checkpoints
    if "resume_fallback" in _override_keys(overrides):
        saved.resume_fallback = cfg.get("resume_fallback")
    return saved


def sweep_job_state(cfg: DictConfig, job_dir: Path, overrides: list[str]) -> str:
    """What a sweep job finds in its directory when the sweep is run again: "new", "completed"
    (skip it) or "unfinished" (resume from its last.ckpt). A directory that holds a run of
    another config is an error, never overwritten."""
    saved_path = job_dir / RUN_CONFIG
    if not saved_path.is_file():
        return "new"
    conflicts = config_conflicts(cfg, OmegaConf.load(saved_path), overrides)
    if conflicts:
        raise RunDirConflict(
            f"{job_dir} already holds a run of another config (a different sweep in the same "
            "hydra.sweep.dir?):\n  " + "\n  ".join(conflicts)
        )
    metrics_path = job_dir / "metrics.json"
    if metrics_path.is_file():
        try:
            status = json.loads(metrics_path.read_text()).get("status")
        except (OSError, ValueError):
            status = None
        if status == "completed":
            return "completed"
    return "unfinished" if (job_dir / "checkpoints" / "last.ckpt").is_file() else "new"


def save_run_config(cfg: DictConfig, run_dir: Path) -> None:
    """The run's resolved config, written once (a resumed run keeps the original)."""
    path = run_dir / RUN_CONFIG
    if not path.exists():
        from datamodules.io import save_text_atomic

        save_text_atomic(path, OmegaConf.to_yaml(cfg, resolve=True))


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from motion_rvq.callbacks import write_metrics

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    overrides = list(hydra_cfg.overrides.task)
    in_sweep = hydra_cfg.mode == RunMode.MULTIRUN
    start = time.perf_counter()
    try:
        if cfg.get("resume"):
            run_dir = Path(cfg.resume)
            cfg = resume_config(cfg, run_dir, overrides)
        elif in_sweep:
            state = sweep_job_state(cfg, run_dir, overrides)
            if state == "completed":
                print(f"motion-rvq-train: {run_dir} is already completed; skipped")
                return None
            if state == "unfinished":
                cfg.resume = str(run_dir)
                print(f"motion-rvq-train: resuming the unfinished job in {run_dir}")
        validate_config(cfg)
        if launched_as_rank_zero():
            save_run_config(cfg, run_dir)
        result = add_final_figures(cfg, run_dir, run_training(cfg, run_dir))
    except RunDirConflict as e:  # stop the whole sweep: every job would meet another run's files
        print(f"motion-rvq-train failed: {e}", file=sys.stderr)
        sys.exit(1)
    except Exception as e:
        if not (run_dir / "metrics.json").is_file() or isinstance(e, ConfigError):
            write_metrics(run_dir / "metrics.json", "failed", 0, {}, error=f"{type(e).__name__}: {e}")
        report_failure("motion-rvq-train", e, run_dir, traceback_log=not isinstance(e, ConfigError))
        if in_sweep:
            return None  # the sweep goes on; SweepStatus makes the sweep command exit non-zero
        sys.exit(1)
    if result["status"] == "interrupted":
        print(
            f"motion-rvq-train stopped by SIGTERM at step {result['step']}; checkpoint written; "
            f"continue with: motion-rvq-train resume={run_dir}",
            file=sys.stderr,
        )
        return None
    print(_summary(result, run_dir, time.perf_counter() - start))
    value = result.get("val/mpjpe_mm")
    return value if isinstance(value, float) else None


def cli() -> None:
    """`motion-rvq-train`: a rank started by a DDP launcher trains its job; otherwise the
    command line's keys are checked (one line per mistake) and Hydra runs `main`."""
    payload = os.environ.get(DDP_CHILD_ENV)
    if payload and os.environ.get("LOCAL_RANK", "0") != "0":
        run_ddp_child(payload)
        return
    checked_hydra_main("motion-rvq-train", CONFIG_DIR, "train", main)


if __name__ == "__main__":
    cli()
