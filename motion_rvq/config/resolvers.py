"""OmegaConf resolvers that the configs in conf/ use; registered when `motion_rvq` is imported."""

from __future__ import annotations

from typing import Any

from omegaconf import OmegaConf


def unless_null(value: Any, default: Any) -> Any:
    """`${mrvq.unless_null:${key},default}`: the key's value, or `default` where it is null.

    (`oc.select` gives the default only for a missing key, and `resume: null` exists.)
    """
    return default if value is None else value


def register() -> None:
    if not OmegaConf.has_resolver("mrvq.unless_null"):
        OmegaConf.register_new_resolver("mrvq.unless_null", unless_null)


register()
