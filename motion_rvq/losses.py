"""The Motion-S RVQ-VAE's training objective, as true masked means (sum over real elements / count)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from motion_rvq.checks import check_float
from motion_rvq.features.layout import ROOT
from motion_rvq.model.masking import as_channel_mask, check_mask


def masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    """SmoothL1 (beta 1) of (B, C, N) tensors, averaged over the real elements only.

    mask (B, N) bool: the mean is sum(error at real frames) / (real frames x C).
    """
    if mask is None:
        return F.smooth_l1_loss(pred, target)
    m = as_channel_mask(mask, pred.dtype)
    error = F.smooth_l1_loss(pred, target, reduction="none")
    count = m.sum() * pred.shape[1]
    return (error * m).sum() / count.clamp_min(1)


def temporal_difference(x: Tensor) -> Tensor:
    """(B, C, N) -> (B, C, N - 1): x[t + 1] - x[t]."""
    return x[..., 1:] - x[..., :-1]


def weighted_loss(
    rec: Tensor, glob: Tensor, vel: Tensor, commit: Tensor, global_weight: float, vel_weight: float,
    commit_weight: float,
) -> Tensor:  # fmt: skip
    """The objective from its terms: rec + global_weight * global + vel_weight * vel + commit_weight * commit."""
    return rec + global_weight * glob + vel_weight * vel + commit_weight * commit


def compute_rvq_loss(
    recon: Tensor,
    motion: Tensor,
    commit: Tensor,
    mask: Tensor | None = None,
    global_weight: float = 1.5,
    vel_weight: float = 2.0,
    commit_weight: float = 0.02,
    root: slice = ROOT,
) -> tuple[Tensor, dict[str, Tensor]]:
    """loss = rec + global_weight * global + vel_weight * vel + commit_weight * commit.

    recon, motion: (B, D, N); commit: the quantizer's commitment loss (scalar); mask (B, N) bool.
    - rec: SmoothL1 over every feature;
    - global: SmoothL1 over the root features (`root`, dims 0..3: yaw velocity, xz velocity, height);
    - vel: SmoothL1 of frame-to-frame differences, counted where both frames are real.
    Returns (loss, parts) where parts holds detached `loss`, `rec`, `global`, `vel`, `commit`.
    """
    if recon.shape != motion.shape or recon.dim() != 3:
        raise ValueError(
            f"recon {tuple(recon.shape)} and motion {tuple(motion.shape)} must both be (B, D, N)"
        )
    mask = check_mask(mask, motion.shape[0], motion.shape[2])
    for name, weight in (
        ("global_weight", global_weight),
        ("vel_weight", vel_weight),
        ("commit_weight", commit_weight),
    ):
        check_float(name, weight, 0.0, math.inf)
    if isinstance(commit, bool) or not (
        isinstance(commit, (int, float)) or (isinstance(commit, Tensor) and commit.numel() == 1)
    ):
        what = (
            f"a tensor of shape {tuple(commit.shape)}"
            if isinstance(commit, Tensor)
            else type(commit).__name__
        )
        raise ValueError(f"commit must be the quantizer's commitment loss, a scalar; got {what}")
    rec = masked_smooth_l1(recon, motion, mask)
    glob = masked_smooth_l1(recon[:, root], motion[:, root], mask)
    pair_mask = None if mask is None else mask[:, 1:] & mask[:, :-1]
    if motion.shape[2] > 1:
        vel = masked_smooth_l1(temporal_difference(recon), temporal_difference(motion), pair_mask)
    else:
        vel = recon.new_zeros(())
    commit = torch.as_tensor(commit, dtype=rec.dtype, device=rec.device)
    total = weighted_loss(rec, glob, vel, commit, global_weight, vel_weight, commit_weight)
    parts = {"loss": total, "rec": rec, "global": glob, "vel": vel, "commit": commit}
    return total, {k: v.detach() for k, v in parts.items()}
