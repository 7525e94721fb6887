"""Masks of real frames, and how they follow the encoder down and the decoder up.

A mask is a bool tensor (B, N), True at real frames. A stride-2 convolution (kernel 3,
padding 1) centres output step i on input frame 2i, so its mask is `mask[:, ::2]`; a
stride-2 transposed convolution doubles each step, so its mask is the step's repeated.
"""

from __future__ import annotations

import torch
from torch import Tensor


def check_mask(mask: Tensor | None, batch: int, length: int, name: str = "mask") -> Tensor | None:
    """Validate a (B, N) mask of real frames and return it as bool (None stays None)."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise ValueError(
            f"{name} must be a torch.Tensor of shape ({batch}, {length}), got {type(mask).__name__}"
        )
    if tuple(mask.shape) != (batch, length):
        raise ValueError(
            f"{name} has shape {tuple(mask.shape)}: expected (batch, frames) = ({batch}, {length})"
        )
    if mask.dtype != torch.bool:
        if mask.dtype.is_floating_point or mask.dtype.is_complex:
            raise ValueError(f"{name} has dtype {mask.dtype}: expected torch.bool (True = real frame)")
        mask = mask != 0
    return mask


def downsample_mask(mask: Tensor) -> Tensor:
    """(B, N) -> (B, ceil(N / 2)): the mask after one stride-2 convolution."""
    return mask[:, ::2]


def upsample_mask(mask: Tensor) -> Tensor:
    """(B, n) -> (B, 2n): the mask after one stride-2 transposed convolution."""
    return mask.repeat_interleave(2, dim=1)


def as_channel_mask(mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """(B, N) bool -> (B, 1, N) of `dtype`, for multiplying (B, C, N) activations."""
    return None if mask is None else mask.unsqueeze(1).to(dtype)
