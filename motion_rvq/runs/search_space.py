"""A search space in Hydra's override grammar, as Optuna distributions, and back to overrides.

    model.num_embeddings=choice(256, 512, 1024)     one of these (also written 256,512,1024)
    model.num_quantizers=range(2, 8, 2)             an integer 2, 4 or 6
    loss.vel_weight=interval(0, 4)                  a float in [0, 4]
    optim.lr=tag(log, interval(1e-5, 1e-3))         on a log scale; tag(int, interval(..)): integers

`search_space` splits the sweeper's params and the command line into the searched keys and the
fixed overrides that every trial gets; `grid_points` and `make_sampler` give the trials their values.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import optuna
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import Override

SAMPLERS = ("tpe", "random", "grid")


class SearchError(ValueError):
    """The search cannot start or go on as configured: one line says why and what to do."""


@dataclass(frozen=True)
class Param:
    """One searched config key: its Optuna distribution, and how a value is written back as an override."""

    name: str  # the config key, the study's parameter name
    key: str  # as the override writes it (with a leading + or ++)
    distribution: Any
    spelled: tuple[str, ...] = ()  # a choice's options as the override grammar writes them
    text: str = ""  # the search space as given

    def override(self, value: Any) -> str:
        """`key=value` for one of the distribution's values."""
        if self.spelled:
            return f"{self.key}={self.spelled[list(self.distribution.choices).index(value)]}"
        return f"{self.key}={value!r}" if isinstance(value, float) else f"{self.key}={value}"

    def first(self) -> str:
        """The override of one value of the space (its first choice, or its low end)."""
        choices = getattr(self.distribution, "choices", None)
        return self.override(choices[0] if choices is not None else self.distribution.low)


def param_of(override: Override) -> Param:
    """The Param of a sweep override; SearchError for a sweep that cannot be searched."""
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    sweep, text = override.value(), override.input_line or override.key_or_group
    tags = set(getattr(sweep, "tags", None) or ())
    name, key = override.key_or_group, override.get_key_element()
    if isinstance(sweep, IntervalSweep) and tags <= {"log", "int"}:
        low, high, log = float(sweep.start), float(sweep.end), "log" in tags
        if not low < high or (log and low <= 0):
            raise SearchError(
                f"{text}: expected interval(low, high) with low < high"
                + (", low > 0 on a log scale" if log else "")
            )
        if "int" in tags:
            return Param(name, key, IntDistribution(math.ceil(low), math.floor(high), log=log), text=text)
        return Param(name, key, FloatDistribution(low, high, log=log), text=text)
    if isinstance(sweep, ChoiceSweep | RangeSweep) and not tags:
        values = list(override.sweep_iterator())
        if not values:
            raise SearchError(f"{text}: an empty search space")
        if isinstance(sweep, RangeSweep) and all(isinstance(v, int) for v in values):
            step = abs(values[1] - values[0]) if len(values) > 1 else 1
            return Param(name, key, IntDistribution(min(values), max(values), step=step), text=text)
        spelled = tuple(override.sweep_string_iterator())
        primitive = all(v is None or isinstance(v, bool | int | float | str) for v in values)
        return Param(name, key, CategoricalDistribution(values if primitive else spelled), spelled, text)
    raise SearchError(
        f"{text}: cannot be searched; expected choice(...), a,b,c, range(...), interval(low, high), "
        "tag(log, interval(...)) or tag(int, interval(...))"
    )


def _spell(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    return "null" if value is None else str(value)


def override_key(text: str) -> str:
    """The config key (or group) an override sets: `+a.b=1` -> a.b, `db@x=y` -> db."""
    return text.split("=", 1)[0].lstrip("+~").split("@", 1)[0]


def search_space(
    parser: OverridesParser, params: Mapping[str, Any], arguments: Sequence[str]
) -> tuple[list[Param], list[str]]:
    """The searched keys (the sweeper's params, then the command line's sweeps) and the fixed
    overrides that every trial gets; a key fixed on the command line is not searched."""
    from hydra.errors import HydraException

    texts = [f"{key}={_spell(value)}" for key, value in params.items()] + list(arguments)
    try:
        overrides = parser.parse_overrides(texts)
    except HydraException as e:
        raise SearchError(f"the search space: {' '.join(str(e).split())}") from None
    searched: dict[str, Param] = {}
    fixed: dict[str, str] = {}
    for override in overrides:
        name = override.key_or_group
        searched.pop(name, None)
        fixed.pop(name, None)
        if override.is_sweep_override():
            searched[name] = param_of(override)
        else:
            fixed[name] = (
                override.input_line or f"{override.get_key_element()}={override.get_value_element_as_str()}"
            )
    return list(searched.values()), list(fixed.values())


def grid_points(params: Sequence[Param]) -> list[dict[str, Any]]:
    """Every combination of the keys' values, in order (the first key varies slowest); SearchError
    for a continuous key."""
    values = []
    for p in params:
        d = p.distribution
        if hasattr(d, "choices"):
            values.append(list(d.choices))
        elif isinstance(d.low, int) and not d.log:
            values.append(list(range(d.low, d.high + 1, d.step)))
        else:
            raise SearchError(
                f"hydra.sweeper.sampler=grid: {p.text} is continuous; a grid needs choice(...) or range(...)"
            )
    return [dict(zip((p.name for p in params), point, strict=True)) for point in itertools.product(*values)]


def make_sampler(name: str, seed: int) -> optuna.samplers.BaseSampler:
    """The sampler `name` (one of SAMPLERS), seeded. A grid's trials are its points, enqueued in
    order (`grid_points`): its sampler has nothing left to draw."""
    import optuna

    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    return optuna.samplers.RandomSampler(seed=seed)
