"""Reconstruction metrics by the published tokenizer protocol (shared/spec/humanml3d.md).

MPJPE: de-normalise, crop each motion to its length rounded down to a multiple of 4, recover
joints, subtract the root joint per frame, L2 per joint, mean over joints, frame-weighted mean
over the set. Sums are returned so that batches (and ranks) add up exactly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from motion_rvq.features import recover_joints


def bits_per_second(num_quantizers: int, num_embeddings: int, fps: float, downsampling_ratio: int) -> float:
    """The tokens' rate: each of the layers spends log2(codebook size) bits per latent step, and a
    latent step covers `downsampling_ratio` frames at `fps`."""
    return num_quantizers * math.log2(num_embeddings) * fps / downsampling_ratio


def protocol_lengths(lengths: Tensor, multiple: int = 4) -> Tensor:
    """Lengths rounded down to a multiple of `multiple` (the protocol's crop)."""
    return torch.div(lengths, multiple, rounding_mode="floor") * multiple


def frames_mask(lengths: Tensor, num_frames: int) -> Tensor:
    """(B,) lengths -> (B, N) bool, True at frames t < length."""
    return torch.arange(num_frames, device=lengths.device)[None, :] < lengths[:, None]


def denormalize(features: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """(..., D) normalised features -> raw features."""
    return features * std + mean


def mpjpe_sums(
    pred: Tensor, target: Tensor, lengths: Tensor, mean: Tensor, std: Tensor
) -> tuple[Tensor, Tensor]:
    """Sum over real frames of the per-frame root-relative MPJPE (metres), and the frame count.

    pred, target: (B, N, D) normalised features; lengths (B,) already cropped as the protocol
    wants (see `protocol_lengths`). Frames at or past a motion's length count for nothing.
    """
    joints_pred = recover_joints(denormalize(pred.float(), mean, std))
    joints_true = recover_joints(denormalize(target.float(), mean, std))
    rel_pred = joints_pred - joints_pred[..., :1, :]
    rel_true = joints_true - joints_true[..., :1, :]
    per_frame = (rel_pred - rel_true).norm(dim=-1).mean(dim=-1)  # (B, N)
    real = frames_mask(lengths, pred.shape[1])
    return (per_frame * real).sum(), real.sum()
