"""Residual vector quantization with EMA codebooks.

`VectorQuantizer` is one codebook: nearest code, EMA update, initialisation from data and the
restart of dead codes. `ResidualVectorQuantizer` runs a stack of them on successive residuals
with quantization dropout, and passes the gradient through one straight-through estimator on
the summed code: the encoder's gradient from the reconstruction is the decoder's input gradient.

Everything here computes in float32, also under autocast. Vectors are handled as a compact
(M, d) matrix of the real latent steps only, so padding never enters a distance, a statistic
or the commitment loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from motion_rvq import distributed
from motion_rvq.checks import check_float, check_int
from motion_rvq.model.masking import check_mask


# --------------------------------------------------------------------------- small helpers
def ema_inplace(average: Tensor, new: Tensor, decay: float) -> None:
    """average <- decay * average + (1 - decay) * new."""
    average.mul_(decay).add_(new, alpha=1.0 - decay)


def laplace_smoothing(counts: Tensor, eps: float) -> Tensor:
    """Counts nudged away from zero, keeping their total: (c + eps) / (n + K eps) * n."""
    total = counts.sum()
    return (counts + eps) / (total + counts.numel() * eps) * total


def sample_vectors(x: Tensor, num: int) -> Tensor:
    """`num` rows of x (M, d): without replacement when M >= num, else with replacement."""
    if x.shape[0] >= num:
        return x[torch.randperm(x.shape[0], device=x.device)[:num]]
    return x[torch.randint(x.shape[0], (num,), device=x.device)]


def row_argmax(scores: Tensor, block: int = 32) -> Tensor:
    """Index (M,) of the largest entry of each row of scores (M, K), the first one on ties.

    Same result as `scores.max(1).indices`, faster on CPU: the vectorised `amax` finds each
    row's best block of `block` columns, and only that block is searched for the index.
    """
    m, k = scores.shape
    if k % block or k < 2 * block:
        return scores.max(dim=1).indices
    blocks = scores.view(m, k // block, block)
    best_block = blocks.amax(dim=2).max(dim=1).indices  # (M,)
    within = blocks[torch.arange(m, device=scores.device), best_block].max(dim=1).indices
    return best_block * block + within


def code_perplexity(counts: Tensor) -> Tensor:
    """exp(entropy) of the code distribution given by `counts` (K,): 1 (one code) .. K (uniform)."""
    p = counts.double() / counts.sum().clamp_min(1)
    return torch.exp(-(p * torch.log(p.clamp_min(1e-30))).sum()).float()


def code_usage(counts: Tensor) -> Tensor:
    """Fraction of the codebook that `counts` (K,) selected at least once."""
    return (counts > 0).float().mean()


def flatten_steps(z: Tensor, mask: Tensor | None, out: Tensor | None = None) -> Tensor:
    """(B, d, n) -> a contiguous (M, d) matrix of the real steps (M = B n without a mask).

    Without a mask the rows are written into `out` when given (a reusable workspace).
    """
    b, d, n = z.shape
    if mask is not None:
        return z.transpose(1, 2)[mask]
    if out is None:
        out = torch.empty((b * n, d), dtype=z.dtype, device=z.device)
    out.view(b, n, d).copy_(z.transpose(1, 2))
    return out


def unflatten_steps(x: Tensor, mask: Tensor | None, b: int, n: int) -> Tensor:
    """(M, d) -> (B, d, n) in (B, n, d) memory order, zero at padded steps (a view without a mask)."""
    if mask is None:
        return x.view(b, n, x.shape[1]).transpose(1, 2)
    full = x.new_zeros((b, n, x.shape[1]))
    full[mask] = x
    return full.transpose(1, 2)


def unflatten_indices(idx: Tensor, mask: Tensor | None, b: int, n: int) -> Tensor:
    """(M,) -> (B, n) long, -1 at padded steps."""
    if mask is None:
        return idx.view(b, n)
    full = idx.new_full((b, n), -1)
    full[mask] = idx
    return full


class Workspace:
    """Reusable scratch tensors for the quantizer's hot loop.

    Fresh multi-megabyte tensors cost page faults on every call (more than the arithmetic on
    them here); the loop's internal temporaries live in these buffers instead. Nothing that
    leaves the quantizer (outputs, tensors kept for backward) is ever taken from here.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        numel = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.numel() < numel or buf.dtype != like.dtype or buf.device != like.device:
            buf = torch.empty(numel, dtype=like.dtype, device=like.device)
            self._buffers[name] = buf
        return buf[:numel].view(shape)


def check_latent(z: Tensor, mask: Tensor | None, dim: int) -> Tensor | None:
    """Validate latents z (B, dim, n) and their mask (B, n); return the mask as bool (or None)."""
    if z.dim() != 3 or z.shape[1] != dim:
        raise ValueError(f"z has shape {tuple(z.shape)}: expected (batch, latent_dim={dim}, steps)")
    return check_mask(mask, z.shape[0], z.shape[2])


# --------------------------------------------------------------------------- one codebook
class VectorQuantizer(nn.Module):
    """One EMA codebook of `num_embeddings` codes of size `dim`.

    Buffers (all in the state_dict): `codebook` (K, d), `cluster_size` (K,) EMA counts,
    `embed_sum` (K, d) EMA sums of the assigned vectors, `initialized` (bool).

    Training forward: initialise from the first batch, assign, EMA update with Laplace
    smoothing, then restart the codes whose EMA count fell below `dead_code_threshold` from
    current inputs (0 disables restarts). Eval forward never changes a buffer.
    """

    def __init__(
        self,
        dim: int = 256,
        num_embeddings: int = 512,
        commitment_cost: float = 1.0,
        decay: float = 0.99,
        dead_code_threshold: float = 1.0,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.dim = check_int("latent_dim", dim, 1)
        self.num_embeddings = check_int("num_embeddings", num_embeddings, 2)
        self.commitment_cost = check_float("commitment_cost", commitment_cost, 0.0, math.inf, high_open=True)
        self.decay = check_float("decay", decay, 0.0, 1.0, high_open=True)
        self.dead_code_threshold = check_float(
            "dead_code_threshold", dead_code_threshold, 0.0, math.inf, high_open=True
        )
        self.eps = check_float("eps", eps, 0.0, 1.0)
        self.register_buffer("codebook", torch.randn(num_embeddings, dim))
        self.register_buffer("cluster_size", torch.ones(num_embeddings))
        self.register_buffer("embed_sum", self.codebook.clone())
        self.register_buffer("initialized", torch.tensor(False))
        self.workspace = Workspace()

    def extra_repr(self) -> str:
        return (
            f"num_embeddings={self.num_embeddings}, dim={self.dim}, decay={self.decay}, "
            f"dead_code_threshold={self.dead_code_threshold}"
        )

    @torch.no_grad()
    def nearest(self, x: Tensor, scores: Tensor | None = None) -> Tensor:
        """Index (M,) of the nearest code to each row of x (M, d) by squared L2.

        argmin |x - e|^2 = argmax (x.e - |e|^2 / 2): one matmul; |x|^2 does not change the
        winner. `scores` is an optional (M, K) workspace.
        """
        half_sq_norm = self.codebook.pow(2).sum(1).mul_(-0.5)
        scores = torch.addmm(half_sq_norm, x, self.codebook.t(), out=scores)
        return row_argmax(scores)

    def lookup(self, idx: Tensor) -> Tensor:
        """Codes (M, d) of indices (M,)."""
        return self.codebook.index_select(0, idx)

    @torch.no_grad()
    def initialize_from(self, x: Tensor) -> None:
        """Set the codebook to K vectors sampled from x (M, d), with unit EMA counts.

        Under data parallelism the sample is drawn from every rank's vectors and rank 0's draw
        is broadcast, so every rank starts from the codebook one process would have drawn.
        """
        x = distributed.all_gather_rows(x)
        if x.shape[0] == 0:
            return
        codes = distributed.broadcast_(sample_vectors(x, self.num_embeddings))
        self.codebook.copy_(codes)
        self.embed_sum.copy_(codes)
        self.cluster_size.fill_(1.0)
        self.initialized.fill_(True)

    @torch.no_grad()
    def update(self, x: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """EMA update from vectors x (M, d) assigned to idx (M,), then restart dead codes.

        Returns (counts (K,) of this batch, number of codes restarted).
        """
        counts = torch.bincount(idx, minlength=self.num_embeddings)
        sums = torch.zeros_like(self.embed_sum).index_add_(0, idx, x)
        distributed.all_reduce_sum_(counts, sums)  # the global batch's, the same on every rank
        ema_inplace(self.cluster_size, counts.to(self.cluster_size.dtype), self.decay)
        ema_inplace(self.embed_sum, sums, self.decay)
        self.codebook.copy_(self.embed_sum / laplace_smoothing(self.cluster_size, self.eps).unsqueeze(1))
        return counts, self._restart_dead_codes(x)

    def _restart_dead_codes(self, x: Tensor) -> Tensor:
        if self.dead_code_threshold <= 0:
            return torch.zeros((), dtype=torch.long, device=x.device)
        dead = self.cluster_size < self.dead_code_threshold
        if distributed.world_size() > 1:
            fresh = self._fresh_codes_from_all_ranks(x, dead)
        elif x.shape[0] == 0:
            return torch.zeros((), dtype=torch.long, device=x.device)
        else:
            fresh = x[torch.randint(x.shape[0], (self.num_embeddings,), device=x.device)]
        keep = ~dead.unsqueeze(1)
        self.codebook.copy_(torch.where(keep, self.codebook, fresh))
        self.embed_sum.copy_(torch.where(keep, self.embed_sum, fresh * self.dead_code_threshold))
        self.cluster_size.masked_fill_(dead, self.dead_code_threshold)
        return dead.sum()

    def _fresh_codes_from_all_ranks(self, x: Tensor, dead: Tensor) -> Tensor:
        """K candidate codes drawn from every rank's vectors, the same on every rank (rank 0's
        draw), as one process would draw them from the whole batch. The vectors are gathered
        only when a code is dead, a decision every rank takes alike (the counts are global)."""
        if bool(dead.any()):
            everything = distributed.all_gather_rows(x)
            pick = torch.randint(max(everything.shape[0], 1), (self.num_embeddings,), device=x.device)
            fresh = everything[pick] if everything.shape[0] else self.codebook.clone()
        else:  # draw all the same, so each rank's random stream moves as one process's would
            torch.randint(max(x.shape[0], 1), (self.num_embeddings,), device=x.device)
            fresh = self.codebook.clone()
        return distributed.broadcast_(fresh)

    def num_dead_codes(self) -> Tensor:
        """Codes whose EMA count is below the restart threshold now."""
        return (self.cluster_size < max(self.dead_code_threshold, 1e-12)).sum()

    def forward(self, z: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """z (B, d, n) -> (quantized (B, d, n), indices (B, n) with -1 at padding, commitment loss)."""
        mask = check_latent(z, mask, self.dim)
        q, tokens, commit = residual_quantize(z, mask, [self], update=self.training, workspace=self.workspace)
        return q, tokens[0], commit


# --------------------------------------------------------------------------- the residual stack
@dataclass
class QuantizerStats:
    """What one call saw, per active layer: code counts (K,) and codes restarted."""

    counts: list[Tensor]
    restarted: list[Tensor]

    def perplexity(self) -> list[Tensor]:
        return [code_perplexity(c) for c in self.counts]

    def usage(self) -> list[Tensor]:
        return [code_usage(c) for c in self.counts]


class QuantizerOutput(NamedTuple):
    """One call of the residual quantizer: what `forward` returns, and the layers' statistics."""

    quantized: Tensor  # (B, d, n), the sum of the active layers' codes, 0 at padded steps
    tokens: list[Tensor]  # one (B, n) index tensor per active layer, -1 at padded steps
    commit: Tensor  # the commitment loss (scalar)
    stats: QuantizerStats


class _ResidualSTE(torch.autograd.Function):
    """Forward: the residual loop, without autograd. Backward: the straight-through estimator
    (dL/dz = dL/dq) plus the closed-form gradient of the commitment loss.

    commit = c * sum_l mean(r_{l+1}^2) with r_{l+1} = z - sum_{k<=l} sg(q_k), so
    d commit / dz = 2 c / (M d) * sum_l r_{l+1}.
    """

    @staticmethod
    def forward(ctx, z, mask, layers, update, stats, workspace):
        ctx.set_materialize_grads(False)
        b, d, n = z.shape
        r = flatten_steps(z, mask, None if mask is not None else workspace.get("residual", (b * n, d), z))
        m = r.shape[0]  # r becomes each layer's residual in turn
        need_grad = ctx.needs_input_grad[0]
        residual_sum = workspace.get("residual_sum", (m, d), r) if need_grad else None
        codes = workspace.get("codes", (m, d), r)
        commit = z.new_zeros(())
        tokens = []
        for i, layer in enumerate(layers):
            collective = distributed.world_size() > 1  # every rank must join, also with no vectors
            if update and not bool(layer.initialized) and (m > 0 or collective):
                layer.initialize_from(r)
            idx = layer.nearest(r, workspace.get("scores", (m, layer.num_embeddings), r))
            torch.index_select(layer.codebook, 0, idx, out=codes)
            if update and (m > 0 or collective):
                counts, restarted = layer.update(r, idx)
            else:
                counts = torch.bincount(idx, minlength=layer.num_embeddings)
                restarted = torch.zeros((), dtype=torch.long, device=z.device)
            stats.counts.append(counts)
            stats.restarted.append(restarted)
            r.sub_(codes)
            if m > 0 and layer.commitment_cost > 0:
                flat = r.view(-1)
                commit = commit + torch.dot(flat, flat) * (layer.commitment_cost / (m * d))
            if residual_sum is not None:
                if i == 0:
                    torch.mul(r, layer.commitment_cost, out=residual_sum)
                else:
                    residual_sum.add_(r, alpha=layer.commitment_cost)
            tokens.append(unflatten_indices(idx, mask, b, n))
        if residual_sum is not None:
            # kept for backward in z's layout, so the backward is one fused pass
            scale = 2.0 / max(m * d, 1)
            ctx.residual_sum = torch.mul(
                unflatten_steps(residual_sum, mask, b, n),
                scale,
                out=torch.empty_like(z, memory_format=torch.contiguous_format),
            )
        ctx.mark_non_differentiable(*tokens)
        real_z = z if mask is None else z.masked_fill(~mask.unsqueeze(1), 0.0)
        quantized = torch.sub(real_z, unflatten_steps(r, mask, b, n))  # the sum of the codes, (B, d, n)
        return (quantized, commit, *tokens)

    @staticmethod
    def backward(ctx, grad_q, grad_commit, *_):
        grad_z = grad_q
        if grad_commit is not None:
            grad_z = (
                ctx.residual_sum * grad_commit
                if grad_z is None
                else torch.addcmul(grad_q, ctx.residual_sum, grad_commit)
            )
        return grad_z, None, None, None, None, None


def residual_quantize(
    z: Tensor,
    mask: Tensor | None,
    layers: list[VectorQuantizer],
    *,
    update: bool,
    stats: QuantizerStats | None = None,
    workspace: Workspace | None = None,
) -> tuple[Tensor, list[Tensor], Tensor]:
    """Quantize z (B, d, n) with `layers` in turn, in float32 whatever the autocast state.

    Returns (sum of the codes (B, d, n), one (B, n) index tensor per layer, commitment loss).
    """
    stats = stats if stats is not None else QuantizerStats([], [])
    with torch.autocast(device_type=z.device.type, enabled=False):
        q, commit, *tokens = _ResidualSTE.apply(
            z.float(), mask, layers, update, stats, workspace or Workspace()
        )
    return q, tokens, commit


class ResidualVectorQuantizer(nn.Module):
    """`num_quantizers` EMA codebooks on successive residuals, with quantization dropout.

    In training, with probability `quantization_dropout` only the first k ~ U{1..V+1} layers
    are active for the batch. Eval always uses every layer and changes no buffer.
    `quantize` returns a call's result with its per-layer code counts and restarts.
    """

    def __init__(
        self,
        dim: int = 256,
        num_quantizers: int = 6,
        num_embeddings: int = 512,
        commitment_cost: float = 1.0,
        decay: float = 0.99,
        quantization_dropout: float = 0.2,
        dead_code_threshold: float = 1.0,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.num_quantizers = check_int("num_quantizers", num_quantizers, 1)
        self.quantization_dropout = check_float("quantization_dropout", quantization_dropout, 0.0, 1.0)
        self.layers = nn.ModuleList(
            VectorQuantizer(
                dim,
                num_embeddings=num_embeddings,
                commitment_cost=commitment_cost,
                decay=decay,
                dead_code_threshold=dead_code_threshold,
                eps=eps,
            )
            for _ in range(num_quantizers)
        )
        self.workspace = Workspace()

    @property
    def num_embeddings(self) -> int:
        return self.layers[0].num_embeddings

    def draw_num_active(self) -> int:
        """How many layers this training batch uses (quantization dropout)."""
        active, p = self.num_quantizers, self.quantization_dropout
        if self.training and p > 0 and float(torch.rand(())) < p:
            active = int(torch.randint(1, self.num_quantizers + 1, ()))
        if self.training and distributed.world_size() > 1:  # every rank takes rank 0's draw
            device = self.layers[0].codebook.device
            active = int(distributed.broadcast_(torch.tensor([active], device=device)))
        return active

    def quantize(self, z: Tensor, mask: Tensor | None = None) -> QuantizerOutput:
        """The call `self(z, mask)` (forward hooks see it) with its per-layer statistics."""
        stats = QuantizerStats([], [])
        return QuantizerOutput(*self(z, mask, stats=stats), stats)

    def forward(
        self, z: Tensor, mask: Tensor | None = None, *, stats: QuantizerStats | None = None
    ) -> tuple[Tensor, list[Tensor], Tensor]:
        """z (B, d, n), mask (B, n) bool -> (q (B, d, n), tokens: one (B, n) per active layer, commit).

        q is the sum of the active layers' codes in value and z in gradient; padded steps are 0
        in q and -1 in the tokens. `stats`, when given, receives each active layer's statistics.
        """
        mask = check_latent(z, mask, self.layers[0].dim)
        active = list(self.layers[: self.draw_num_active()])
        return residual_quantize(z, mask, active, update=self.training, stats=stats, workspace=self.workspace)

    @torch.no_grad()
    def encode(self, z: Tensor, mask: Tensor | None = None, num_layers: int | None = None) -> list[Tensor]:
        """Indices (B, n) of the first `num_layers` layers (default all); no buffer changes."""
        mask = check_latent(z, mask, self.layers[0].dim)
        layers = list(self.layers[: num_layers or self.num_quantizers])
        return residual_quantize(z, mask, layers, update=False, workspace=self.workspace)[1]

    @torch.no_grad()
    def decode(self, tokens: list[Tensor] | Tensor) -> Tensor:
        """Sum of codes (B, d, n) of a prefix of the layers' indices; -1 (padding) decodes to 0."""
        tokens = list(tokens)
        if not 1 <= len(tokens) <= self.num_quantizers:
            raise ValueError(f"tokens has {len(tokens)} layers: expected 1..{self.num_quantizers}")
        first = tokens[0]
        if first.dim() != 2:
            raise ValueError(f"tokens[0] has shape {tuple(first.shape)}: expected (batch, steps)")
        real = first >= 0
        b, n = first.shape
        mask = None if bool(real.all()) else real
        quantized = None
        for layer, idx in zip(self.layers, tokens, strict=False):
            if tuple(idx.shape) != (b, n):
                raise ValueError(f"token layers differ in shape: {tuple(idx.shape)} vs {(b, n)}")
            flat = idx.reshape(-1) if mask is None else idx[mask]
            if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) >= layer.num_embeddings):
                raise ValueError(f"token values must lie in [0, {layer.num_embeddings}) at real steps")
            codes = layer.lookup(flat.long())
            quantized = codes if quantized is None else quantized.add_(codes)
        return unflatten_steps(quantized, mask, b, n)
