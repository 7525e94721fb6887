"""Reconstruction metrics by the published tokenizer protocol (MoMask's and T2M-GPT's evaluation).

MPJPE: de-normalise, crop each motion to its length rounded down to a multiple of 4 (`UNIT`),
recover joints, subtract the root joint per frame, L2 per joint, mean over joints, frame-weighted
mean over the set. `MPJPE` keeps the sums, so that batches and ranks add up exactly; validation
and motion-rvq-eval both measure with it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from motion_rvq.features import recover_joints

UNIT = 4  # the protocol's length multiple (the model's 4x temporal downsampling)


def bits_per_second(num_quantizers: int, num_embeddings: int, fps: float, downsampling_ratio: int) -> float:
    """The tokens' rate: each of the layers spends log2(codebook size) bits per latent step, and a
    latent step covers `downsampling_ratio` frames at `fps`."""
    return num_quantizers * math.log2(num_embeddings) * fps / downsampling_ratio


def protocol_lengths(lengths: Tensor) -> Tensor:
    """Lengths rounded down to a multiple of `UNIT` (the protocol's crop)."""
    return torch.div(lengths, UNIT, rounding_mode="floor") * UNIT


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


class MPJPE(Metric):
    """MPJPE in millimetres over every frame it was given (see `mpjpe_sums`), in float64 sums
    that Lightning's or torch.distributed's ranks add up (`dist_reduce_fx="sum"`)."""

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        self.add_state("error", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("frames", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, lengths: Tensor, mean: Tensor, std: Tensor) -> None:
        error, frames = mpjpe_sums(pred, target, lengths, mean, std)
        self.error += error.detach().double()
        self.frames += frames.double()

    def compute(self) -> Tensor:
        return 1000 * self.error / self.frames.clamp_min(1)


def update_by_depth(
    metrics: list[MPJPE], model: torch.nn.Module, motion: Tensor, mask: Tensor | None, lengths: Tensor,
    mean: Tensor, std: Tensor,
) -> list[Tensor]:  # fmt: skip
    """The rate-distortion curve: `motion` (B, N, D) decoded from the tokens of its first k
    layers into `metrics[k - 1]`, for every k. Returns the tokens (one (B, n) per layer)."""
    tokens = model.encode_to_tokens(motion.transpose(1, 2), mask)
    for k, metric in enumerate(metrics, start=1):
        recon = model.decode_from_tokens(tokens[:k])[..., : motion.shape[1]]
        metric.update(recon.transpose(1, 2), motion, lengths, mean, std)
    return tokens
