"""Checks of a training config before anything is built: one line naming the key, the value given
and what is allowed, e.g. `model.num_quantizers=0: expected an integer >= 1`. `check_overrides`
runs before Hydra composes; `validate_config` on the composed config (the schemas' checks, and
those of the model, the trainer and the datamodule, by their real constructors).
"""

from __future__ import annotations

import functools
import inspect
import os
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, get_args

from omegaconf import DictConfig, ListConfig, OmegaConf

from motion_rvq.config import schema
from motion_rvq.config.schema import ConfigError
from motion_rvq.fid import FID_KEY


def _section(cfg: DictConfig, key: str) -> dict[str, Any]:
    node = cfg.get(key)
    if node is not None and not isinstance(node, DictConfig):
        schema.fail(key, node, "expected a config group (a mapping)")
    return {} if node is None else OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def validate_config(cfg: DictConfig) -> None:
    """ConfigError (one line: key, value, what is allowed) for the first problem of `cfg`."""
    top = [f.name for f in fields(schema.TrainConfig)]
    for key in cfg:
        if key not in top:
            schema.fail(str(key), cfg.get(key), f"unknown top-level key; the config has: {', '.join(top)}")
    schema.TrainConfig(**{key: cfg.get(key) for key in top})
    data, model = _section(cfg, "data"), _section(cfg, "model")
    schema.build(schema.ModelConfig, model)
    dim = data.get("feature_dim")
    for key in ("input_dim", "output_dim"):
        if dim is not None and key in model and model[key] != dim:
            schema.fail(
                f"model.{key}", model[key], f"expected data.feature_dim ({dim}), the features' dimension"
            )
    schema.build(schema.LossConfig, _section(cfg, "loss"))
    schema.build(schema.OptimConfig, _section(cfg, "optim"))
    _check_trainer(_section(cfg, "trainer"))
    schema.build(schema.LoggerConfig, _section(cfg, "logger"))
    callbacks = schema.build(schema.CallbacksConfig, _section(cfg, "callbacks"))
    evaluator = schema.build(schema.EvaluatorConfig, _section(cfg, "evaluator"))
    if callbacks.checkpoint.get("monitor") == FID_KEY and not evaluator.given:
        schema.fail(
            "callbacks.checkpoint.monitor",
            FID_KEY,
            "val/fid needs the text-to-motion evaluator: set evaluator.dir=<its checkpoints/ folder>",
        )
    _check_data(data, cfg)


def _check_trainer(trainer: dict[str, Any]) -> None:
    from lightning.fabric.connector import _PRECISION_INPUT  # the precisions Lightning accepts

    skip = ("self", "logger", "callbacks", "plugins")
    schema.known("trainer", trainer, [p for p in trainer_parameters() if p not in skip])
    steps, epochs = trainer.get("max_steps", -1), trainer.get("max_epochs")
    schema.at_least(-1)("trainer.max_steps", steps)
    schema.at_least(-1, optional=True)("trainer.max_epochs", epochs)
    if steps == -1 and epochs in (None, -1):
        schema.fail("trainer.max_steps", steps, "expected a step count (or set trainer.max_epochs)")
    if steps == 0:
        schema.fail("trainer.max_steps", steps, "expected a step count >= 1 (or -1 with trainer.max_epochs)")
    precisions = [value for literal in get_args(_PRECISION_INPUT) for value in get_args(literal)]
    # half weights (16-true, bf16-true, transformer-engine) would take the EMA codebooks out of float32
    precisions = [p for p in precisions if not str(p).endswith("-true") or str(p) in ("32-true", "64-true")]
    precisions = [p for p in precisions if not str(p).startswith("transformer-engine")]
    interval = "expected training batches (an integer >= 1) or an epoch fraction in (0, 1]"
    checks = {  # for the keys given, in this order
        "val_check_interval": schema.that(lambda v: (schema.integer(v) and v >= 1) or (isinstance(v, float) and 0 < v <= 1), interval, True),
        "check_val_every_n_epoch": schema.at_least(1, optional=True),
        **dict.fromkeys(("log_every_n_steps", "num_nodes", "accumulate_grad_batches"), schema.at_least(1)),
        "precision": schema.that(lambda p: p in precisions, "expected 32-true, bf16-mixed, 16-mixed or 64-true (not half weights: the EMA codebooks stay float32)"),
        "gradient_clip_val": schema.within(0.0, optional=True),
        "devices": schema.that(lambda d: d == "auto" or (schema.integer(d) and d >= -1 and d != 0) or isinstance(d, (str, list)),
                               "expected 'auto', a count >= 1, -1 (all) or a list of device ids"),
    }  # fmt: skip
    for key, check in checks.items():
        if key in trainer:
            check(f"trainer.{key}", trainer[key])


def check_data(cfg: DictConfig) -> None:
    """ConfigError (one line) for the first problem of `cfg.data` alone: its keys, its values
    (the datamodule's own checks) and its data_dir; for the commands that only read data."""
    _check_data(_section(cfg, "data"), cfg)


def _check_data(data: dict[str, Any], cfg: DictConfig) -> None:
    from hydra.utils import get_class

    target = data.get("_target_")
    if not isinstance(target, str):
        schema.fail(
            "data._target_",
            target,
            "expected a LightningDataModule class path, e.g. datamodules.MotionDataModule",
        )
    try:
        cls = get_class(target)
    except Exception:  # Hydra wraps import errors in several types
        schema.fail("data._target_", target, "expected an importable LightningDataModule class")
    params = inspect.signature(cls).parameters
    kwargs = {k: v for k, v in data.items() if not k.startswith("_")}
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        schema.known("data", kwargs, [p for p in params if p != "self"])
    try:
        cls(**kwargs)  # its own checks; reads nothing
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e) if str(e).startswith("data.") else f"data.{e}") from None
    if "data_dir" in data:
        _check_data_dir(data, cfg)


def _check_data_dir(data: dict[str, Any], cfg: DictConfig) -> None:
    """An existing directory; a built dataset (demo, synthetic) may create it inside the cache
    (paths.data_dir) or in an existing parent directory."""
    data_dir = Path(str(data["data_dir"])).expanduser()
    if data_dir.is_dir():
        return
    if data_dir.exists():
        schema.fail("data.data_dir", str(data_dir), "expected a directory, found a file")
    if data.get("builder"):
        cache = OmegaConf.select(cfg, "paths.data_dir", default=None)
        where = Path(os.path.abspath(data_dir))  # '..' resolved: a path cannot climb out of the cache
        cache = None if cache is None else Path(os.path.abspath(Path(str(cache)).expanduser()))
        if (cache is not None and cache in where.parents) or where.parent.is_dir():
            return
        schema.fail(
            "data.data_dir",
            str(data_dir),
            f"no such directory, nor its parent: data={data['builder']} builds its files into data_dir, "
            "which must be inside paths.data_dir or an existing directory",
        )
    schema.fail(
        "data.data_dir",
        str(data_dir),
        "no such directory: expected a dataset directory with new_joint_vecs/<name>.npy and train.txt, "
        "val.txt, test.txt (set data.data_dir, or MOTION_RVQ_DATA_DIR for the cache root)",
    )


def check_overrides(
    config_dir: str, config_name: str, argv: list[str], trainer_args: list[str] | None = None
) -> str | None:
    """The one-line problem with the command line's overrides, or None when Hydra may compose: a
    `key=value` whose key is not in the config, a `group=option` not in the group (sweeps `a,b`
    too). Flags other than -m are left to Hydra. `trainer.<arg>=` for a Lightning Trainer
    argument that the config does not set is no problem: it is appended to `trainer_args`, for
    the caller to add (as `+trainer.<arg>=`)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    if any(a.startswith("-") and a not in ("-m", "--multirun") for a in argv):
        return None
    texts = [a for a in argv if not a.startswith("-")]
    try:
        overrides = overrides_parser().parse_overrides(texts)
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
            if trainer_args is not None and parent == "trainer" and leaf in trainer_parameters():
                trainer_args.append(text)
                continue
            node = OmegaConf.select(cfg, parent) if parent else cfg
            if isinstance(node, DictConfig):
                where, has = parent or "the config", ", ".join(str(k) for k in node)
                return f"{text}: unknown key {leaf!r} in {where}; {where} has: {has} (use +{key}=... to add a key)"
            if isinstance(node, ListConfig):
                return None
            return f"{text}: unknown key {key!r} ({parent or 'the config'} has no such entry)"
    return None


_MISSING = object()


def quoted_if_needed(arg: str) -> str:
    """`key=value` with the value quoted where Hydra's grammar cannot read it bare but can quoted:
    a path with letters outside ASCII (`ckpt_path=/home/zoë/run/...`), which Hydra's lexer
    refuses unquoted. Anything else is returned as it is."""
    from hydra.errors import HydraException

    key, sep, value = arg.partition("=")
    quote = next((q for q in ("'", '"') if q not in value), None)
    if arg.startswith("-") or not sep or not value or value[0] in "'\"[{(" or quote is None:
        return arg
    for candidate in (arg, f"{key}={quote}{value}{quote}"):
        try:
            overrides_parser().parse_overrides([candidate])
            return candidate
        except HydraException:
            continue
    return arg


@functools.cache
def overrides_parser() -> Any:
    """Hydra's override parser, built once per command."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create()


def trainer_parameters() -> list[str]:
    """The arguments of Lightning's Trainer, in its order (what `trainer.<arg>=` may set)."""
    import lightning as L

    return list(inspect.signature(L.Trainer).parameters)


def checked_hydra_main(command: str, config_dir: str, config_name: str, main: Any) -> None:
    """Run the Hydra app `main` after `check_overrides`: a bad key or group option on the
    command line is one line on stderr and exit code 2. Ctrl-C where Hydra itself runs (between
    a sweep's jobs, composing the config) is one line and exit code 130, not a traceback; the
    jobs stop on it themselves (a run records it, a sweep stops)."""
    sys.argv = [sys.argv[0], *map(quoted_if_needed, sys.argv[1:])]
    added: list[str] = []
    problem = check_overrides(config_dir, config_name, sys.argv[1:], added)
    if problem:
        print(f"{command}: bad override {problem}", file=sys.stderr)
        sys.exit(2)
    sys.argv = [f"+{arg}" if arg in added else arg for arg in sys.argv]  # any Trainer argument
    try:
        main()
    except KeyboardInterrupt:
        from motion_rvq.runs.sweeps import rerun_hint

        sweep = any(arg in ("-m", "--multirun") for arg in sys.argv[1:])
        again = f"; the jobs it completed are kept: {rerun_hint()} to continue the sweep" if sweep else ""
        print(f"{command}: stopped by Ctrl-C (SIGINT){again}", file=sys.stderr)
        sys.exit(130)
