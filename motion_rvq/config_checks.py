"""Checks of a composed training config, before anything is built or trained.

Every problem is one line that names the config key, the value given and what is allowed, e.g.
`model.num_quantizers=0: expected an integer >= 1`. Two stages:

- `check_overrides` runs before Hydra composes (the command line's keys): a key that is not in
  the config, or a group option that does not exist, is one line instead of Hydra's
  multi-line composition error.
- `validate_config` runs on the composed config: unknown keys (also those added with `+`),
  values out of range for the model, loss, optimiser, trainer, data and callbacks, input and
  output dims that do not match the data's, and a data_dir that does not exist.
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

TOP_LEVEL = (
    "model",
    "data",
    "loss",
    "optim",
    "trainer",
    "logger",
    "callbacks",
    "paths",
    "seed",
    "ckpt_path",
    "resume",
    "resume_fallback",
    "eval_train_split",
)
LOSS_KEYS = ("global_weight", "vel_weight", "commit_weight")
OPTIM_KEYS = (
    "lr",
    "betas",
    "weight_decay",
    "warmup_steps",
    "schedule",
    "milestones",
    "gamma",
    "min_lr_ratio",
)
SCHEDULES = ("constant", "cosine", "step")
PROGRESS_BARS = ("rich", "tqdm", "none")
PRECISIONS = (
    "32-true", "32", 32, "16-mixed", "16", 16, "bf16-mixed", "bf16", "bf16-true", "16-true",
    "64-true", "64", 64, "transformer-engine", "transformer-engine-float16",
)  # fmt: skip
MODEL_EXTRA_KEYS = ("compile",)  # read by the LightningModule, not by RVQVAE


class ConfigError(ValueError):
    """A configuration that cannot run, found before training starts."""


def _fmt(value: Any) -> str:
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value, resolve=False)
    return repr(value) if isinstance(value, str) else str(value)


def _fail(key: str, value: Any, expected: str) -> None:
    raise ConfigError(f"{key}={_fmt(value)}: {expected}")


def _known(section: str, given: Mapping[str, Any], allowed: tuple[str, ...] | list[str]) -> None:
    for key in given:
        if key not in allowed:
            _fail(f"{section}.{key}", given[key], f"unknown key; {section} has: {', '.join(allowed)}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_int(key: str, value: Any, minimum: int, optional: bool = False) -> None:
    if optional and value is None:
        return
    if not _integer(value) or value < minimum:
        _fail(key, value, f"expected an integer >= {minimum}{' or null' if optional else ''}")


def _check_range(key: str, value: Any, low: float, high: float = math.inf, low_open: bool = False) -> None:
    ok = _number(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        upper = "inf)" if high == math.inf else f"{high}]"
        _fail(key, value, f"expected a number in {bracket}{low}, {upper}")


def _section(cfg: DictConfig, key: str) -> dict[str, Any]:
    node = cfg.get(key)
    if node is None:
        return {}
    if not isinstance(node, DictConfig):
        _fail(key, node, "expected a config group (a mapping)")
    return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def validate_config(cfg: DictConfig) -> None:
    """ConfigError (one line: key, value, what is allowed) for the first problem of `cfg`."""
    for key in cfg:
        if key not in TOP_LEVEL:
            _fail(str(key), cfg.get(key), f"unknown top-level key; the config has: {', '.join(TOP_LEVEL)}")
    if not _integer(cfg.get("seed")) or cfg.seed < 0:
        _fail("seed", cfg.get("seed"), "expected an integer >= 0")
    if cfg.get("resume_fallback") not in (None, True, False):
        _fail("resume_fallback", cfg.get("resume_fallback"), "expected true or false")
    if cfg.get("eval_train_split") not in (None, True, False):
        _fail("eval_train_split", cfg.get("eval_train_split"), "expected true or false")
    data = _section(cfg, "data")
    _check_model(_section(cfg, "model"), data)
    _check_loss(_section(cfg, "loss"))
    _check_optim(_section(cfg, "optim"))
    _check_trainer(_section(cfg, "trainer"))
    _check_callbacks(_section(cfg, "callbacks"))
    _check_data(data, cfg)


def _check_model(model: dict[str, Any], data: dict[str, Any]) -> None:
    import torch

    from motion_rvq.model import RVQVAE

    params = [p for p in inspect.signature(RVQVAE).parameters if p != "self"]
    _known("model", model, [*params, *MODEL_EXTRA_KEYS])
    from motion_rvq.module import compile_backend

    try:
        compile_backend(model.get("compile"))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        with torch.device("meta"):  # the model's own checks, without allocating its weights
            RVQVAE(**{k: v for k, v in model.items() if k not in MODEL_EXTRA_KEYS})
    except (ValueError, TypeError) as e:
        raise ConfigError(f"model.{e}") from None
    dim = data.get("feature_dim")
    for key in ("input_dim", "output_dim"):
        if dim is not None and key in model and model[key] != dim:
            _fail(f"model.{key}", model[key], f"expected data.feature_dim ({dim}), the features' dimension")


def _check_loss(loss: dict[str, Any]) -> None:
    _known("loss", loss, LOSS_KEYS)
    for key, value in loss.items():
        _check_range(f"loss.{key}", value, 0.0)


def _check_optim(optim: dict[str, Any]) -> None:
    _known("optim", optim, OPTIM_KEYS)
    if "lr" in optim:
        _check_range("optim.lr", optim["lr"], 0.0, low_open=True)
    betas = optim.get("betas", (0.9, 0.99))
    if not (
        isinstance(betas, (list, tuple)) and len(betas) == 2 and all(_number(b) and 0 <= b < 1 for b in betas)
    ):
        _fail("optim.betas", betas, "expected two numbers in [0, 1), e.g. [0.9, 0.99]")
    for key in ("weight_decay",):
        if key in optim:
            _check_range(f"optim.{key}", optim[key], 0.0)
    if "warmup_steps" in optim:
        _check_int("optim.warmup_steps", optim["warmup_steps"], 0)
    if optim.get("schedule", "constant") not in SCHEDULES:
        _fail("optim.schedule", optim.get("schedule"), f"expected one of {', '.join(SCHEDULES)}")
    milestones = optim.get("milestones", [])
    if not (isinstance(milestones, list) and all(_integer(m) and m >= 0 for m in milestones)):
        _fail("optim.milestones", milestones, "expected a list of steps (integers >= 0)")
    if "gamma" in optim:
        _check_range("optim.gamma", optim["gamma"], 0.0, low_open=True)
    if "min_lr_ratio" in optim:
        _check_range("optim.min_lr_ratio", optim["min_lr_ratio"], 0.0, 1.0)


def _check_trainer(trainer: dict[str, Any]) -> None:
    import lightning as L

    params = [
        p
        for p in inspect.signature(L.Trainer).parameters
        if p not in ("self", "logger", "callbacks", "plugins")
    ]
    _known("trainer", trainer, params)
    _check_int("trainer.max_steps", trainer.get("max_steps", -1), -1)
    _check_int("trainer.max_epochs", trainer.get("max_epochs"), -1, optional=True)
    if trainer.get("max_steps", -1) == -1 and trainer.get("max_epochs") in (None, -1):
        _fail(
            "trainer.max_steps",
            trainer.get("max_steps", -1),
            "expected a step count (or set trainer.max_epochs)",
        )
    interval = trainer.get("val_check_interval")
    if interval is not None and not (
        (_integer(interval) and interval >= 1) or (isinstance(interval, float) and 0 < interval <= 1)
    ):
        _fail(
            "trainer.val_check_interval",
            interval,
            "expected training batches (an integer >= 1) or an epoch fraction in (0, 1]",
        )
    _check_int("trainer.check_val_every_n_epoch", trainer.get("check_val_every_n_epoch"), 1, optional=True)
    _check_int("trainer.log_every_n_steps", trainer.get("log_every_n_steps", 1), 1)
    _check_int("trainer.num_nodes", trainer.get("num_nodes", 1), 1)
    _check_int("trainer.accumulate_grad_batches", trainer.get("accumulate_grad_batches", 1), 1)
    if "precision" in trainer and trainer["precision"] not in PRECISIONS:
        _fail(
            "trainer.precision",
            trainer["precision"],
            "expected 32-true, bf16-mixed, 16-mixed (or another Lightning precision)",
        )
    clip = trainer.get("gradient_clip_val")
    if clip is not None:
        _check_range("trainer.gradient_clip_val", clip, 0.0)
    devices = trainer.get("devices", "auto")
    if not (
        devices == "auto"
        or (_integer(devices) and devices >= -1 and devices != 0)
        or isinstance(devices, (str, list))
    ):
        _fail("trainer.devices", devices, "expected 'auto', a count >= 1, -1 (all) or a list of device ids")


def _check_callbacks(callbacks: dict[str, Any]) -> None:
    _known("callbacks", callbacks, ("checkpoint", "progress_bar", "num_render_motions", "extra"))
    checkpoint = callbacks.get("checkpoint") or {}
    _known("callbacks.checkpoint", checkpoint, ("every_n_train_steps", "monitor"))
    _check_int("callbacks.checkpoint.every_n_train_steps", checkpoint.get("every_n_train_steps", 0), 0)
    monitor = checkpoint.get("monitor")
    if monitor is not None and not (isinstance(monitor, str) and monitor.startswith(("val/", "train/"))):
        _fail("callbacks.checkpoint.monitor", monitor, "expected a logged metric such as 'val/mpjpe_mm'")
    bar = callbacks.get("progress_bar", "rich")
    if bar not in PROGRESS_BARS:
        _fail("callbacks.progress_bar", bar, f"expected one of {', '.join(PROGRESS_BARS)}")
    _check_int("callbacks.num_render_motions", callbacks.get("num_render_motions", 0), 0)
    extra = callbacks.get("extra") or []
    if not isinstance(extra, list) or not all(isinstance(e, dict) and "_target_" in e for e in extra):
        _fail(
            "callbacks.extra", extra, "expected a list of {_target_: module.Class, ...} Lightning callbacks"
        )


def check_data(cfg: DictConfig) -> None:
    """ConfigError (one line) for the first problem of `cfg.data` alone: its keys, its values
    (the datamodule's own checks) and its data_dir; for the commands that only read data."""
    _check_data(_section(cfg, "data"), cfg)


def _check_data(data: dict[str, Any], cfg: DictConfig) -> None:
    from hydra.utils import get_class

    target = data.get("_target_")
    if not isinstance(target, str):
        _fail(
            "data._target_",
            target,
            "expected a LightningDataModule class path, e.g. datamodules.MotionDataModule",
        )
    try:
        cls = get_class(target)
    except Exception:  # Hydra wraps import errors in several types
        _fail("data._target_", target, "expected an importable LightningDataModule class")
    params = inspect.signature(cls).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        _known(
            "data",
            {k: v for k, v in data.items() if not k.startswith("_")},
            [p for p in params if p != "self"],
        )
    try:
        cls(**{k: v for k, v in data.items() if not k.startswith("_")})  # its own checks; reads nothing
    except (ValueError, TypeError) as e:
        message = str(e)
        raise ConfigError(message if message.startswith("data.") else f"data.{message}") from None
    if "data_dir" in data:
        _check_data_dir(data, cfg)


def _check_data_dir(data: dict[str, Any], cfg: DictConfig) -> None:
    """An existing directory; a built dataset (demo, synthetic) may create it inside the cache
    (paths.data_dir) or in an existing parent directory."""
    data_dir = Path(str(data["data_dir"])).expanduser()
    if data_dir.is_dir():
        return
    if data_dir.exists():
        _fail("data.data_dir", str(data_dir), "expected a directory, found a file")
    if data.get("builder"):
        cache = OmegaConf.select(cfg, "paths.data_dir", default=None)
        where = Path(os.path.abspath(data_dir))  # '..' resolved: a path cannot climb out of the cache
        inside_cache = (
            cache is not None and Path(os.path.abspath(Path(str(cache)).expanduser())) in where.parents
        )
        if inside_cache or where.parent.is_dir():
            return
        _fail(
            "data.data_dir",
            str(data_dir),
            f"no such directory, nor its parent: data={data['builder']} builds its files into data_dir, "
            "which must be inside paths.data_dir or an existing directory",
        )
    _fail(
        "data.data_dir",
        str(data_dir),
        "no such directory: expected a dataset directory with new_joint_vecs/<name>.npy and train.txt, "
        "val.txt, test.txt (set data.data_dir, or MOTION_RVQ_DATA_DIR for the cache root)",
    )


# ---------------------------------------------------------------------------------------------
# Before composition: the command line's keys


def check_overrides(config_dir: str, config_name: str, argv: list[str]) -> str | None:
    """The one-line problem with the command line's overrides, or None when Hydra may compose.

    Checks that each plain `key=value` names a key of the config and each `group=option` an
    option of the group; sweeps (`a,b`, range(...)) are checked by key. Flags other than -m are
    left to Hydra.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    if any(a.startswith("-") and a not in ("-m", "--multirun") for a in argv):
        return None
    texts = [a for a in argv if not a.startswith("-")]
    try:
        overrides = OverridesParser.create().parse_overrides(texts)
    except HydraException as e:
        return " ".join(str(e).split())
    root = Path(config_dir)
    groups, plain = [], []
    for text, override in zip(texts, overrides, strict=True):
        key = override.key_or_group
        if key.startswith("hydra") or override.package is not None:
            continue
        is_group = (root / key).is_dir()
        if is_group and not override.is_delete():
            options = sorted(p.stem for p in (root / key).glob("*.yaml"))
            values = override.sweep_string_iterator() if override.is_sweep_override() else [override.value()]
            for value in values:
                if value is not None and str(value) not in options and str(value) != "null":
                    return f"{text}: {key}={value} is not an option of the {key} group; options: {', '.join(options)}"
            first = next(iter(override.sweep_string_iterator())) if override.is_sweep_override() else None
            groups.append(f"{key}={first}" if first is not None else text)
        elif not is_group and not override.is_add() and not override.is_force_add():
            plain.append((text, key))
    if not plain:
        return None
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=groups)
    except Exception:  # let Hydra itself report a composition it cannot do
        return None
    finally:
        GlobalHydra.instance().clear()
    for text, key in plain:
        if OmegaConf.select(cfg, key, default=_MISSING, throw_on_missing=False) is _MISSING:
            parent, _, leaf = key.rpartition(".")
            node = OmegaConf.select(cfg, parent) if parent else cfg
            if isinstance(node, DictConfig):
                known = ", ".join(str(k) for k in node)
                where = parent or "the config"
                return f"{text}: unknown key {leaf!r} in {where}; {where} has: {known} (use +{key}=... to add a key)"
            if isinstance(node, ListConfig):
                return None
            return f"{text}: unknown key {key!r} ({parent or 'the config'} has no such entry)"
    return None


_MISSING = object()


def checked_hydra_main(command: str, config_dir: str, config_name: str, main: Any) -> None:
    """Run the Hydra app `main` after `check_overrides`: a bad key or group option on the
    command line is one line on stderr and exit code 2."""
    import sys

    problem = check_overrides(config_dir, config_name, sys.argv[1:])
    if problem:
        print(f"{command}: bad override {problem}", file=sys.stderr)
        sys.exit(2)
    main()
