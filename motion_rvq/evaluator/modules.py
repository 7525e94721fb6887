"""The evaluator's modules (state_dict names and shapes exactly the checkpoint's) and
`T2MEvaluator`, which embeds evaluator-normalised motions; see `motion_rvq.evaluator`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

DATASETS = {"t2m": 263, "kit": 251}  # dim_pose per evaluator dataset
CONTACT_DIMS = 4  # the foot contacts, the last dims of a frame, which the evaluator never reads
UNIT_LENGTH = 4  # the evaluator's temporal downsampling (its opt.txt unit_length)
MOVEMENT_DIM = 512  # dim_movement_enc_hidden = dim_movement_latent
MOTION_HIDDEN = 1024  # dim_motion_hidden, the GRU's width
EMBED_DIM = 512  # dim_coemb_hidden, the embedding FID and Diversity are computed on
META_STD_FACTOR = 25.0  # evaluator meta std / dataset std on the root and contact dims (5, applied twice)
DEFAULT_CHUNK_SIZE = 256  # motions per GRU call (benchmarks/bench_evaluator.py)

CHECKPOINT_FILE = Path("text_mot_match", "model", "finest.tar")
META_DIR = Path("Comp_v6_KLD005", "meta")
MODULE_KEYS = ("movement_encoder", "motion_encoder")


class EvaluatorError(ValueError):
    """A missing, unreadable or mismatched evaluator file, or bad input to the evaluator."""


# --------------------------------------------------------------------------- the modules
class MovementConvEncoder(nn.Module):
    """Two stride-2 convolutions and a per-step Linear: (B, T, input_size) -> (B, T // 4, output_size).

    Token t sees frames 4t-3 .. 4t+6, so the last token of a motion of m frames also reads frames
    m .. m+2 (padding) and nothing from frame m+3 on.
    """

    def __init__(self, input_size: int, hidden_size: int = MOVEMENT_DIM, output_size: int = MOVEMENT_DIM):
        super().__init__()
        self.main = nn.Sequential(
            nn.Conv1d(input_size, hidden_size, 4, 2, 1),
            nn.Dropout(0.2),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv1d(hidden_size, output_size, 4, 2, 1),
            nn.Dropout(0.2),
            nn.LeakyReLU(0.2, inplace=True),
        )
        self.out_net = nn.Linear(output_size, output_size)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, input_size) -> (B, T // 4, output_size)."""
        return self.out_net(self.main(x.transpose(1, 2)).transpose(1, 2))


class MotionEncoderBiGRUCo(nn.Module):
    """Linear, bidirectional GRU from a learned initial state, MLP on the two final states.

    `forward` is the plain formulation (nn.GRU on a packed sequence); `T2MEvaluator.embed` runs the
    same computation faster.
    """

    def __init__(
        self, input_size: int = MOVEMENT_DIM, hidden_size: int = MOTION_HIDDEN, output_size: int = EMBED_DIM
    ):
        super().__init__()
        self.input_emb = nn.Linear(input_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = _co_embedding_head(2 * hidden_size, output_size)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))

    def final_states(self, gru: nn.GRU, inputs: Tensor, lengths: Tensor, *, enforce_sorted: bool) -> Tensor:
        """The (B, 2H) forward state at each sequence's last step and backward state at step 0."""
        h0 = self.hidden.expand(-1, inputs.shape[0], -1).contiguous()
        packed = pack_padded_sequence(inputs, lengths.cpu(), batch_first=True, enforce_sorted=enforce_sorted)
        _, h_n = gru(packed, h0)
        return torch.cat([h_n[0], h_n[1]], dim=-1)

    def forward(self, inputs: Tensor, lengths: Tensor) -> Tensor:
        """inputs: (B, L, input_size) movement tokens, lengths: (B,) tokens per sequence -> (B, output_size)."""
        states = self.final_states(self.gru, self.input_emb(inputs), lengths, enforce_sorted=False)
        return self.output_net(states)


class TextEncoderBiGRUCo(nn.Module):
    """The text side's parameters (word + part-of-speech embeddings, GRU, MLP), only so that a random
    evaluator can be written in the real file format; FID and Diversity never use it."""

    def __init__(
        self, word_size: int = 300, pos_size: int = 15, hidden_size: int = 512, output_size: int = EMBED_DIM
    ):
        super().__init__()
        self.pos_emb = nn.Linear(pos_size, word_size)
        self.input_emb = nn.Linear(word_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = _co_embedding_head(2 * hidden_size, output_size)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))


def _co_embedding_head(input_size: int, output_size: int) -> nn.Sequential:
    hidden = input_size // 2
    return nn.Sequential(
        nn.Linear(input_size, hidden),
        nn.LayerNorm(hidden),
        nn.LeakyReLU(0.2, inplace=True),
        nn.Linear(hidden, output_size),
    )


def fold_input_embedding(encoder: MotionEncoderBiGRUCo) -> nn.GRU:
    """encoder.gru with encoder.input_emb folded into its input weights, for the raw movement tokens.

    W_ih' = W_ih W_emb and b_ih' = W_ih b_emb + b_ih, formed in float64 on the CPU and rounded once
    to the encoder's dtype; the recurrent weights are copied as they are. On the encoder's device.
    """
    gru, emb = encoder.gru, encoder.input_emb
    folded = nn.GRU(
        emb.in_features, gru.hidden_size, batch_first=True, bidirectional=True, dtype=torch.float64
    )

    def weight(module: nn.Module, name: str) -> Tensor:
        return getattr(module, name).detach().to("cpu", torch.float64)

    w_emb, b_emb = weight(emb, "weight"), weight(emb, "bias")
    with torch.no_grad():
        for suffix in ("l0", "l0_reverse"):
            w_ih = weight(gru, f"weight_ih_{suffix}")
            getattr(folded, f"weight_ih_{suffix}").copy_(w_ih @ w_emb)
            getattr(folded, f"bias_ih_{suffix}").copy_(w_ih @ b_emb + weight(gru, f"bias_ih_{suffix}"))
            for name in (f"weight_hh_{suffix}", f"bias_hh_{suffix}"):
                getattr(folded, name).copy_(weight(gru, name))
    return folded.to(emb.weight.device, emb.weight.dtype).requires_grad_(False).eval()


# --------------------------------------------------------------------------- the evaluator
class T2MEvaluator(nn.Module):
    """The evaluator's motion side for one dataset, with its own normalisation stats.

    Always in eval mode (`train()` keeps it there): it is a frozen measuring instrument.
    mean, std: (dim_pose,) buffers, the evaluator's meta stats (not the dataset's or tokenizer's).
    """

    def __init__(
        self, dataset: str, mean: Tensor | np.ndarray | None = None, std: Tensor | np.ndarray | None = None
    ):
        super().__init__()
        if dataset not in DATASETS:
            raise EvaluatorError(f"evaluator dataset {dataset!r}: expected one of {', '.join(DATASETS)}")
        self.dataset = dataset
        self.dim_pose = DATASETS[dataset]
        self.movement_encoder = MovementConvEncoder(self.dim_pose - CONTACT_DIMS)
        self.motion_encoder = MotionEncoderBiGRUCo()
        mean = torch.zeros(self.dim_pose) if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        std = torch.ones(self.dim_pose) if std is None else torch.as_tensor(std, dtype=torch.float32)
        self.register_buffer("mean", mean.reshape(self.dim_pose).clone())
        self.register_buffer("std", std.reshape(self.dim_pose).clone())
        self._folded: dict[str, Any] = {}  # a cache derived from the weights, never saved
        self.requires_grad_(False)
        self.train(False)

    def train(self, mode: bool = True) -> T2MEvaluator:
        """Stays in eval mode whatever is asked (Dropout off), also inside a training module."""
        return super().train(False)

    def normalize(self, raw: Tensor) -> Tensor:
        """Raw features (..., dim_pose) -> the evaluator's space (raw - mean) / std."""
        self._check_dim(raw, "raw features")
        return (raw - self.mean.to(raw.device)) / self.std.to(raw.device)

    def inputs(self, raw: Tensor, lengths: Tensor, frames: int, keep_padding: bool = False) -> Tensor:
        """Raw (B, N, D) features -> `embed`'s input (B, max(N, frames), D): the evaluator's
        normalisation, zero past each length (or, with `keep_padding`, past N only: MoMask keeps the
        decoder's output on the padding), zero-padded to `frames` as the evaluation loaders pad (the
        last movement token reads 3 frames past a motion's end)."""
        x = self.normalize(raw)
        if not keep_padding:
            real = torch.arange(x.shape[1], device=x.device)[None, :] < lengths.to(x.device)[:, None]
            x = x * real[..., None]
        return torch.nn.functional.pad(x, (0, 0, 0, max(int(frames) - x.shape[1], 0)))

    def denormalize(self, x: Tensor) -> Tensor:
        """The evaluator's space (..., dim_pose) -> raw features x * std + mean."""
        self._check_dim(x, "features")
        return x * self.std.to(x.device) + self.mean.to(x.device)

    @torch.inference_mode()
    def embed(self, motions: Tensor, lengths: Tensor, chunk_size: int = DEFAULT_CHUNK_SIZE) -> Tensor:
        """Embeddings of evaluator-normalised motions, in input order.

        motions: (B, T, dim_pose), already (x - mean) / std, zero-padded past each length (frames
        from length + 3 on are never read); lengths: (B,) integers, multiples of 4 in [4, T].
        Returns (B, 512) float32 on the evaluator's device. Batching changes no row beyond float
        rounding (~1e-6), so callers may pass a whole split at once; `chunk_size` bounds memory.
        """
        motions, lengths = self._checked(motions, lengths)
        if int(chunk_size) < 1:
            raise EvaluatorError(f"chunk_size={chunk_size}: expected an integer >= 1")
        device = self.mean.device
        out = torch.empty(len(lengths), EMBED_DIM, device=device)
        gru = self._folded_gru()
        order = torch.argsort(lengths, descending=True, stable=True)
        for begin in range(0, len(order), int(chunk_size)):
            rows = order[begin : begin + int(chunk_size)]
            m_lens = lengths[rows]
            longest = int(m_lens[0])
            frames = min(motions.shape[1], longest + UNIT_LENGTH)  # the encoders read up to frame m + 2
            x = motions[rows.to(motions.device), :frames, :-CONTACT_DIMS].to(device, torch.float32)
            tokens = self.movement_encoder(x)[:, : longest // UNIT_LENGTH]
            states = self.motion_encoder.final_states(gru, tokens, m_lens // UNIT_LENGTH, enforce_sorted=True)
            out[rows.to(device)] = self.motion_encoder.output_net(states)
        bad = (~torch.isfinite(out).all(dim=1)).nonzero().flatten().tolist()
        if bad:
            raise EvaluatorError(
                f"evaluator: motions at rows {listed(bad)} give non-finite embeddings (NaN or Inf in their "
                "frames); leave such motions out before embedding"
            )
        return out

    def _folded_gru(self) -> nn.GRU:
        """fold_input_embedding of the current weights, rebuilt when a weight changes or moves."""
        params = [self.motion_encoder.input_emb.weight, self.motion_encoder.input_emb.bias]
        params += list(self.motion_encoder.gru.parameters())
        key = tuple((p.data_ptr(), 0 if p.is_inference() else p._version, p.device, p.dtype) for p in params)
        if self._folded.get("key") != key:
            self._folded = {"key": key, "gru": fold_input_embedding(self.motion_encoder)}
        return self._folded["gru"]

    def _check_dim(self, x: Tensor, what: str) -> None:
        if x.shape[-1:] != (self.dim_pose,):
            raise EvaluatorError(
                f"evaluator: {what} have shape {tuple(x.shape)}; the {self.dataset} evaluator expects "
                f"(..., {self.dim_pose})"
            )

    def _checked(self, motions: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        motions = torch.as_tensor(motions)
        lengths = torch.as_tensor(lengths).cpu()
        if motions.ndim != 3 or motions.shape[2] != self.dim_pose:
            raise EvaluatorError(
                f"evaluator: motions have shape {tuple(motions.shape)}; the {self.dataset} evaluator expects "
                f"(B, T, {self.dim_pose})"
            )
        if not motions.is_floating_point():
            raise EvaluatorError(f"evaluator: motions have dtype {motions.dtype}; expected a float tensor")
        if lengths.shape != motions.shape[:1] or lengths.is_floating_point() or lengths.is_complex():
            raise EvaluatorError(
                f"evaluator: lengths have shape {tuple(lengths.shape)} and dtype {lengths.dtype}; expected "
                f"({motions.shape[0]},) integers, one per motion"
            )
        lengths = lengths.long()
        frames = motions.shape[1]
        bad = (
            ((lengths % UNIT_LENGTH != 0) | (lengths < UNIT_LENGTH) | (lengths > frames)).nonzero().flatten()
        )
        if len(bad):
            i = int(bad[0])
            raise EvaluatorError(
                f"evaluator: lengths[{i}] = {int(lengths[i])} ({len(bad)} bad in all): expected a multiple of "
                f"{UNIT_LENGTH} in [{UNIT_LENGTH}, {frames}] (the motions' padded length)"
            )
        return motions, lengths


def listed(items: list[Any], limit: int = 5) -> str:
    """The first `limit` items, and how many more."""
    shown = ", ".join(str(x) for x in items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")
