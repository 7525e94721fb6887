"""A non-finite training loss never reaches the weights, and stops the run, with no host read per step.

Where the optimizer is torch's fused Adam or AdamW, each step's "is the loss finite" flag is
handed to it as `found_inf`, a device tensor, as torch's GradScaler hands it the result of its
own check: the fused kernel then leaves the parameters and the optimizer state exactly as they
were, decided on the device. The flags are read back later, in one piece, at the moments the run
reads values anyway: with the step's scalars (every `trainer.log_every_n_steps` steps), before
any checkpoint is written, before validation and when training ends. The first flagged step
raises `NonFiniteLossError`, naming the step and its terms, so no checkpoint after it is ever
written. Under data parallelism the flag is the OR over the ranks (one all-reduce of one number
per step): every rank skips the same steps and stops at the same one.

Other optimizers, and 16-bit mixed precision (whose GradScaler sets `found_inf` itself), keep
the check as a host read before each update.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from motion_rvq import distributed


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or Inf."""


def skips_on_device(optimizer: Any) -> bool:
    """Whether `optimizer.step()` skips its update on the device when given `found_inf`: torch's
    fused Adam and AdamW."""
    return isinstance(optimizer, (torch.optim.Adam, torch.optim.AdamW)) and bool(
        optimizer.defaults.get("fused")
    )


def nonfinite_error(step: int, parts: dict[str, Tensor]) -> NonFiniteLossError:
    """The error for step `step`, naming its non-finite terms (a host read: only when failing)."""
    values = {k: float(v) for k, v in parts.items()}
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    where = ", ".join(f"{k}={v}" for k, v in bad.items()) if bad else "on another rank"
    return NonFiniteLossError(
        f"training loss is not finite at step {step}: {where} (steps counted from 0, as TensorBoard shows"
        " them; no checkpoint is written after it; lower optim.lr or enable gradient clipping)"
    )


def nonfinite_state(state: dict[str, Any]) -> list[str]:
    """The floating-point tensors of a state_dict that hold NaN or Inf (one host read for all)."""
    names = [k for k, v in state.items() if isinstance(v, Tensor) and v.is_floating_point() and v.numel()]
    if not names:
        return []
    finite = torch.stack([torch.isfinite(state[k]).all() for k in names]).tolist()
    return [k for k, ok in zip(names, finite, strict=True) if not ok]


class LossGuard:
    """The non-finite-loss check of every optimizer step: `before_update` in the module's
    `on_before_optimizer_step`, `check` wherever values are read back anyway."""

    def __init__(self) -> None:
        # step -> (the step's flag, 1.0 where its loss is not finite on some rank; its loss terms)
        self._pending: dict[int, tuple[Tensor, dict[str, Tensor]]] = {}

    def before_update(self, optimizer: Any, step: int, parts: dict[str, Tensor], *, on_device: bool) -> None:
        """Flag step `step` from its loss terms `parts` (detached device tensors). With
        `on_device` and an optimizer that `skips_on_device`, the update skips itself where
        flagged and the flag waits for `check`; otherwise a flagged step raises now."""
        flag = torch.isfinite(parts["loss"]).logical_not().float()
        if distributed.world_size() > 1:
            distributed.all_reduce_sum_(flag)
            flag = flag.clamp_(max=1.0)  # found_inf must be exactly 1.0 to skip
        if on_device and skips_on_device(optimizer):
            optimizer.found_inf = flag
            self._pending[step] = (flag, parts)
        elif bool(flag):
            raise nonfinite_error(step, parts)

    def check(self, before: int | None = None) -> None:
        """Read the flags of the steps before `before` (every one when None) back, in one read;
        raise for the first flagged step."""
        steps = sorted(s for s in self._pending if before is None or s < before)
        if not steps:
            return
        flags = torch.stack([self._pending[s][0] for s in steps]).tolist()  # the one host read
        for step, flag in zip(steps, flags, strict=True):
            if flag:
                raise nonfinite_error(step, self._pending[step][1])
        for step in steps:
            del self._pending[step]
