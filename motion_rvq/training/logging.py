"""TensorBoard with an HPARAMS entry per run, the progress bar, and a quiet console."""

from __future__ import annotations

import hashlib
import logging
import struct
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only

from motion_rvq.atomic import atomic_write

HP_METRICS = ("val/mpjpe_mm", "val/rec", "val/loss", "val/vel", "val/commit")
# Config keys that say how a run is run, not what it trains: left out of the HPARAMS table
# (config.yaml holds them all). A key is left out if it is one of these or lies under one.
BOOKKEEPING = (
    "callbacks",
    "paths",
    "logger",
    "hydra",
    "resume",
    "resume_fallback",
    "ckpt_path",
    "data._target_",
    "data.data_dir",
    "data.num_workers",
    "data.mmap",
    "data.resident",
    "data.on_bad_file",
    "model.compile",
)
# The Trainer arguments that change what is trained (the others are plumbing: logging, checks)
TRAINER_HPARAMS = (
    "trainer.max_steps",
    "trainer.max_epochs",
    "trainer.precision",
    "trainer.gradient_clip_val",
    "trainer.accumulate_grad_batches",
    "trainer.devices",
    "trainer.num_nodes",
)
# The order of the table after the run's own overrides
SECTIONS = ("model.", "loss.", "optim.", "data.", "seed")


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


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def _under(key: str, names: tuple[str, ...]) -> bool:
    return any(key == n or key.startswith(f"{n}.") for n in names)


def table_hparams(flat: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """The HPARAMS table's columns, in order: the run's overrides (a sweep job's swept ones
    first, as `overrides` lists them), then the model, loss, optim and data keys, the seed, the
    Trainer arguments that change what is trained. Bookkeeping keys (BOOKKEEPING) are left out.

    flat: the flattened config (`flatten_config`); overrides: Hydra's `key=value` strings. An
    override that names no config value (a config group's choice: `data=synthetic`,
    `+sweep=depth`) is a column of its own with the value as given."""
    table: dict[str, Any] = {}
    for item in overrides:
        key = _key(item)
        if item.startswith("~") or _under(key, BOOKKEEPING) or key in table:
            continue
        if key in flat:
            table[key] = flat[key]
        else:  # a config group's choice: `data=synthetic`, `+sweep=depth`
            table[key] = item.split("=", 1)[1] if "=" in item else ""
    for section in SECTIONS:
        for key, value in flat.items():
            if (key == section or key.startswith(section)) and not _under(key, BOOKKEEPING):
                table.setdefault(key, value)
    for key in TRAINER_HPARAMS:
        if key in flat:
            table.setdefault(key, flat[key])
    return table


def swept_overrides(job: list[str], sweep: list[str] | None) -> list[str]:
    """The overrides of a sweep job that its sweep varies: those of `job` (the job's Hydra
    overrides) that the sweep's own overrides (`sweep`, the command line's, as the sweep dir's
    multirun.yaml records them) do not give as they are. Outside a sweep (`sweep` None): none."""
    if sweep is None:
        return []
    given = set(sweep)
    return [item for item in job if item not in given]


def hydra_overrides() -> tuple[list[str], list[str]]:
    """(the job's overrides, the swept ones among them) of the running Hydra job, ([], []) when
    Hydra is not running (a test calling `run_training`, a DDP rank started by a launcher)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return [], []
    hydra_cfg = HydraConfig.get()
    job = [str(o) for o in hydra_cfg.overrides.task]
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return job, []
    from omegaconf import OmegaConf

    recorded = Path(str(hydra_cfg.sweep.dir)) / "multirun.yaml"
    try:
        sweep = [str(o) for o in OmegaConf.load(recorded).hydra.overrides.task]
    except Exception:  # another sweeper that records no multirun.yaml: name the job by all of them
        sweep = []
    return job, swept_overrides(job, sweep)


RUN_NAME_BYTES = 160  # a file name may have 255 bytes; TensorBoard's event file name follows it


def run_name(swept: list[str]) -> str:
    """The TensorBoard run (sub-directory) of a sweep job: its swept overrides, e.g.
    `model.num_quantizers=2` or `loss.vel_weight=1,loss.global_weight=0`; "" for a single run.
    A name longer than RUN_NAME_BYTES (a search over many keys) is cut there and ends in a hash
    of the whole, so that two jobs never share a run (the HPARAMS tab has every value)."""
    name = ",".join(swept)
    for bad in ("/", "\\", "\0"):
        name = name.replace(bad, "_")
    name = name.lstrip(".")
    if len(name.encode()) <= RUN_NAME_BYTES:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:10]
    cut = name.encode()[: RUN_NAME_BYTES - len(digest) - 1].decode(errors="ignore")
    return f"{cut}~{digest}"


def tensorboard_version(root: Path, name: str, resuming: bool) -> str:
    """The run sub-directory of `root` (the run's tensorboard/) to write to: `name`, or, when
    resuming, the one the run wrote to before (so a resumed run continues in its own
    TensorBoard run, whatever the resuming command line is)."""
    if resuming and root.is_dir():
        earlier = {p.parent for p in root.rglob("events.out.tfevents.*")}
        if earlier and root / name not in earlier:
            newest = max(
                earlier, key=lambda p: max(f.stat().st_mtime for f in p.glob("events.out.tfevents.*"))
            )
            return newest.relative_to(root).as_posix() if newest != root else ""
    return name


def session_end(status: str) -> Any:
    """The HPARAMS plugin's session-end summary with `status` (an api_pb2.Status name)."""
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.plugins.hparams.api_pb2 import Status
    from tensorboard.plugins.hparams.metadata import PLUGIN_DATA_VERSION, PLUGIN_NAME, SESSION_END_INFO_TAG
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData, SessionEndInfo

    content = HParamsPluginData(
        session_end_info=SessionEndInfo(status=Status.Value(status)), version=PLUGIN_DATA_VERSION
    )
    metadata = SummaryMetadata(
        plugin_data=SummaryMetadata.PluginData(plugin_name=PLUGIN_NAME, content=content.SerializeToString())
    )
    return Summary(value=[Summary.Value(tag=SESSION_END_INFO_TAG, metadata=metadata)])


class RunLogger(TensorBoardLogger):
    """TensorBoardLogger whose hyperparameters are the run's config as `table_hparams` orders
    it (its overrides first, bookkeeping left out), declared in the HPARAMS tab with the
    validation metrics, so the jobs of a sweep compare there.

    Metric values come from the run's own scalars of the same tags (no extra sub-run).
    """

    def __init__(
        self,
        *args: Any,
        run_config: dict[str, Any] | None = None,
        overrides: list[str] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self._run_config = flatten_config(run_config or {})
        self._table = table_hparams(self._run_config, list(overrides or []))
        self._hparams_written = False

    @rank_zero_only
    def log_hyperparams(self, params: Any = None, metrics: dict[str, Any] | None = None) -> None:
        super().log_hyperparams(params, metrics)  # keeps hparams.yaml as Lightning writes it
        if self._hparams_written:
            return
        from torch.utils.tensorboard.summary import hparams

        num_quantizers = int(self._run_config.get("model.num_quantizers", 0) or 0)
        metric_names = [*HP_METRICS, *(f"val/mpjpe_mm_depth{k}" for k in range(1, num_quantizers + 1))]
        exp, ssi, _ = hparams(self._table, dict.fromkeys(metric_names, 0.0))  # its end: "success"
        writer = self.experiment.file_writer
        for summary in (exp, ssi):
            writer.add_summary(summary)
        self._hparams_written = True

    @rank_zero_only
    def finalize(self, status: str) -> None:
        """The HPARAMS session's end as the run ended (torch's `hparams` writes "success" at its
        start, so a failed sweep job showed as successful): Lightning's "success" or "failed",
        the latter "running" for a stop by a signal (Preempted, Ctrl-C), which resume continues."""
        if self._hparams_written and self._experiment is not None:
            handled = sys.exc_info()[1]  # Lightning finalizes a failed run in its except block
            stopped = isinstance(handled, (SystemExit, KeyboardInterrupt))  # to be resumed: "running"
            name = {"success": "STATUS_SUCCESS", "failed": "STATUS_RUNNING" if stopped else "STATUS_FAILURE"}
            try:
                self.experiment.file_writer.add_summary(session_end(name.get(status, "STATUS_UNKNOWN")))
            except Exception as e:  # never fail a run over its HPARAMS status
                warnings.warn(f"TensorBoard's HPARAMS session end not written: {e}", stacklevel=1)
        super().finalize(status)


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
    # the module's host-side batch hook is meant to run with any datamodule
    warnings.filterwarnings(
        "ignore", message=".*overridden `on_before_batch_transfer` in `LightningModule`.*"
    )
    # the step's scalars go to TensorBoard at every step whatever log_every_n_steps says
    warnings.filterwarnings(
        "ignore", message=r".*is smaller than the logging interval Trainer\(log_every_n_steps.*"
    )
    # a resumed run writes into its own checkpoints/ (a new run into a used directory is refused)
    warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not empty.*")


def _event_records(f: BinaryIO) -> Iterator[tuple[bytes, Any]]:
    """(raw record, Event) for each whole record of a TensorBoard event file, up to a torn or
    undecodable tail (a session killed mid-write)."""
    from google.protobuf.message import DecodeError
    from tensorboard.compat.proto.event_pb2 import Event

    while len(header := f.read(12)) == 12:
        (length,) = struct.unpack("<Q", header[:8])
        body = f.read(length + 4)
        if len(body) != length + 4:
            return
        try:
            event = Event.FromString(body[:length])
        except DecodeError:
            return
        yield header + body, event


def drop_events_past(path: Path, step: int, *, keep_validation: bool = True) -> None:
    """Rewrite the event file `path` (atomically) without what a killed session logged past a
    checkpoint at `step`: every event after `step`, and the training scalars at `step` (those of
    the step that follows the checkpoint, which the resumed run logs again). The validation at
    `step` ran before the checkpoint was taken and is not repeated, so it stays; TensorBoard's
    own purge_step would drop it with the rest. Not `keep_validation`: a run resumed at its
    last step validates there again, so everything at `step` goes."""

    def dropped(event: Any) -> bool:
        if event.step != step:
            return event.step > step
        return not keep_validation or any(value.tag.startswith("train/") for value in event.summary.value)

    with path.open("rb") as f:
        if not any(dropped(event) for _, event in _event_records(f)):
            return

    def write(out: BinaryIO) -> None:
        with path.open("rb") as f:
            for raw, event in _event_records(f):
                if not dropped(event):
                    out.write(raw)

    atomic_write(path, write)


def run_logger(cfg: Any, run_dir: Path, resuming: bool, resumed_step: int | None) -> RunLogger:
    """The run's TensorBoard logger. A sweep job's TensorBoard run is named after its swept
    overrides; a resumed run continues in the TensorBoard run it wrote before, which drops what
    an interrupted earlier session logged past the resumed step (all of it when the run starts
    over: killed before its first checkpoint)."""
    from omegaconf import OmegaConf

    from motion_rvq.runs.ddp import launched_as_rank_zero

    job_overrides, swept = hydra_overrides()
    tb_root = run_dir / cfg.logger.name
    version = tensorboard_version(tb_root, run_name(swept), resuming=resuming)
    purge = {}
    if resumed_step is not None:
        if launched_as_rank_zero():
            max_steps = int(OmegaConf.select(cfg, "trainer.max_steps", default=-1) or -1)
            again = 0 < max_steps <= resumed_step  # no step to train: the last validation runs again
            for events in sorted((tb_root / version).glob("events.out.tfevents.*")):
                drop_events_past(events, resumed_step, keep_validation=not again)
    elif any((tb_root / version).glob("events.out.tfevents.*")):
        purge = {"purge_step": 0}  # started over: TensorBoard hides all the earlier session wrote
    return RunLogger(
        save_dir=str(run_dir),
        name=cfg.logger.name,
        version=version,
        default_hp_metric=False,
        run_config=OmegaConf.to_container(cfg, resolve=True),
        overrides=[*swept, *(o for o in job_overrides if o not in swept)],
        **purge,
    )
