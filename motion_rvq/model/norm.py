"""BatchNorm over real frames only, synchronised across data-parallel ranks."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from motion_rvq import distributed
from motion_rvq.model.masking import as_channel_mask


class MaskedBatchNorm1d(nn.Module):
    """`nn.BatchNorm1d` whose batch statistics count only real frames.

    Holds the same parameters and buffers as `nn.BatchNorm1d` (same state_dict keys). It is
    deliberately not a `_BatchNorm` subclass, so `convert_sync_batchnorm` leaves it alone: it is
    its own SyncBatchNorm. In training under an initialised process group of several ranks
    (decided at each call, as the quantizer's collectives), the statistics are those of every
    rank's real frames together, so every rank normalises alike and keeps the same running
    stats, and the backward carries the gradient through the global statistics to every rank.
    Statistics are computed in float32 whatever the input dtype (autocast).

    x: (B, C, N), or (B, C, 1, N) (the networks' channels-last activations); mask: (B, N) bool
    or None (all frames real). Padded outputs are zero.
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
        m = as_channel_mask(mask, x.dtype)  # (B, 1, N)
        if m is not None and x.dim() == 4:
            m = m.unsqueeze(2)  # (B, 1, 1, N)
        train = self.training
        if train and distributed.world_size() > 1:
            return self._synchronised(x, m)
        if train and m is not None:
            y, mean, var, count = _MaskedBatchNorm.apply(x, m, self.weight, self.bias, self.eps)
            self._update_running_stats(mean, var, count)
            return y
        if train:  # every frame real: torch's batch norm, as in eval
            self.num_batches_tracked.add_(1)
        y = F.batch_norm(
            x, self.running_mean, self.running_var, self.weight, self.bias, train, self.momentum, self.eps
        )
        return y if m is None else y * m

    @torch.compiler.disable  # collectives: run eagerly, also inside a compiled encoder / decoder
    def _synchronised(self, x: Tensor, m: Tensor | None) -> Tensor:
        y, mean, var, count = _SyncMaskedBatchNorm.apply(x, m, self.weight, self.bias, self.eps)
        self._update_running_stats(mean, var, count)
        return y

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, var: Tensor, count: Tensor) -> None:
        self.num_batches_tracked.add_(1)
        unbiased = var * (count / (count - 1).clamp_min(1))
        self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), self.momentum)
        self.running_var.lerp_(unbiased.detach().to(self.running_var.dtype), self.momentum)


def at_least_float32(x: Tensor) -> Tensor:
    """x in float32, or in its own dtype when that is wider (statistics never in half precision)."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def per_channel(v: Tensor, x: Tensor) -> Tensor:
    """A (C,) vector shaped to broadcast over x's channel dimension (dim 1)."""
    return v.view(1, -1, *([1] * (x.dim() - 2)))


def _frame_dims(x: Tensor) -> tuple[int, ...]:
    """Every dimension of x but the channels' (dim 1)."""
    return (0, *range(2, x.dim()))


def masked_moments(x: Tensor, m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-channel mean and biased variance of x (B, C, ...) over positions where m (B, 1, ...) is 1.

    Returns (mean (C,), var (C,), count (scalar)). With no real position the mean is 0 and the
    variance 1, so normalisation stays finite.
    """
    count = m.sum()
    safe = count.clamp_min(1)
    mean = (x * m).sum(dim=_frame_dims(x)) / safe
    centred = (x - per_channel(mean, x)) * m
    var = centred.pow(2).sum(dim=_frame_dims(x)) / safe
    var = torch.where(count > 0, var, torch.ones_like(var))
    return mean, var, count


def combine_moments(counts: Tensor, means: Tensor, m2s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Pool per-rank moments (Chan et al.): counts (R,), means (R, C), centred sums of squares
    m2s (R, C) -> (mean (C,), biased var (C,), count (scalar)) of all the ranks' positions.

    Without any position the mean is 0 and the variance 1, as `masked_moments`.
    """
    count = counts.sum()
    safe = count.clamp_min(1)
    mean = (counts[:, None] * means).sum(0) / safe
    m2 = m2s.sum(0) + (counts[:, None] * (means - mean).pow(2)).sum(0)
    var = torch.where(count > 0, m2 / safe, torch.ones_like(m2))
    return mean, var, count


def channel_sum(x: Tensor) -> Tensor:
    """(B, C, N) -> (C,): the sum over batch and frames (twice as fast on CPU as sum(dim=(0, 2))
    on (B, C, N) memory). Channels-last (B, C, 1, N): one reduction over the frame rows."""
    if x.dim() == 3 and x.is_contiguous():
        return x.sum(dim=2).sum(dim=0)
    return x.sum(dim=_frame_dims(x))


def channel_dot(a: Tensor, b: Tensor) -> Tensor:
    """(B, C, N) x (B, C, N) -> (C,): sum over batch and frames of a * b; on (B, C, N) memory as
    one batched matmul (no product tensor in memory), channels-last as a product and a reduction."""
    if a.dim() == 3 and a.is_contiguous() and b.is_contiguous():
        batch, c, n = a.shape
        dots = torch.bmm(a.reshape(batch * c, 1, n), b.reshape(batch * c, n, 1))
        return dots.view(batch, c).sum(dim=0)
    return (a * b).sum(dim=_frame_dims(a))


class _MaskedBatchNorm(torch.autograd.Function):
    """Masked batch norm in one process, in as few passes over the activations as it takes.

    With m the (B, 1, N) mask, n = sum(m), c = (x - mean) * m and invstd = 1 / sqrt(var + eps):
    forward y = (c * invstd * weight + bias) * m. Backward, with g = dy * m and s = weight * invstd:
      dx = s * g - (s * sum(g) / n) * m - (s * invstd^2 * sum(g * c) / n) * c,
      dweight = invstd * sum(g * c), dbias = sum(g)
    (autograd through the moments gives the same, in twice the passes).
    """

    @staticmethod
    def forward(ctx, x: Tensor, m: Tensor, weight: Tensor, bias: Tensor, eps: float):
        xf = at_least_float32(x)
        mf = m.to(xf.dtype)
        count = mf.sum()
        n = count.clamp_min(1)
        xm = xf * mf
        mean = channel_sum(xm) / n
        centred = torch.addcmul(xm, mf, -per_channel(mean, xm))  # (x - mean) * m
        var = channel_dot(centred, centred) / n
        var = torch.where(count > 0, var, torch.ones_like(var))
        invstd = torch.rsqrt(var + eps)
        scale = weight.to(xf.dtype) * invstd
        y = (centred * per_channel(scale, centred)).add_(per_channel(bias.to(xf.dtype), centred)).mul_(mf)
        ctx.save_for_backward(centred, mf, scale, invstd, n)
        ctx.mark_non_differentiable(mean, var, count)
        return y.to(torch.promote_types(x.dtype, weight.dtype)), mean, var, count

    @staticmethod
    def backward(ctx, grad_y: Tensor, *_):
        centred, mf, scale, invstd, n = ctx.saved_tensors
        g = grad_y.to(centred.dtype) * mf
        sum_g = channel_sum(g)
        sum_gc = channel_dot(g, centred)
        grad_x = None
        if ctx.needs_input_grad[0]:
            grad_x = g.mul_(per_channel(scale, g))  # g is done with: its sums are taken
            grad_x.addcmul_(centred, per_channel(-scale * invstd.square() * sum_gc / n, g))
            grad_x.addcmul_(mf, per_channel(-scale * sum_g / n, g))
            grad_x = grad_x.to(grad_y.dtype)
        grad_weight = (sum_gc * invstd).to(scale.dtype) if ctx.needs_input_grad[2] else None
        grad_bias = sum_g if ctx.needs_input_grad[3] else None
        return grad_x, None, grad_weight, grad_bias, None


class _SyncMaskedBatchNorm(torch.autograd.Function):
    """Masked batch norm with statistics pooled over every rank (one all-gather forward, one
    all-reduce backward, as torch's SyncBatchNorm).

    Forward: y = ((x - mean) * invstd * weight + bias) * m, mean and var over all ranks' real
    positions. Backward, with g = dy * m and xhat = (x - mean) * invstd:
      dx = m * weight * invstd * (g - sum(g) / N - xhat * sum(g * xhat) / N), sums over all ranks;
      dweight = sum(g * xhat), dbias = sum(g), over this rank (data parallelism averages them).
    """

    @staticmethod
    def forward(ctx, x: Tensor, m: Tensor | None, weight: Tensor, bias: Tensor, eps: float):
        xf = at_least_float32(x)
        mf = torch.ones_like(xf[:, :1]) if m is None else m.to(xf.dtype)
        local_mean, local_var, local_count = masked_moments(xf, mf)
        local_m2 = local_var * local_count  # centred sum of squares (0 without positions)
        local = torch.cat([local_count.view(1), local_mean, local_m2])
        gathered = distributed.all_gather_stack(local)  # (R, 1 + 2C)
        c = x.shape[1]
        mean, var, count = combine_moments(gathered[:, 0], gathered[:, 1 : 1 + c], gathered[:, 1 + c :])
        invstd = torch.rsqrt(var + eps)
        xhat = (xf - per_channel(mean, xf)) * per_channel(invstd, xf)
        y = torch.addcmul(per_channel(bias.to(xf.dtype), xf), xhat, per_channel(weight.to(xf.dtype), xf))
        if m is not None:
            y = y * mf
        ctx.save_for_backward(x, mf if m is not None else None, weight, mean, invstd, count)
        ctx.mark_non_differentiable(mean, var, count)
        out_dtype = torch.promote_types(x.dtype, weight.dtype)
        return y.to(out_dtype), mean, var, count

    @staticmethod
    def backward(ctx, grad_y: Tensor, *_):
        x, mf, weight, mean, invstd, count = ctx.saved_tensors
        g = grad_y.to(mean.dtype) if mf is None else grad_y.to(mean.dtype) * mf
        xhat = (x.to(mean.dtype) - per_channel(mean, x)) * per_channel(invstd, x)
        sum_g = g.sum(dim=_frame_dims(g))
        sum_g_xhat = (g * xhat).sum(dim=_frame_dims(g))
        totals = torch.cat([sum_g, sum_g_xhat])
        distributed.all_reduce_sum_(totals)  # every rank, always: the collective must match
        n = count.clamp_min(1)
        c = x.shape[1]
        mean_g, mean_g_xhat = totals[:c] / n, totals[c:] / n
        scale = per_channel(weight.to(invstd.dtype) * invstd, g)
        grad_x = (g - per_channel(mean_g, g) - xhat * per_channel(mean_g_xhat, g)) * scale
        if mf is not None:
            grad_x = grad_x * mf
        grad_weight = sum_g_xhat.to(weight.dtype) if ctx.needs_input_grad[2] else None
        grad_bias = sum_g.to(weight.dtype) if ctx.needs_input_grad[3] else None
        return grad_x.to(x.dtype), None, grad_weight, grad_bias, None
