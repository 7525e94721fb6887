"""The Motion-S RVQ-VAE: encoder -> residual quantizer -> decoder."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from motion_rvq._checks import check_float, check_int, check_power_of_two
from motion_rvq.model.convnets import MotionDecoder, MotionEncoder
from motion_rvq.model.masking import check_mask
from motion_rvq.model.quantizer import ResidualVectorQuantizer


class RVQVAE(nn.Module):
    """Motion (B, D, N) -> tokens -> motion, as the seed card draws it.

    N need not be a multiple of `downsampling_ratio`: the motion is zero-padded inside and N
    frames come back. `mask` (B, N) bool marks real frames; padded frames never influence real
    ones, the codebooks or the losses, and come back as zeros.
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
        check_int("input_dim", input_dim, 1)
        check_int("output_dim", output_dim, 1)
        check_int("latent_dim", latent_dim, 1)
        check_power_of_two("downsampling_ratio", downsampling_ratio)
        check_int("num_quantizers", num_quantizers, 1)
        check_int("num_embeddings", num_embeddings, 2)
        check_float("commitment_cost", commitment_cost, 0.0, float("inf"), high_open=True)
        check_float("decay", decay, 0.0, 1.0, high_open=True)
        check_float("quantization_dropout", quantization_dropout, 0.0, 1.0)
        self.input_dim = input_dim
        self.output_dim = output_dim
        self.downsampling_ratio = downsampling_ratio
        self.encoder = MotionEncoder(input_dim, latent_dim, hidden_dim, downsampling_ratio, num_layers)
        self.quantizer = ResidualVectorQuantizer(
            latent_dim,
            num_quantizers,
            num_embeddings,
            decay,
            commitment_cost,
            quantization_dropout,
            dead_code_threshold,
        )
        self.decoder = MotionDecoder(output_dim, latent_dim, hidden_dim, downsampling_ratio, num_layers)

    @property
    def num_quantizers(self) -> int:
        return self.quantizer.num_quantizers

    def forward(self, motion: Tensor, mask: Tensor | None = None) -> tuple[Tensor, list[Tensor], Tensor]:
        """motion (B, D, N), mask (B, N) -> (recon (B, D, N), tokens per active layer (B, n), commit)."""
        n_frames = motion.shape[-1] if motion.dim() == 3 else 0
        z, latent_mask = self._encode(motion, mask)
        q, tokens, commit = self.quantizer(z, latent_mask)
        recon = self.decoder(q, latent_mask)[..., :n_frames]
        return self._zero_padding(recon, mask), tokens, commit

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
    def decode_from_tokens(self, tokens: list[Tensor]) -> Tensor:
        """Tokens of the first k layers (any 1 <= k <= num_quantizers) -> motion (B, D, n * ratio)."""
        tokens = list(tokens)
        if not tokens:
            raise ValueError("tokens is empty: expected 1..num_quantizers (B, n) tensors")
        q = self.quantizer.decode(tokens)
        real = tokens[0] >= 0
        return self.decoder(q, None if bool(real.all()) else real)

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
        return self.encoder(motion, mask)

    def _check_motion(self, motion: Tensor) -> None:
        if not isinstance(motion, Tensor):
            raise ValueError(
                f"motion must be a torch.Tensor (B, {self.input_dim}, N), got {type(motion).__name__}"
            )
        if motion.dim() != 3:
            raise ValueError(
                f"motion has shape {tuple(motion.shape)}: expected 3 dims (batch, "
                f"input_dim={self.input_dim}, frames)"
            )
        if motion.shape[1] != self.input_dim:
            raise ValueError(
                f"motion has shape {tuple(motion.shape)}: dim 1 must be input_dim={self.input_dim} "
                "(features as channels: (batch, input_dim, frames))"
            )
        if motion.shape[0] < 1 or motion.shape[2] < 1:
            raise ValueError(
                f"motion has shape {tuple(motion.shape)}: expected at least 1 sequence of >= 1 frame"
            )
        if not motion.is_floating_point():
            raise ValueError(f"motion has dtype {motion.dtype}: expected a floating-point tensor")

    @staticmethod
    def _zero_padding(x: Tensor, mask: Tensor | None) -> Tensor:
        return x if mask is None else x * mask.unsqueeze(1).to(x.dtype)
