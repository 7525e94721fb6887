"""The training config's schemas: structured configs, with a check on each field, that conf/ extends.

Registered in Hydra's ConfigStore (group `schema`) when this module is imported, before conf/ is
composed: conf/model, loss, optim and callbacks start from them (`- /schema/<group>@_here_`), so
that each default is defined once; the model's are RVQVAE's keyword defaults, the loss weights
compute_rvq_loss's. `build` runs the checks: a ConfigError naming the key, the value and what is
allowed. Fields are typed Any and nodes open (struct off), so that Hydra composes a bad value, an
added or a deleted key as in a plain YAML group, and the checks name it.
"""

from __future__ import annotations

import importlib.util
import inspect
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, make_dataclass
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from motion_rvq.checks import check_int
from motion_rvq.losses import compute_rvq_loss
from motion_rvq.model import RVQVAE


class ConfigError(ValueError):
    """A configuration that cannot run, found before training starts."""


def fail(key: str, value: Any, expected: str) -> None:
    value = OmegaConf.to_container(value, resolve=False) if OmegaConf.is_config(value) else value
    raise ConfigError(f"{key}={value!r}: {expected}")


def known(section: str, given: Mapping[str, Any], allowed: list[str]) -> None:
    for key in given:
        if key not in allowed:
            fail(f"{section}.{key}", given[key], f"unknown key; {section} has: {', '.join(allowed)}")


def integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


Check = Callable[[str, Any], None]  # (key, value) -> None, or ConfigError; a field's metadata["check"]


def that(test: Callable[[Any], bool], expected: str, optional: bool = False) -> Check:
    """`test(value)` (or value None, when optional), else ConfigError `key=value: expected`."""
    ok = (lambda v: v is None or test(v)) if optional else test
    return lambda key, value: None if ok(value) else fail(key, value, expected)


def at_least(minimum: int, optional: bool = False) -> Check:
    return lambda key, value: check_int(key, value, minimum, optional=optional, error=ConfigError)


def within(low: float, high: float = math.inf, low_open: bool = False, optional: bool = False) -> Check:
    test = (lambda v: v > low) if low_open else (lambda v: v >= low)
    bounds = f"{'(' if low_open else '['}{low}, {'inf)' if high == math.inf else f'{high}]'}"
    return that(lambda v: _number(v) and test(v) and v <= high, f"expected a number in {bounds}", optional)


def _one_of(*choices: str) -> Check:
    return that(lambda value: value in choices, f"expected one of {', '.join(choices)}")


class Checked:
    """A schema: building one runs each field's check, in field order, on the key `section.field`."""

    section = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            if "check" in f.metadata:
                f.metadata["check"](f"{self.section}.{f.name}".lstrip("."), getattr(self, f.name))


def build(schema: Any, given: Mapping[str, Any]) -> Any:
    """`schema(**given)`, checked, after naming a key of `given` that is not one of its fields."""
    known(schema.section, given, [f.name for f in fields(schema)])
    return schema(**given)


def allow_recompiles(count: int) -> None:
    """Let torch.compile keep at least `count` graphs of one function. The step has one per
    quantization-dropout depth in training and one for validation (Q + 1), per module in the
    process; past dynamo's default of 8, `fullgraph=True` makes the next depth a hard error
    (FailOnRecompileLimitHit) mid-training. Only ever raised, process-wide."""
    config = torch._dynamo.config
    name = "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit"  # torch < 2.6
    if getattr(config, name) < count:
        setattr(config, name, count)


BACKEND_LIBRARIES = {
    "tvm": "tvm",
    "openxla": "torch_xla",
    "onnxrt": "onnxruntime",
    "tensorrt": "torch_tensorrt",
}


def compile_backend(value: Any) -> str | None:
    """The `model.compile` setting -> the torch.compile backend of the training step, or None.

    false (or null): not compiled; true: torch.compile's default backend, inductor; a string: that
    backend ("eager" and "aot_eager" trace without generating code: for tests and debugging).
    """
    if value is None or isinstance(value, bool):
        return "inductor" if value else None
    listed = {*torch.compiler.list_backends(), "eager", "aot_eager"}  # + the debugging ones
    # those that need a library of their own, where it is missing: they would fail at the first step
    backends = sorted(
        b for b in listed if b not in BACKEND_LIBRARIES or importlib.util.find_spec(BACKEND_LIBRARIES[b])
    )
    if isinstance(value, str) and value in backends:
        return value
    raise ConfigError(
        f"model.compile={value!r}: expected false, true (torch.compile with inductor) or the name of a "
        f"torch.compile backend ({', '.join(backends)})"
    )


def _check_model(self: Any) -> None:
    """`compile`, then RVQVAE's own checks, by building it on the meta device (no weights)."""
    kwargs = {f.name: getattr(self, f.name) for f in fields(self)}
    compile_backend(kwargs.pop("compile"))
    try:
        with torch.device("meta"):
            RVQVAE(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"model.{e}") from None


def _keywords(fn: Callable, **meta: Check) -> list[tuple[str, Any, Any]]:
    """The keyword arguments of `fn` as fields typed Any, with their defaults."""
    params = inspect.signature(fn).parameters.values()
    return [
        (p.name, Any, field(default=p.default, metadata=meta)) for p in params if p.default is not p.empty
    ]


# RVQVAE's arguments, and `compile`, which the LightningModule reads (see compile_backend).
ModelConfig = make_dataclass(
    "ModelConfig",
    [*_keywords(RVQVAE), ("compile", Any, field(default=False))],
    bases=(Checked,),
    namespace={"section": "model", "__post_init__": _check_model},
)
# loss = rec + global_weight * global + vel_weight * vel + commit_weight * commit (compute_rvq_loss).
LossConfig = make_dataclass(
    "LossConfig",
    [f for f in _keywords(compute_rvq_loss, check=within(0.0)) if f[0].endswith("_weight")],
    bases=(Checked,),
    namespace={"section": "loss"},
)


@dataclass
class OptimConfig(Checked):
    """AdamW, a linear warm-up over `warmup_steps`, then `schedule`: constant, cosine (down to
    min_lr_ratio * lr at the last step) or step (lr *= gamma at each of `milestones`)."""

    section = "optim"
    lr: Any = field(default=2e-4, metadata={"check": within(0.0, low_open=True)})
    betas: Any = field(default=(0.9, 0.99), metadata={"check": that(
        lambda b: isinstance(b, (list, tuple)) and len(b) == 2 and all(_number(x) and 0 <= x < 1 for x in b),
        "expected two numbers in [0, 1), e.g. [0.9, 0.99]",
    )})  # fmt: skip
    weight_decay: Any = field(default=0.0, metadata={"check": within(0.0)})
    warmup_steps: Any = field(default=0, metadata={"check": at_least(0)})
    schedule: Any = field(default="constant", metadata={"check": _one_of("constant", "cosine", "step")})
    milestones: Any = field(default_factory=list, metadata={"check": that(
        lambda m: isinstance(m, list) and all(integer(s) and s >= 0 for s in m),
        "expected a list of steps (integers >= 0)",
    )})  # fmt: skip
    gamma: Any = field(default=0.1, metadata={"check": within(0.0, low_open=True)})
    min_lr_ratio: Any = field(default=0.0, metadata={"check": within(0.0, 1.0)})


@dataclass
class CheckpointConfig(Checked):
    """last.ckpt every `every_n_train_steps` (and at the end, and on SIGTERM); the best by `monitor`."""

    section = "callbacks.checkpoint"
    every_n_train_steps: Any = field(default=20, metadata={"check": at_least(0)})
    monitor: Any = field(default="val/mpjpe_mm", metadata={"check": that(
        lambda m: m is None or (isinstance(m, str) and m.startswith(("val/", "train/"))),
        "expected a logged metric such as 'val/mpjpe_mm'",
    )})  # fmt: skip


@dataclass
class CallbacksConfig(Checked):
    section = "callbacks"
    checkpoint: Any = field(
        default_factory=lambda: asdict(CheckpointConfig()),
        metadata={"check": lambda _, checkpoint: build(CheckpointConfig, checkpoint or {})},
    )
    progress_bar: Any = field(default="rich", metadata={"check": _one_of("rich", "tqdm", "none")})
    num_render_motions: Any = field(default=4, metadata={"check": at_least(0)})
    extra: Any = field(default_factory=list, metadata={"check": that(
        lambda e: isinstance(e or [], list) and all(isinstance(c, dict) and "_target_" in c for c in e or []),
        "expected a list of {_target_: module.Class, ...} Lightning callbacks",
    )})  # fmt: skip


@dataclass
class LoggerConfig(Checked):
    """TensorBoard's event files go to <run dir>/<name>/: one directory name, in the run directory."""

    section = "logger"
    name: Any = field(default="tensorboard", metadata={"check": that(
        lambda v: isinstance(v, str) and v not in ("", ".", "..") and "/" not in v and "\\" not in v,
        "expected a directory name (the event files go into <run dir>/<name>/)",
    )})  # fmt: skip


_BOOL = {"check": that(lambda value: value in (None, True, False), "expected true or false")}
_PATH = {
    "check": that(lambda value: isinstance(value, str) and value != "", "expected a path", optional=True)
}


@dataclass
class EvaluatorConfig(Checked):
    """The user's downloaded text-to-motion evaluator (FID and Diversity; `motion_rvq.evaluator`):
    `dir` is its checkpoints/ folder (holding t2m/ and kit/), or the three files are given. Training
    reports val/fid every `every_n_val` validations when one is given."""

    section = "evaluator"
    dir: Any = field(default=None, metadata=_PATH)
    checkpoint: Any = field(default=None, metadata=_PATH)
    mean_path: Any = field(default=None, metadata=_PATH)
    std_path: Any = field(default=None, metadata=_PATH)
    dataset: Any = field(default="auto", metadata={"check": _one_of("auto", "t2m", "kit")})
    trust_checkpoint: Any = field(default=False, metadata=_BOOL)
    every_n_val: Any = field(default=1, metadata={"check": at_least(1)})

    @property
    def given(self) -> bool:
        return any(v is not None for v in (self.dir, self.checkpoint, self.mean_path, self.std_path))


_TOP = {
    "seed": {"check": at_least(0)},
    "resume_fallback": _BOOL,
    "eval_train_split": _BOOL,
    "ddp_timeout_s": {"check": within(0.0, low_open=True, optional=True)},  # see motion_rvq.runs.ddp
}
_KEYS = (
    "model data loss optim trainer logger callbacks evaluator paths seed ckpt_path resume resume_fallback "
    "eval_train_split ddp_timeout_s"
)
# The top level of conf/train.yaml (its values are there; the groups are checked on their own).
TrainConfig = make_dataclass(
    "TrainConfig", [(k, Any, field(metadata=_TOP.get(k))) for k in _KEYS.split()], bases=(Checked,)
)


for _schema in (
    ModelConfig,
    LossConfig,
    OptimConfig,
    CallbacksConfig,
    EvaluatorConfig,
):  # open nodes: struct off
    ConfigStore.instance().store(
        group="schema", name=_schema.section, node=OmegaConf.structured(_schema, flags={"struct": False})
    )
