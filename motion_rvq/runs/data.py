"""Which data a command reads: the data a checkpoint was trained on (saved in the checkpoint, or
for an older one in its run's config.yaml), or the data the command line chose."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from motion_rvq.config.checks import check_data
from motion_rvq.runs.resume import RUN_CONFIG, override_keys


@dataclass(frozen=True)
class DataChoice:
    """Which data a command reads (`name`: demo, synthetic, humanml3d, ...) and how it was chosen."""

    name: str
    source: str


def data_label(data: Any, choice: str | None = None) -> str:
    """A data config's name for output lines: the data group option Hydra chose (`choice`), else
    its builder (demo, synthetic), else its directory's name."""
    return str(choice or data.get("builder") or Path(str(data.get("data_dir", "?"))).name)


def data_choice(cfg: DictConfig) -> str:
    """The data group option of this run (demo, synthetic, humanml3d, ...) as Hydra chose it in
    the run's first session (a resumed run's command line has none: Hydra's default is demo);
    the data's builder or directory name outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    choice = None
    if cfg.get("resume"):
        choice = first_session_choice(Path(str(cfg.resume)), "data")
    elif HydraConfig.initialized():
        choice = HydraConfig.get().runtime.choices.get("data")
    return data_label(cfg.data, choice)


def first_session_choice(run_dir: Path, group: str) -> str | None:
    """The option of config group `group` that the first session of the run in `run_dir` used,
    from the copy of Hydra's record it kept (None for a run that kept none)."""
    from motion_rvq.runs.resume import HYDRA_RECORD

    try:
        record = yaml.safe_load((run_dir / HYDRA_RECORD / "hydra.yaml").read_text())
        choice = record["hydra"]["runtime"]["choices"].get(group)
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    return str(choice) if choice is not None else None


def make_datamodule(cfg: DictConfig) -> Any:
    """The configured MotionDataModule, its directory built when it has a builder.

    `cfg.data` is checked first (`check_data`): a data_dir whose parent does not exist is one
    ConfigError naming data.data_dir, before anything is built.
    """
    from hydra.utils import instantiate

    check_data(cfg)
    dm = instantiate(cfg.data, _convert_="all")
    dm.prepare_data()
    return dm


@dataclass(frozen=True)
class RunConfig:
    """The saved config of the training run that wrote a checkpoint (motion-rvq-train's config.yaml)."""

    path: Path
    config: DictConfig

    @property
    def data_name(self) -> str:
        """The run's data group option (demo, synthetic, humanml3d, ...), as Hydra recorded it; else
        the data's builder or directory name."""
        hydra_yaml = self.path.parent / ".hydra" / "hydra.yaml"
        try:
            choice = OmegaConf.select(OmegaConf.load(hydra_yaml), "hydra.runtime.choices.data")
        except (OSError, ValueError, yaml.YAMLError, OmegaConfBaseException):
            choice = None
        return data_label(self.config.data, choice)


def find_run_config(tokenizer: Any) -> RunConfig | None:
    """The config.yaml of the run that trained `tokenizer`: beside its checkpoint or one level up
    (RUN_DIR/checkpoints/last.ckpt), and only one whose model config is the checkpoint's (a
    config.yaml of another run is not taken for it). None when there is none."""
    ckpt = Path(tokenizer.ckpt_path).absolute()
    model = tokenizer.config.get("model") or {}
    for directory in (ckpt.parent, ckpt.parent.parent):
        path = directory / RUN_CONFIG
        try:
            saved = OmegaConf.load(path) if path.is_file() else None
        except (OSError, ValueError, yaml.YAMLError, OmegaConfBaseException):
            saved = None
        if not isinstance(saved, DictConfig) or not isinstance(saved.get("data"), DictConfig):
            continue
        saved_model = OmegaConf.to_container(saved.get("model") or OmegaConf.create(), resolve=True)
        if {k: v for k, v in saved_model.items() if k in model} == model and set(model) <= set(saved_model):
            return RunConfig(path, saved)
    return None


def choose_data(
    cfg: DictConfig, tokenizer: Any, overrides: Sequence[str] | None, choice: str | None = None
) -> tuple[DictConfig, DataChoice]:
    """The config whose `data` an eval or tokenize run reads, and which data that is.

    `overrides` are the command line's (Hydra's task overrides). With `data=NAME` among them, or
    None (an in-process caller composed the config it means), `cfg.data` as it is. Otherwise the
    data the checkpoint was trained on, with the command line's `data.key=value` settings on top:
    the `data` that motion-rvq-train saves in the checkpoint, or for an older checkpoint the `data`
    of its run's config.yaml (`find_run_config`). Without either, `cfg.data`
    (eval.yaml's default, data=demo) and a warning that says so. `choice`: the data group option
    Hydra composed (its runtime choice), for the name.
    """
    keys = None if overrides is None else override_keys(overrides)
    own_name = data_label(cfg.data, choice)
    if keys is None or "data" in keys:
        return cfg, DataChoice(own_name, "as given" if keys is None else "data= on the command line")
    saved = tokenizer.config.get("data")
    if isinstance(saved, dict):  # written by motion-rvq-train into the checkpoint itself
        name = str(tokenizer.config.get("data_name") or own_name)
        source = "the checkpoint's training data"
        if "data.data_dir" in keys:  # its config, another directory: not what it trained on
            source = "the checkpoint's data config, data.data_dir from the command line"
        return _with_data(cfg, saved, keys), DataChoice(name, source)
    run = find_run_config(tokenizer)  # a checkpoint of an older version: its run's config.yaml
    if run is None:
        logging.getLogger(__name__).warning(
            "no config.yaml of the training run beside %s (or one level up): reading data=%s, the "
            "default; pass data=... for the data the checkpoint was trained on",
            tokenizer.ckpt_path,
            own_name,
        )
        return cfg, DataChoice(own_name, "the default: no run config.yaml found beside the checkpoint")
    data = OmegaConf.to_container(run.config.data, resolve=True)
    return _with_data(cfg, data, keys), DataChoice(
        run.data_name, f"the checkpoint's training data, from {run.path}"
    )


def _with_data(cfg: DictConfig, data: dict[str, Any], keys: Sequence[str]) -> DictConfig:
    """`cfg` with `data` as its data section, the command line's `data.key=value` on top."""
    data = OmegaConf.create(data)
    for key in keys:
        if key.startswith("data."):
            OmegaConf.update(data, key[len("data.") :], OmegaConf.select(cfg, key), force_add=True)
    chosen = cfg.copy()
    with open_dict(chosen):
        chosen.data = data
    return chosen


def describe_data(name: str, data_dir: str | Path, source: str, split: str) -> str:
    """'data=synthetic (/abs/dir; the checkpoint's training data, from ...), test split', for output lines."""
    return f"data={name} ({data_dir}; {source}), {split} split"
