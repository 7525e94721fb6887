"""The Motion-S RVQ-VAE's convolutional encoder and decoder.

Each block is Conv1d(kernel 3) -> ReLU -> BatchNorm, the BatchNorm counting real frames only
and zeroing padded ones, so padding never reaches a real frame through the next kernel.

On the CPU both networks hold their activations frames as rows (the same parameters, and the
same results up to float32 rounding): where torch.mm is the fastest GEMM, eager float32, in the
row layout of `motion_rvq.model.rowconv` (the layers as GEMMs); where oneDNN is, as channels-last
(B, C, 1, N) tensors through oneDNN's 2-D convolutions (`rowconv.use_channels_last`). Elsewhere
the blocks run as the torch modules they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from motion_rvq import distributed
from motion_rvq.checks import check_int, check_power_of_two
from motion_rvq.model.masking import as_channel_mask, downsample_mask, upsample_mask
from motion_rvq.model.norm import MaskedBatchNorm1d
from motion_rvq.model.rowconv import (
    IN_PAD,
    STRIDE1,
    STRIDE2,
    TRANSPOSED,
    Layout,
    relu_norm_rows,
    row_conv,
    to_rows,
    use_channels_last,
    use_row_layout,
)


def to_channels_last(x: Tensor) -> Tensor:
    """(B, C, N) -> (B, C, 1, N) in channels-last memory (a view when x is (B, N, C) in memory)."""
    x4 = x.unsqueeze(2)
    return (
        x4
        if x4.is_contiguous(memory_format=torch.channels_last)
        else x4.contiguous(memory_format=torch.channels_last)
    )


def conv_channels_last(conv: nn.Module, x4: Tensor) -> Tensor:
    """A kernel-3 `nn.Conv1d` / `nn.ConvTranspose1d` applied to channels-last x4 (B, C, 1, N) as the
    2-D convolution it is, with its own parameters; channels-last output."""
    weight = conv.weight.unsqueeze(2)
    if isinstance(conv, nn.ConvTranspose1d):
        return F.conv_transpose2d(
            x4, weight, conv.bias, (1, conv.stride[0]), (0, conv.padding[0]), (0, conv.output_padding[0])
        )
    return F.conv2d(x4, weight, conv.bias, (1, conv.stride[0]), (0, conv.padding[0]))


def apply_conv(conv: nn.Module, x: Tensor) -> Tensor:
    """`conv` on (B, C, N) x as the module, on channels-last (B, C, 1, N) x as its 2-D form."""
    return conv_channels_last(conv, x) if x.dim() == 4 else conv(x)


class ConvBlock(nn.Module):
    """Conv1d (or ConvTranspose1d, stride 2) -> ReLU -> masked BatchNorm. x: (B, C_in, N)."""

    def __init__(
        self, in_channels: int, out_channels: int, *, stride: int = 1, transposed: bool = False
    ) -> None:
        super().__init__()
        if transposed:
            self.conv: nn.Module = nn.ConvTranspose1d(
                in_channels, out_channels, 3, stride=2, padding=1, output_padding=1
            )
        else:
            self.conv = nn.Conv1d(in_channels, out_channels, 3, stride=stride, padding=1)
        self.norm = MaskedBatchNorm1d(out_channels)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """mask: (B, N_out) bool for the block's output resolution, or None. x may also be
        channels-last (B, C_in, 1, N) (`to_channels_last`), and so is then the output."""
        h = apply_conv(self.conv, x)
        if x.dim() != 4 or mask is None or distributed.world_size() > 1:
            return self.norm(torch.relu(h), mask)  # channels-last unmasked: torch's channels-last kernels
        b, c, _, n = h.shape  # eager and masked: the row layout's fused ReLU + BatchNorm, on frame rows
        rows, _ = relu_norm_rows(h.permute(0, 2, 3, 1).reshape(b * n, c), Layout(b, 0, n),
                                 _row_mask(mask, h.dtype), self.norm, 0)  # fmt: skip
        return rows.view(b, 1, n, c).permute(0, 3, 1, 2)


def _num_blocks(num_layers: int, strided: int) -> int:
    return max(num_layers, strided + 1)


class MotionEncoder(nn.Module):
    """(B, input_dim, N) -> (B, latent_dim, N / ratio).

    Channels input_dim -> hidden -> ... -> hidden -> latent_dim over `num_layers` blocks (more
    when the ratio needs them); the first log2(ratio) blocks have stride 2.
    """

    def __init__(
        self,
        input_dim: int = 263,
        latent_dim: int = 256,
        hidden_dim: int = 512,
        downsampling_ratio: int = 4,
        num_layers: int = 4,
    ) -> None:
        super().__init__()
        check_int("input_dim", input_dim, 1)
        check_int("latent_dim", latent_dim, 1)
        check_int("hidden_dim", hidden_dim, 1)
        check_power_of_two("downsampling_ratio", downsampling_ratio)
        check_int("num_layers", num_layers, 1)
        self.input_dim = input_dim
        self.downsampling_ratio = downsampling_ratio
        strided = downsampling_ratio.bit_length() - 1
        n = _num_blocks(num_layers, strided)
        channels = [input_dim] + [hidden_dim] * (n - 1) + [latent_dim]
        self.blocks = nn.ModuleList(
            ConvBlock(channels[i], channels[i + 1], stride=2 if i < strided else 1) for i in range(n)
        )

    def forward(self, x: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """x: (B, input_dim, N), N a multiple of the ratio, zero at padded frames; mask (B, N).

        Returns z (B, latent_dim, N / ratio), zero at padded steps, and its mask (B, N / ratio).
        """
        if x.shape[-1] % self.downsampling_ratio == 0 and use_row_layout(x, self.blocks[0].conv.weight):
            return self._forward_rows(x, mask)
        if use_channels_last(x, self.blocks[0].conv.weight):
            return self._forward_channels_last(x, mask)
        return self._forward_blocks(x, mask)

    def _forward_channels_last(self, x: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
        z, mask = self._forward_blocks(to_channels_last(x), mask)
        return z.squeeze(2), mask  # (B, C, n), in memory (B, n, C)

    def _forward_blocks(self, x: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
        for block in self.blocks:
            if mask is not None and block.conv.stride[0] == 2:
                mask = downsample_mask(mask)
            x = block(x, mask)
        return x, mask

    def _forward_rows(self, x: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
        kinds = [STRIDE2 if block.conv.stride[0] == 2 else STRIDE1 for block in self.blocks]
        rows, layout = to_rows(x, IN_PAD[kinds[0]])
        for i, (block, kind) in enumerate(zip(self.blocks, kinds, strict=True)):
            if mask is not None and kind == STRIDE2:
                mask = downsample_mask(mask)
            h, layout = row_conv(rows, layout, block.conv, kind)
            pad = IN_PAD[kinds[i + 1]] if i + 1 < len(kinds) else 0  # the last: (B n, C) dense
            rows, layout = relu_norm_rows(h, layout, _row_mask(mask, h.dtype), block.norm, pad)
        return layout.real(rows).transpose(1, 2), mask


class MotionDecoder(nn.Module):
    """(B, latent_dim, n) -> (B, output_dim, n * ratio).

    log2(ratio) ConvTranspose1d blocks (stride 2) upsample first, stride-1 blocks follow, and a
    final Conv1d to output_dim has no activation.
    """

    def __init__(
        self,
        output_dim: int = 263,
        latent_dim: int = 256,
        hidden_dim: int = 512,
        upsampling_ratio: int = 4,
        num_layers: int = 4,
    ) -> None:
        super().__init__()
        check_int("output_dim", output_dim, 1)
        check_int("latent_dim", latent_dim, 1)
        check_int("hidden_dim", hidden_dim, 1)
        check_power_of_two("upsampling_ratio", upsampling_ratio)
        check_int("num_layers", num_layers, 2)
        self.upsampling_ratio = upsampling_ratio
        strided = upsampling_ratio.bit_length() - 1
        n = _num_blocks(num_layers, strided + 1) - 1  # blocks before the final conv
        channels = [latent_dim] + [hidden_dim] * n
        self.blocks = nn.ModuleList(
            ConvBlock(channels[i], channels[i + 1], transposed=i < strided) for i in range(n)
        )
        self.out = nn.Conv1d(hidden_dim, output_dim, 3, padding=1)

    def forward(self, q: Tensor, mask: Tensor | None = None) -> Tensor:
        """q: (B, latent_dim, n), zero at padded steps; mask: (B, n) bool or None."""
        if use_row_layout(q, self.out.weight):
            return self._forward_rows(q, mask)
        if use_channels_last(q, self.out.weight):
            return self._forward_channels_last(q, mask)
        return self._forward_blocks(q, mask)

    def _forward_channels_last(self, q: Tensor, mask: Tensor | None) -> Tensor:
        return self._forward_blocks(to_channels_last(q), mask)  # (B, C, N), in memory (B, N, C)

    def _forward_blocks(self, q: Tensor, mask: Tensor | None) -> Tensor:
        for block in self.blocks:
            if mask is not None and isinstance(block.conv, nn.ConvTranspose1d):
                mask = upsample_mask(mask)
            q = block(q, mask)
        y = apply_conv(self.out, q)
        y = y.squeeze(2) if y.dim() == 4 else y
        return y if mask is None else y * as_channel_mask(mask, y.dtype)

    def _forward_rows(self, q: Tensor, mask: Tensor | None) -> Tensor:
        kinds = [TRANSPOSED if isinstance(b.conv, nn.ConvTranspose1d) else STRIDE1 for b in self.blocks]
        kinds.append(STRIDE1)  # the output convolution
        rows, layout = to_rows(q, IN_PAD[kinds[0]])
        for i, block in enumerate(self.blocks):
            if mask is not None and kinds[i] == TRANSPOSED:
                mask = upsample_mask(mask)
            h, layout = row_conv(rows, layout, block.conv, kinds[i])
            rows, layout = relu_norm_rows(
                h, layout, _row_mask(mask, h.dtype), block.norm, IN_PAD[kinds[i + 1]]
            )
        y, layout = row_conv(rows, layout, self.out, STRIDE1)
        y = layout.real(y)
        if mask is not None:
            y = y * _row_mask(mask, y.dtype)
        return y.transpose(1, 2)


def _row_mask(mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """(B, n) bool -> (B, n, 1) of `dtype`, for multiplying row-layout (B, n, C) activations."""
    return None if mask is None else mask.unsqueeze(2).to(dtype)
