"""One code path for numpy arrays and torch tensors.

The helpers here pick the array module (`numpy` or `torch`) that matches an input, so the
quaternion and recovery code is written once. torch is never imported by this module: an
object can only be a tensor if torch has already been imported by whoever made it.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np

if TYPE_CHECKING:
    import torch

    Array: TypeAlias = np.ndarray | torch.Tensor
else:
    Array: TypeAlias = Any


def is_torch(x: object) -> bool:
    """True when `x` is a torch tensor."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def namespace(x: object) -> ModuleType:
    """The array module of `x`: `torch` for tensors, `numpy` for everything else.

    Both modules accept numpy-style `axis=` / `keepdims=` keywords in the functions used here
    (`stack`, `concatenate`, `cumsum`, `sum`, `where`, `sqrt`, `sin`, `cos`, `arcsin`, `clip`).
    """
    return sys.modules["torch"] if is_torch(x) else np


def to_numpy(x: Array) -> np.ndarray:
    """A numpy view or copy of `x` (tensors are detached and moved to the CPU)."""
    if is_torch(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def like(values: np.ndarray, reference: Array) -> Array:
    """`values` as the same kind of array as `reference` (a tensor on its device, or numpy)."""
    if is_torch(reference):
        torch = sys.modules["torch"]
        return torch.from_numpy(np.ascontiguousarray(values)).to(reference.device)
    return values
