"""The Motion-S RVQ-VAE: encoder -> residual quantizer -> decoder."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from motion_rvq.model.convnets import MotionDecoder, MotionEncoder
from motion_rvq.model.masking import as_channel_mask, check_mask
from motion_rvq.model.quantizer import QuantizerStats, ResidualVectorQuantizer


class Reconstruction(NamedTuple):
    """One call of the RVQ-VAE: what `forward` returns, and the quantizer's per-layer statistics."""

    recon: Tensor  # (B, D, N), zero at padded frames
    tokens: list[Tensor]  # one (B, n) index tensor per active layer, -1 at padded steps
    commit: Tensor  # the commitment loss (scalar)
    stats: QuantizerStats


class RVQVAE(nn.Module):
    """Motion (B, D, N) -> tokens -> motion: the Motion-S RVQ-VAE.

    N need not be a multiple of `downsampling_ratio`: the motion is zero-padded inside and N
    frames come back. `mask` (B, N) bool marks real frames; padded frames never influence real
    ones, the codebooks or the losses, and come back as zeros. Each part checks its own arguments.
    """

    def __init__(
        self,
        input_dim: int = 263,
        output_dim: int = 263,
        latent_dim: int = 256,
        downsampling_ratio: int = 4,
        num_quantizers: int = 6,
        num_embeddings: int = 512,
        commitment_cost: float = 1.0,
        decay: float = 0.99,
        quantization_dropout: float = 0.2,
        hidden_dim: int = 512,
        num_layers: int = 4,
        dead_code_threshold: float = 1.0,
    ) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.output_dim = output_dim
        self.downsampling_ratio = downsampling_ratio
        convnet = dict(latent_dim=latent_dim, hidden_dim=hidden_dim, num_layers=num_layers)
        self.encoder = MotionEncoder(input_dim=input_dim, downsampling_ratio=downsampling_ratio, **convnet)
        self.quantizer = ResidualVectorQuantizer(
            dim=latent_dim,
            num_quantizers=num_quantizers,
            num_embeddings=num_embeddings,
            commitment_cost=commitment_cost,
            decay=decay,
            quantization_dropout=quantization_dropout,
            dead_code_threshold=dead_code_threshold,
        )
        self.decoder = MotionDecoder(output_dim=output_dim, upsampling_ratio=downsampling_ratio, **convnet)

    @property
    def num_quantizers(self) -> int:
        return self.quantizer.num_quantizers

    def reconstruct(
        self, motion: Tensor, mask: Tensor | None = None, *, num_active: int | None = None
    ) -> Reconstruction:
        """motion (B, D, N), mask (B, N) -> (recon, tokens per active layer, commit, quantizer stats).

        `num_active` (training): the quantizer's dropout depth, drawn beforehand on the host
        (`quantizer.draw_num_active()`); by default the call draws it.
        """
        self._check_motion(motion)
        b, _, n_frames = motion.shape
        mask = check_mask(mask, b, n_frames)  # bool: an integer mask zeroes, never scales, the output
        if self.training and b * -(-n_frames // self.downsampling_ratio) < 2:
            raise ValueError(
                f"motion has shape {tuple(motion.shape)}: one latent step in all (downsampling_ratio="
                f"{self.downsampling_ratio}); training needs at least two, for BatchNorm's statistics"
            )
        z, latent_mask = self._encode(motion, mask)
        q, tokens, commit, stats = self.quantizer.quantize(z, latent_mask, num_active=num_active)
        recon = self.decoder(q, latent_mask)[..., :n_frames]
        return Reconstruction(self._zero_padding(recon, mask), tokens, commit, stats)

    def forward(self, motion: Tensor, mask: Tensor | None = None) -> tuple[Tensor, list[Tensor], Tensor]:
        """(recon, tokens, commit): `reconstruct` without the statistics."""
        return self.reconstruct(motion, mask)[:3]

    @torch.no_grad()
    def encode_to_tokens(
        self, motion: Tensor, mask: Tensor | None = None, num_layers: int | None = None
    ) -> list[Tensor]:
        """One (B, n) long tensor per layer (default all), values in [0, K), -1 at padded steps.

        n = ceil(N / ratio). Never changes a codebook; BatchNorm follows the module's mode, so
        call `eval()` first for inference.
        """
        z, latent_mask = self._encode(motion, mask)
        return self.quantizer.encode(z, latent_mask, num_layers)

    @torch.no_grad()
    def decode_from_tokens(self, tokens: list[Tensor], *, check_values: bool = True) -> Tensor:
        """Tokens of the first k layers (any 1 <= k <= num_quantizers) -> motion (B, D, n * ratio).
        `check_values`: see `ResidualVectorQuantizer.decode` (off: no host read)."""
        tokens = list(tokens)
        if not tokens:
            raise ValueError("tokens is empty: expected 1..num_quantizers (B, n) tensors")
        q = self.quantizer.decode(tokens, check_values=check_values)
        return self.decoder(q, tokens[0] >= 0)  # eval: the same values as no mask where all are real

    # ------------------------------------------------------------------ internals
    def _encode(self, motion: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
        self._check_motion(motion)
        b, _, n_frames = motion.shape
        mask = check_mask(mask, b, n_frames)
        pad = -n_frames % self.downsampling_ratio
        if pad:
            if mask is None:
                mask = motion.new_ones((b, n_frames), dtype=torch.bool)
            motion = F.pad(motion, (0, pad))
            mask = F.pad(mask, (0, pad), value=False)
        motion = self._zero_padding(motion, mask)
        weight = self._weight_dtype()
        return self.encoder(motion if motion.dtype == weight else motion.to(weight), mask)

    def _weight_dtype(self) -> torch.dtype:
        """The dtype of the encoder's weights: a motion of another floating dtype is cast to it."""
        return next(self.encoder.parameters()).dtype

    def _check_motion(self, motion: Tensor) -> None:
        d = self.input_dim
        if not isinstance(motion, Tensor):
            raise ValueError(f"motion must be a torch.Tensor (B, {d}, N), got {type(motion).__name__}")
        shape = tuple(motion.shape)
        if motion.dim() != 3:
            raise ValueError(f"motion has shape {shape}: expected 3 dims (batch, input_dim={d}, frames)")
        if shape[1] != d:
            raise ValueError(
                f"motion has shape {shape}: dim 1 must be input_dim={d} "
                "(features as channels: (batch, input_dim, frames))"
            )
        if shape[0] < 1 or shape[2] < 1:
            raise ValueError(f"motion has shape {shape}: expected at least 1 sequence of >= 1 frame")
        if not motion.is_floating_point():
            raise ValueError(f"motion has dtype {motion.dtype}: expected a floating-point tensor")

    @staticmethod
    def _zero_padding(x: Tensor, mask: Tensor | None) -> Tensor:
        return x if mask is None else x * as_channel_mask(mask, x.dtype)
