"""BatchNorm over real frames only."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MaskedBatchNorm1d(nn.Module):
    """`nn.BatchNorm1d` whose batch statistics count only real frames.

    Holds the same parameters and buffers as `nn.BatchNorm1d` (same state_dict keys). It is
    deliberately not a `_BatchNorm` subclass, so `convert_sync_batchnorm` leaves it alone.

    x: (B, C, N); mask: (B, N) bool or None (all frames real). Padded outputs are zero.
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.momentum = momentum
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}, momentum={self.momentum}"

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is None:
            if self.training:
                self.num_batches_tracked.add_(1)
            return F.batch_norm(
                x,
                self.running_mean,
                self.running_var,
                self.weight,
                self.bias,
                self.training,
                self.momentum,
                self.eps,
            )
        m = mask.unsqueeze(1).to(x.dtype)  # (B, 1, N)
        if not self.training:
            y = F.batch_norm(
                x, self.running_mean, self.running_var, self.weight, self.bias, False, self.momentum, self.eps
            )
            return y * m
        mean, var, count = masked_moments(x, m)
        self._update_running_stats(mean, var, count)
        scale = self.weight * torch.rsqrt(var + self.eps)
        shift = self.bias - mean * scale
        return torch.addcmul(shift[None, :, None], x, scale[None, :, None]) * m

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, var: Tensor, count: Tensor) -> None:
        self.num_batches_tracked.add_(1)
        unbiased = var * (count / (count - 1).clamp_min(1))
        self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), self.momentum)
        self.running_var.lerp_(unbiased.detach().to(self.running_var.dtype), self.momentum)


def masked_moments(x: Tensor, m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-channel mean and biased variance of x (B, C, N) over positions where m (B, 1, N) is 1.

    Returns (mean (C,), var (C,), count (scalar)). With no real position the mean is 0 and the
    variance 1, so normalisation stays finite.
    """
    count = m.sum()
    safe = count.clamp_min(1)
    mean = (x * m).sum(dim=(0, 2)) / safe
    centred = (x - mean[None, :, None]) * m
    var = centred.pow(2).sum(dim=(0, 2)) / safe
    var = torch.where(count > 0, var, torch.ones_like(var))
    return mean, var, count
