"""The one collate function of the project: pads motions to a common length and masks the padding."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor


def round_up(n: int, multiple: int) -> int:
    """The smallest multiple of `multiple` that is >= n (n >= 0, multiple >= 1)."""
    return -(-n // multiple) * multiple


class MotionCollate:
    """Stack items {"motion": (L, D) float32, "length": int, "name": str} into the contract's batch.

    The batch's frame count N is its longest motion rounded up to a multiple of `pad_multiple`
    (the model's downsampling ratio), so every latent step covers whole frames. Returns
      motion (B, N, D) float32, padded frames exactly zero (the items are already normalised);
      mask   (B, N) bool, True = real frame;
      length (B,) long, mask.sum(1);
      name   list[str].
    A class rather than a closure so that worker processes can pickle it.
    """

    def __init__(self, pad_multiple: int = 4) -> None:
        if pad_multiple < 1:
            raise ValueError(f"pad_multiple={pad_multiple}: expected an integer >= 1")
        self.pad_multiple = int(pad_multiple)

    def __call__(self, items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        if not items:
            raise ValueError("cannot collate an empty batch")
        lengths = torch.tensor([int(item["length"]) for item in items], dtype=torch.long)
        dim = items[0]["motion"].shape[-1]
        frames = round_up(int(lengths.max()), self.pad_multiple)
        motion = torch.zeros(len(items), frames, dim, dtype=torch.float32)
        for row, item in zip(motion, items, strict=True):
            row[: int(item["length"])] = item["motion"]
        mask = torch.arange(frames)[None, :] < lengths[:, None]
        return {
            "motion": motion,
            "mask": mask,
            "length": lengths,
            "name": [str(item["name"]) for item in items],
        }


def collate_motions(items: Sequence[dict[str, Any]], pad_multiple: int = 4) -> dict[str, Tensor | list[str]]:
    """Functional form of `MotionCollate(pad_multiple)(items)`."""
    return MotionCollate(pad_multiple)(items)
