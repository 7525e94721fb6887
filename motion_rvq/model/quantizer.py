"""Residual vector quantization with EMA codebooks.

`VectorQuantizer` is one codebook: nearest code, EMA update, initialisation from data and the
restart of dead codes. `ResidualVectorQuantizer` runs a stack of them on successive residuals
with quantization dropout, and passes the gradient through one straight-through estimator on
the summed code: the encoder's gradient from the reconstruction is the decoder's input gradient.

Everything here computes in float32, also under autocast. Latents (B, d, n) are handled as one
(B n, d) matrix of every step, padded ones included, so that no shape depends on the data: a
padded step is zeroed, is assigned the extra all-zero code K (its residual stays zero), and is
counted nowhere, so padding never enters a statistic, a restart or the commitment loss.

After the codebooks' one-time initialisation (a host decision on the first training batch) a
call reads nothing back from the device: restarts are `torch.where`s decided on it, and every
collective has the same shape on every rank at every step. The dropout depth is drawn on the
host (torch's CPU generator) before the call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn

from motion_rvq import distributed
from motion_rvq.checks import check_float, check_int
from motion_rvq.model.cpu_gemm import mm_nt
from motion_rvq.model.masking import check_mask

SUMS_METHODS = ("index_add", "one_hot")
SCORE_BLOCK_BYTES = 4 << 20  # CPU: distance scores computed and reduced this many bytes at a time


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
    if k % block or k < 2 * block or scores.device.type != "cpu" or torch.compiler.is_compiling():
        return scores.argmax(dim=1)
    blocks = scores.view(m, k // block, block)
    best_block = blocks.amax(dim=2).max(dim=1).indices  # (M,)
    within = blocks[torch.arange(m, device=scores.device), best_block].max(dim=1).indices
    return best_block.mul_(block).add_(within)


def code_counts(idx: Tensor, num_codes: int) -> Tensor:
    """How often each of `num_codes` codes occurs in idx (M,), as float32 (a fixed shape, unlike
    `bincount`, and exact up to 2^24 per code)."""
    counts = torch.zeros(num_codes, dtype=torch.float32, device=idx.device)
    return counts.index_add_(0, idx, torch.ones(idx.shape, dtype=torch.float32, device=idx.device))


def _scattered_sums(x: Tensor, idx: Tensor, num_codes: int) -> Tensor:
    return x.new_zeros((num_codes, x.shape[1])).index_add_(0, idx, x)


def _scattered_sums_shape(x: Tensor, idx: Tensor, num_codes: int) -> Tensor:
    return x.new_empty((num_codes, x.shape[1]))


# The scatter as an operator torch.compile calls as it is, never generates code for: inductor's
# CPU code for it, fused with the residual update after it, put rows on the wrong codes with a
# padded batch (torch 2.13; tests/test_compiled_step.py). torch < 2.4 has no custom operators:
# compiled, it takes the one-hot matmul.
if hasattr(torch.library, "custom_op"):
    scattered_sums = torch.library.custom_op(
        "motion_rvq::scattered_sums",
        _scattered_sums,
        mutates_args=(),
        schema="(Tensor x, Tensor idx, int num_codes) -> Tensor",
    )
    scattered_sums.register_fake(_scattered_sums_shape)
else:  # pragma: no cover
    scattered_sums = None


def add_code_sums_(sums: Tensor, x: Tensor, idx: Tensor, method: str = "index_add") -> Tensor:
    """sums (K, d) += the sum of the rows of x (M, d) assigned to each code by idx (M,).

    "index_add" scatters the rows (the fastest on CPU; on CUDA it adds with atomics, in no fixed
    order; compiled, through the `scattered_sums` operator); "one_hot" is a (K, M) @ (M, d)
    matmul, deterministic everywhere and M K d FLOP.
    """
    if method == "index_add":
        if torch.compiler.is_compiling():
            return sums.add_(scattered_sums(x, idx, sums.shape[0]))
        return sums.index_add_(0, idx, x)
    if method == "one_hot":
        one_hot = torch.nn.functional.one_hot(idx, sums.shape[0]).to(x.dtype)
        return sums.addmm_(one_hot.t(), x)
    raise ValueError(f"sums method {method!r}: expected one of {', '.join(SUMS_METHODS)}")


def default_sums_method(device: torch.device, compiling: bool = False) -> str:
    """The EMA sums' method: the one-hot matmul on CUDA where torch is asked for deterministic
    algorithms, and compiled where torch has no custom operators; else index_add
    (benchmarks/bench_quantizer.py measures both)."""
    if compiling and scattered_sums is None:
        return "one_hot"
    if device.type == "cuda" and torch.are_deterministic_algorithms_enabled():
        return "one_hot"
    return "index_add"


def code_perplexity(counts: Tensor) -> Tensor:
    """exp(entropy) of the code distribution given by `counts` (K,): 1 (one code) .. K (uniform)."""
    p = counts.double() / counts.sum().clamp_min(1)
    return torch.exp(-(p * torch.log(p.clamp_min(1e-30))).sum()).float()


def code_usage(counts: Tensor) -> Tensor:
    """Fraction of the codebook that `counts` (K,) selected at least once."""
    return (counts > 0).float().mean()


def score_block_rows(m: int, k: int, device: torch.device) -> int:
    """Rows of the (M, K) score matrix to compute and reduce at a time: on CPU a block of about
    SCORE_BLOCK_BYTES, reduced while it is still in cache; elsewhere (and compiled) all of them."""
    if device.type != "cpu" or torch.compiler.is_compiling():
        return max(m, 1)
    rows = max(256, SCORE_BLOCK_BYTES // (4 * k))
    if m <= rows:
        return max(m, 1)
    blocks = -(-m // rows)
    return (-(-m // blocks) + 7) // 8 * 8  # equal blocks, rows a multiple of 8


class Workspace:
    """Reusable scratch tensors for the quantizer's hot loop.

    Fresh multi-megabyte tensors cost page faults on every eager call (more than the arithmetic
    on them here); the loop's internal temporaries live in these buffers instead. Nothing that
    leaves the quantizer (outputs, tensors kept for backward) is ever taken from here. Compiled,
    every request is a fresh tensor: the compiler plans the memory itself.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        if torch.compiler.is_compiling():
            return torch.empty(shape, dtype=like.dtype, device=like.device)
        numel = math.prod(shape)
        buf = self._buffers.get(name)
        if (
            buf is None
            or buf.numel() < numel
            or buf.dtype != like.dtype
            or buf.device != like.device
            or (buf.is_inference() and not torch.is_inference_mode_enabled())  # made in eval, now training
        ):
            buf = torch.empty(numel, dtype=like.dtype, device=like.device)
            self._buffers[name] = buf
        return buf[:numel].view(shape)


def compute_dtype(layer: nn.Module) -> torch.dtype:
    """float32, whatever the autocast state; float64 for a model made double (`model.double()`)."""
    return torch.float64 if layer.codebook.dtype == torch.float64 else torch.float32


def check_latent(z: Tensor, mask: Tensor | None, dim: int) -> Tensor | None:
    """Validate latents z (B, dim, n) and their mask (B, n); return the mask as bool (or None)."""
    if not isinstance(z, Tensor) or not z.is_floating_point():
        what = f"a {z.dtype} tensor" if isinstance(z, Tensor) else type(z).__name__
        raise ValueError(
            f"z must be a floating-point torch.Tensor (batch, latent_dim={dim}, steps), got {what}"
        )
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
        self._ready = False  # the `initialized` buffer, read once on the host and then known

    def extra_repr(self) -> str:
        return (
            f"num_embeddings={self.num_embeddings}, dim={self.dim}, decay={self.decay}, "
            f"dead_code_threshold={self.dead_code_threshold}"
        )

    @property
    def ready(self) -> bool:
        """Whether the codebook has been initialised from data. Reads the `initialized` buffer
        only until it says so; a loaded state_dict is read again."""
        if not self._ready:
            self._ready = bool(self.initialized)
        return self._ready

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._ready = False

    @torch.no_grad()
    def nearest(self, x: Tensor) -> Tensor:
        """Index (M,) of the nearest code to each row of x (M, d) by squared L2.

        argmin |x - e|^2 = argmax (x.e - |e|^2 / 2): one matmul; |x|^2 does not change the winner.
        """
        half_sq_norm = self.codebook.pow(2).sum(1).mul_(-0.5)
        return row_argmax(mm_nt(x, self.codebook, half_sq_norm))

    def lookup(self, idx: Tensor) -> Tensor:
        """Codes (M, d) of indices (M,)."""
        return self.codebook.index_select(0, idx)

    def code_table(self, padded: bool) -> Tensor:
        """The codebook, with an extra all-zero code K (the padded steps') when `padded`."""
        if not padded:
            return self.codebook
        table = self.workspace.get("table", (self.num_embeddings + 1, self.dim), self.codebook)
        table[: self.num_embeddings] = self.codebook
        table[self.num_embeddings].zero_()
        return table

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
        self._ready = True

    @torch.no_grad()
    def ema_update(self, counts: Tensor, sums: Tensor) -> None:
        """EMA step from this (global) batch's code counts (K,) and sums (K, d)."""
        ema_inplace(self.cluster_size, counts.to(self.cluster_size.dtype), self.decay)
        ema_inplace(self.embed_sum, sums, self.decay)
        torch.div(
            self.embed_sum, laplace_smoothing(self.cluster_size, self.eps).unsqueeze(1), out=self.codebook
        )

    @torch.no_grad()
    def restart_dead_codes(self, fresh: Tensor, any_vectors: Tensor) -> Tensor:
        """Codes whose EMA count is below the threshold restart at `fresh` (K, d) rows, drawn
        from the batch's real vectors; nothing restarts when the batch had none (`any_vectors`,
        a bool tensor). Decided on the device; returns how many codes restarted."""
        dead = (self.cluster_size < self.dead_code_threshold) & any_vectors
        # a lerp by exactly 0 (keep) or 1 (restart) gives one end exactly: a torch.where on finite
        # rows, in place and vectorised (a row-broadcast where is neither, and 2x slower on CPU)
        weight = dead.unsqueeze(1).to(self.codebook.dtype)
        threshold = self.dead_code_threshold
        self.codebook.lerp_(fresh, weight)
        self.embed_sum.lerp_(fresh if threshold == 1.0 else fresh * threshold, weight)
        self.cluster_size.masked_fill_(dead, threshold)
        return dead.sum()

    def num_dead_codes(self) -> Tensor:
        """Codes whose EMA count is below the restart threshold now."""
        return (self.cluster_size < max(self.dead_code_threshold, 1e-12)).sum()

    def forward(self, z: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """z (B, d, n) -> (quantized (B, d, n), indices (B, n) with -1 at padding, commitment loss)."""
        mask = check_latent(z, mask, self.dim)
        if self.training and not self.ready:
            initialize_layers(z, mask, [self])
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


class _StraightThrough(torch.autograd.Function):
    """Forward: the quantized value and the commitment loss, computed without autograd.
    Backward: the straight-through estimator (dL/dz = dL/dq) plus the closed-form gradient of
    the commitment loss, `commit_grad` (B, d, n):

    commit = c * sum_l mean(r_{l+1}^2) with r_{l+1} = z - sum_{k<=l} sg(q_k), so
    d commit / dz = 2 c / (M d) * sum_l r_{l+1}.
    """

    @staticmethod
    def forward(ctx, z, quantized, commit, commit_grad):
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(commit_grad)
        return quantized, commit  # returned inputs: autograd gives them back as views, no copy

    @staticmethod
    def backward(ctx, grad_q, grad_commit):
        (commit_grad,) = ctx.saved_tensors
        grad_z = grad_q
        if grad_commit is not None and commit_grad is not None:
            grad_z = (
                commit_grad * grad_commit
                if grad_z is None
                else torch.addcmul(grad_q, commit_grad, grad_commit)
            )
        return grad_z, None, None, None


class _Search(NamedTuple):
    indices: list[Tensor]  # (M,) per layer, K at padded steps
    residual: Tensor  # (M, d): the last layer's residual, 0 at padded steps
    commit: Tensor  # sum_l c_l |r_{l+1}|^2 over every step (padded ones are 0)
    residual_sum: Tensor | None  # (M, d): sum_l c_l r_{l+1}, when a gradient is wanted
    sums: list[Tensor] | None  # (K + 1, d) per layer: the vectors assigned to each code (row K: padding)


@torch.no_grad()
def _search(x: Tensor, padded: Tensor | None, layers, tables, *, need_grad: bool, need_sums: bool,
            workspace: Workspace) -> _Search:  # fmt: skip
    """Assign each row of x (M, d) (zero at padded rows) to its nearest code, layer after layer.

    On CPU the rows go in blocks that run through every layer while their scores are in cache.
    """
    m, d = x.shape
    k = layers[0].num_embeddings
    r = workspace.get("residual", (m, d), x)
    r.copy_(x)
    residual_sum = torch.empty_like(x) if need_grad else None
    sums = list(workspace.get("sums", (len(layers), k + 1, d), x).zero_()) if need_sums else None
    indices = [torch.empty(m, dtype=torch.long, device=x.device) for _ in layers]
    half_sq_norms = [layer.codebook.pow(2).sum(1).mul_(-0.5) for layer in layers]
    commits = [x.new_zeros(()) for _ in layers]
    rows = score_block_rows(m, k, x.device)
    compiling = torch.compiler.is_compiling()
    sums_method = default_sums_method(x.device, compiling)
    for start in range(0, m, rows):
        stop = min(start + rows, m)
        block = r[start:stop]
        for i, layer in enumerate(layers):
            scores = workspace.get("scores", (stop - start, k), x) if not compiling else None
            scores = mm_nt(block, layer.codebook, half_sq_norms[i], out=scores)
            best = row_argmax(scores)
            if padded is not None:
                best = best.masked_fill_(padded[start:stop], k)
            indices[i][start:stop] = best
            if sums is not None:
                add_code_sums_(sums[i], block, best, sums_method)
            if compiling:
                block.sub_(tables[i].index_select(0, best))
            else:
                block.sub_(
                    torch.index_select(tables[i], 0, best, out=workspace.get("codes", (stop - start, d), x))
                )
            if layer.commitment_cost > 0:
                flat = block.reshape(-1)
                commits[i] = commits[i] + torch.dot(flat, flat)
            if residual_sum is not None:
                part = residual_sum[start:stop]
                if i == 0:
                    part.copy_(block).mul_(layer.commitment_cost)
                else:
                    part.add_(block, alpha=layer.commitment_cost)
    commit = x.new_zeros(())
    for layer, c in zip(layers, commits, strict=True):
        if layer.commitment_cost > 0:
            commit = commit + c * layer.commitment_cost
    return _Search(indices, r, commit, residual_sum, sums)


def _restart_candidates(
    x: Tensor, valid: Tensor | None, real: Tensor, search: _Search, tables
) -> list[Tensor]:
    """K rows per layer for dead codes to restart from: the inputs of each layer at K steps drawn
    uniformly from the real steps of the whole batch (every rank's, in rank order), the same on
    every rank, as one process would draw them. One draw serves every layer of the call."""
    m = x.shape[0]
    k = tables[0].shape[0] - (1 if valid is not None else 0)
    world = distributed.world_size()
    u = distributed.broadcast_(torch.rand(k, device=x.device))  # every rank takes rank 0's draw
    if world > 1:
        per_rank = distributed.all_gather_stack(real.reshape(1)).reshape(-1)  # real steps of each rank
        total = per_rank.sum()
        offset = per_rank[: distributed.rank()].sum()
    else:
        total, offset = real, torch.zeros_like(real)
    pick = (u * total).long().clamp_(max=(total - 1).clamp(min=0))  # global real-step index
    local = pick - offset
    if valid is not None:
        position = torch.searchsorted(valid.long().cumsum(0), local.clamp(min=0), right=True)
    else:
        position = local
    position = position.clamp(0, max(m - 1, 0))
    rows = x[position] if m else x.new_zeros((k, x.shape[1]))
    candidates = []
    for i, table in enumerate(tables):
        candidates.append(rows)
        if i + 1 < len(tables) and m:
            rows = rows - table.index_select(0, search.indices[i][position])
    if world > 1:  # the rank that holds a drawn step gives it, the others give zeros
        owned = ((local >= 0) & (local < real)).unsqueeze(1).to(x.dtype)
        candidates = [c * owned for c in candidates]
    return candidates


@torch.no_grad()
def _update(
    layers, x: Tensor, valid: Tensor | None, real: Tensor, search: _Search, tables, counts: list[Tensor]
) -> tuple[list, list]:
    """EMA update of every layer from the whole (global) batch, given this rank's code `counts`,
    then restarts; returns the global code counts and the codes restarted, per layer. One
    all-reduce serves every layer."""
    k = layers[0].num_embeddings
    sums = [s[:k] for s in search.sums]
    restart = any(layer.dead_code_threshold > 0 for layer in layers)
    candidates = _restart_candidates(x, valid, real, search, tables) if restart else []
    any_vectors = real > 0
    if distributed.world_size() > 1:
        parts = [*counts, *sums, *candidates, real.reshape(1).to(x.dtype)]
        flat = torch.cat([p.reshape(-1) for p in parts])
        distributed.all_reduce_sum_(flat)
        pieces = torch.split(flat, [p.numel() for p in parts])
        unpacked = [piece.view_as(p) for piece, p in zip(pieces, parts, strict=True)]
        n = len(layers)
        counts, sums = unpacked[:n], unpacked[n : 2 * n]
        candidates = unpacked[2 * n : 2 * n + len(candidates)]
        any_vectors = unpacked[-1].reshape(()) > 0
    restarted = []
    for i, layer in enumerate(layers):
        layer.ema_update(counts[i], sums[i])
        if layer.dead_code_threshold > 0:
            restarted.append(layer.restart_dead_codes(candidates[i], any_vectors))
        else:
            restarted.append(torch.zeros((), dtype=torch.long, device=x.device))
    return counts, restarted


@torch.no_grad()
def initialize_layers(z: Tensor, mask: Tensor | None, layers) -> None:
    """The codebooks' one-time initialisation from a first training batch z (B, d, n): each
    layer not yet initialised draws its codes from the real steps' residuals after the layers
    before it. A host decision (the steps are compacted), taken once."""
    r = z.detach().to(compute_dtype(layers[0])).transpose(1, 2)
    r = r[mask] if mask is not None else r.reshape(-1, z.shape[1])
    for layer in layers:
        if not layer.ready and (r.shape[0] > 0 or distributed.world_size() > 1):
            layer.initialize_from(r)
        if r.shape[0]:
            r = r - layer.codebook[layer.nearest(r)]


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
    With `update` (training) the layers' EMA statistics move and dead codes restart; the
    codebooks must be initialised (`initialize_layers`) first.
    """
    stats = stats if stats is not None else QuantizerStats([], [])
    workspace = workspace or Workspace()
    with torch.autocast(device_type=z.device.type, enabled=False):
        zf = z.to(compute_dtype(layers[0]))
        b, d, n = zf.shape
        m = b * n
        x = workspace.get("input", (m, d), zf)
        x.view(b, n, d).copy_(zf.detach().transpose(1, 2))
        valid = None if mask is None else mask.reshape(m)
        padded = None if valid is None else ~valid
        if padded is not None:
            x.masked_fill_(padded.unsqueeze(1), 0.0)
        # a fill, not torch.tensor(m, device=...): on a GPU that is a copy from the host, which waits
        real = valid.sum() if valid is not None else torch.full((), m, dtype=torch.long, device=z.device)
        tables = [layer.code_table(valid is not None) for layer in layers]
        need_grad = zf.requires_grad and torch.is_grad_enabled()
        search = _search(
            x, padded, layers, tables, need_grad=need_grad, need_sums=update, workspace=workspace
        )
        k = layers[0].num_embeddings
        counts = [code_counts(idx, k + 1)[:k] for idx in search.indices]  # padded steps: code k, dropped
        if update:
            counts, restarted = _update(layers, x, valid, real, search, tables, counts)
        else:
            restarted = [torch.zeros((), dtype=torch.long, device=z.device) for _ in layers]
        stats.counts.extend(counts)
        stats.restarted.extend(restarted)
        scale = 1.0 / (real.clamp(min=1) * d)
        commit = search.commit * scale
        quantized = torch.sub(x, search.residual).view(b, n, d).transpose(1, 2)
        commit_grad = None
        if search.residual_sum is not None:
            commit_grad = search.residual_sum.mul_(2.0 * scale).view(b, n, d).transpose(1, 2)
        if valid is None:
            tokens = [idx.view(b, n) for idx in search.indices]
        else:
            tokens = [idx.masked_fill(padded, -1).view(b, n) for idx in search.indices]
        if need_grad:
            quantized, commit = _StraightThrough.apply(zf, quantized, commit, commit_grad)
    return quantized, tokens, commit


class ResidualVectorQuantizer(nn.Module):
    """`num_quantizers` EMA codebooks on successive residuals, with quantization dropout.

    In training, with probability `quantization_dropout` only the first k ~ U{1..V+1} layers
    are active for the batch (drawn on the host, `draw_num_active`). Eval always uses every
    layer and changes no buffer. `quantize` returns a call's result with its per-layer code
    counts and restarts.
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
        self._host_rng_shared = False

    @property
    def num_embeddings(self) -> int:
        return self.layers[0].num_embeddings

    @property
    def ready(self) -> bool:
        """Whether every layer's codebook has been initialised from data."""
        return all(layer.ready for layer in self.layers)

    def draw_num_active(self) -> int:
        """How many layers this training batch uses (quantization dropout): a host decision from
        torch's CPU generator, which the first draw under data parallelism sets to rank 0's on
        every rank, so that every rank draws alike from then on with no exchange."""
        active, p = self.num_quantizers, self.quantization_dropout
        if not self.training or p <= 0:
            return active
        if not self._host_rng_shared and distributed.world_size() > 1:
            distributed.share_host_rng(self.layers[0].codebook.device)
            self._host_rng_shared = True
        if float(torch.rand(())) < p:
            active = int(torch.randint(1, self.num_quantizers + 1, ()))
        return active

    @torch.no_grad()
    def initialize(self, z: Tensor, mask: Tensor | None = None) -> None:
        """Initialise every layer not yet initialised from latents z (B, d, n) (the first
        training batch's; a training forward does it by itself when needed)."""
        mask = check_latent(z, mask, self.layers[0].dim)
        initialize_layers(z, mask, list(self.layers))

    def quantize(
        self, z: Tensor, mask: Tensor | None = None, *, num_active: int | None = None
    ) -> QuantizerOutput:
        """The call `self(z, mask)` (forward hooks see it) with its per-layer statistics."""
        stats = QuantizerStats([], [])
        return QuantizerOutput(*self(z, mask, stats=stats, num_active=num_active), stats)

    def forward(
        self,
        z: Tensor,
        mask: Tensor | None = None,
        *,
        stats: QuantizerStats | None = None,
        num_active: int | None = None,
    ) -> tuple[Tensor, list[Tensor], Tensor]:
        """z (B, d, n), mask (B, n) bool -> (q (B, d, n), tokens: one (B, n) per active layer, commit).

        q is the sum of the active layers' codes in value and z in gradient; padded steps are 0
        in q and -1 in the tokens. `stats`, when given, receives each active layer's statistics.
        `num_active` (training): the dropout depth drawn beforehand, e.g. outside a compiled step.
        """
        mask = check_latent(z, mask, self.layers[0].dim)
        if self.training and not self.ready:
            initialize_layers(z, mask, list(self.layers))
        if num_active is None:
            num_active = self.draw_num_active()
        elif (
            isinstance(num_active, bool)
            or not isinstance(num_active, int)
            or not 1 <= num_active <= len(self.layers)
        ):
            raise ValueError(
                f"num_active={num_active!r}: expected an integer in 1..num_quantizers={len(self.layers)}"
            )
        active = list(self.layers[:num_active])
        return residual_quantize(z, mask, active, update=self.training, stats=stats, workspace=self.workspace)

    @torch.no_grad()
    def encode(self, z: Tensor, mask: Tensor | None = None, num_layers: int | None = None) -> list[Tensor]:
        """Indices (B, n) of the first `num_layers` layers (default all); no buffer changes."""
        mask = check_latent(z, mask, self.layers[0].dim)
        num_layers = self.num_quantizers if num_layers is None else check_int("num_layers", num_layers, 1)
        if num_layers > self.num_quantizers:
            raise ValueError(
                f"num_layers={num_layers}: expected at most num_quantizers={self.num_quantizers}"
            )
        layers = list(self.layers[:num_layers])
        return residual_quantize(z, mask, layers, update=False, workspace=self.workspace)[1]

    @torch.no_grad()
    def decode(self, tokens: list[Tensor] | Tensor, *, check_values: bool = True) -> Tensor:
        """Sum of codes (B, d, n) of a prefix of the layers' indices; -1 (padding) decodes to 0.

        `check_values`: that every real step's index lies in [0, K), a clear error for tokens from
        outside (a host read); off for tokens this quantizer has just made (validation)."""
        tokens = list(tokens)
        if not 1 <= len(tokens) <= self.num_quantizers:
            raise ValueError(f"tokens has {len(tokens)} layers: expected 1..{self.num_quantizers}")
        for i, idx in enumerate(tokens):
            if (
                not isinstance(idx, Tensor)
                or idx.is_floating_point()
                or idx.is_complex()
                or idx.dtype == torch.bool
            ):
                kind = idx.dtype if isinstance(idx, Tensor) else type(idx).__name__
                raise ValueError(f"tokens[{i}] is {kind}: expected an integer tensor of code indices")
        tokens = [idx if idx.dtype in (torch.int64, torch.int32) else idx.long() for idx in tokens]
        first = tokens[0]
        if first.dim() != 2 or first.numel() == 0:
            raise ValueError(f"tokens[0] has shape {tuple(first.shape)}: expected (batch, steps), both >= 1")
        real = first >= 0
        b, n = first.shape
        quantized = None
        for i, (layer, idx) in enumerate(zip(self.layers, tokens, strict=False)):
            if tuple(idx.shape) != (b, n):
                raise ValueError(f"token layers differ in shape: {tuple(idx.shape)} vs {(b, n)}")
            if check_values:
                bad = real & ((idx < 0) | (idx >= layer.num_embeddings))
                if bool(bad.any()):
                    row, step = (int(v) for v in bad.nonzero()[0])
                    raise ValueError(
                        f"token values must lie in [0, {layer.num_embeddings}) at real steps: layer {i} has "
                        f"{int(idx[row, step])} at sequence {row}, step {step}"
                    )
            codes = layer.code_table(True).index_select(
                0, idx.masked_fill(~real, layer.num_embeddings).reshape(-1)
            )
            quantized = codes if quantized is None else quantized.add_(codes)
        return quantized.view(b, n, -1).transpose(1, 2)
