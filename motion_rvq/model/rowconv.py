"""The encoder's and decoder's blocks on CPU as plain matrix products over frame rows (and when
the networks take that path or the channels-last one instead: `use_row_layout`,
`use_channels_last`).

Where torch.mm is the CPU's fastest GEMM (`cpu_gemm`), torch's convolution (oneDNN) runs these
kernel-3 layers well below its rate, and its backward further still, most of all at the short
sequences after downsampling. Here a sequence batch is held frames-as-rows, channels last, as
one (R, C) matrix: `pad` zero border rows, then each sequence's n real frames followed by `pad`
zero rows, which are the border of both that sequence and the next (R = B (n + pad) + pad).
Tap k of a kernel-3 convolution reads the rows shifted by k - 1, so a layer is three large GEMMs
accumulating into its output (and as many for each gradient), with no unfolded copy:

- stride 1 (input pad >= 1, output the same layout): out[r] = sum_k x[r + k - 1] W_k;
- stride 2 (input pad 2, output pad 1): out[r] = sum_k x[2 r + k - 1] W_k, rows at a stride of 2;
- transposed stride 2 (input pad 1, output pad 2): out[2 s] = x[s] W_1 and
  out[2 s + 1] = x[s] W_2 + x[s + 1] W_0, written at a stride of 2.

A border row of an output holds the products that straddle two sequences; it is zeroed, and the
masked BatchNorm that follows each convolution counts only real frames and writes its zero-bordered
output straight into the layout that the next convolution reads. Each output row costs one GEMM
row, border rows included, so short sequences pay (n + pad) / n of the FLOPs.

The parameters are the blocks' own `nn.Conv1d` / `nn.ConvTranspose1d` / `MaskedBatchNorm1d`
ones: state_dicts are unchanged, and the result equals the (B, C, N) path's up to float32
rounding. `use_row_layout` says when this path runs: eager float32 on the CPU in one process.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from motion_rvq import distributed
from motion_rvq.model.cpu_gemm import engine as gemm_engine

STRIDE1, STRIDE2, TRANSPOSED = "stride1", "stride2", "transposed"
IN_PAD = {STRIDE1: 1, STRIDE2: 2, TRANSPOSED: 1}  # border rows each kind reads
_enabled = True


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within it the networks run as their torch modules everywhere (comparisons, benchmarks, and
    forward hooks on the convolutions, which neither the row layout nor the channels-last path
    calls)."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


def _eager_float32_cpu(x: Tensor, weight: Tensor) -> bool:
    """What both fast CPU paths need: on, eager, float32 (input and weights), CPU, no autocast."""
    return (
        _enabled
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and not _cpu_autocast()
        and not torch.compiler.is_compiling()
    )


def use_row_layout(x: Tensor, weight: Tensor) -> bool:
    """Whether a network call on x runs in the row layout: eager, float32, CPU, no autocast, one
    process (under data parallelism the BatchNorm statistics are pooled by the (B, C, N) path),
    where torch.mm is the faster GEMM (`cpu_gemm.engine()`: where oneDNN is, its convolutions
    beat the row layout)."""
    return _eager_float32_cpu(x, weight) and distributed.world_size() == 1 and gemm_engine() == "blas"


def use_channels_last(x: Tensor, weight: Tensor) -> bool:
    """Whether a network call on x (B, C, N) runs its convolutions as 2-D ones on channels-last
    activations (B, C, 1, N), in memory (B, N, C): frames as rows, as here, but through oneDNN's
    own convolutions. Eager float32 on the CPU where oneDNN is the GEMM engine
    (`cpu_gemm.engine()`): there its channels-last kernels run the seed model's layers faster
    than on (B, C, N) memory, the backward and the 263-channel output layer most of all
    (benchmarks/bench_train.py compares the bare step both ways)."""
    return _eager_float32_cpu(x, weight) and x.dim() == 3 and gemm_engine() == "onednn"


def _cpu_autocast() -> bool:
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4
        return torch.is_autocast_cpu_enabled()


class Layout(NamedTuple):
    """Where the rows of a row-layout (R, C) matrix are: `batch` sequences of n real frames,
    `pad` border rows before each and after the last."""

    batch: int
    pad: int
    n: int

    @property
    def rows(self) -> int:
        return self.batch * (self.n + self.pad) + self.pad

    def after(self, kind: str) -> Layout:
        """The layout of a convolution's output given its input's."""
        if kind == STRIDE1:
            return self
        if kind == STRIDE2:
            return Layout(self.batch, self.pad // 2, self.n // 2)
        return Layout(self.batch, 2 * self.pad, 2 * self.n)

    def real(self, flat: Tensor) -> Tensor:
        """The (B, n, C) view of the real rows of flat (R, C)."""
        body = flat[self.pad : self.rows].view(self.batch, self.n + self.pad, -1)
        return body[:, : self.n]

    def zero_borders_(self, flat: Tensor) -> Tensor:
        flat[: self.pad].zero_()
        flat[self.pad : self.rows].view(self.batch, self.n + self.pad, -1)[:, self.n :].zero_()
        return flat

    def empty(self, channels: int, like: Tensor) -> Tensor:
        """A (R, channels) matrix with zero borders, real rows to be written."""
        return self.zero_borders_(like.new_empty((self.rows, channels)))


def to_rows(x: Tensor, pad: int) -> tuple[Tensor, Layout]:
    """(B, C, N) -> its row layout with `pad` border rows."""
    b, c, n = x.shape
    layout = Layout(b, pad, n)
    flat = layout.empty(c, x)
    layout.real(flat).copy_(x.transpose(1, 2))
    return flat, layout


def _taps(weight: Tensor) -> Tensor:
    """(C_a, C_b, 3) -> (3, C_a, C_b) contiguous: one matrix per tap."""
    return weight.permute(2, 0, 1).contiguous()


def _mm(out: Tensor, a: Tensor, b: Tensor, bias: Tensor | None) -> None:
    if bias is None:
        torch.mm(a, b, out=out)
    else:
        torch.addmm(bias, a, b, out=out)


def _conv_forward(x: Tensor, taps: Tensor, bias: Tensor | None, kind: str) -> Tensor:
    """The convolution of row-layout x (R, C_in) -> (R_out, C_out) (a view of wider rows where
    C_out is not a multiple of 8), borders not yet zeroed.

    taps: (3, C_out, C_in) for a convolution, (3, C_in, C_out) for a transposed one.
    """
    rows = x.shape[0]
    if kind == TRANSPOSED:
        c_out = taps.shape[2]
        out = x.new_empty((2 * rows, c_out))
        even, odd = out.view(rows, 2 * c_out).split(c_out, dim=1)  # rows 2s and 2s + 1
        _mm(even, x, taps[1], bias)
        _mm(odd[:-1], x[:-1], taps[2], bias)
        odd[:-1].addmm_(x[1:], taps[0])
        odd[-1].zero_()
        return out
    c_out = taps.shape[1]
    width = -(-c_out // 8) * 8  # an output row a multiple of 8 wide: a quarter faster at 263
    if width != c_out:
        taps = torch.cat([taps, taps.new_zeros((3, width - c_out, taps.shape[2]))], dim=1)
        bias = None if bias is None else torch.cat([bias, bias.new_zeros(width - c_out)])
    w = taps.transpose(1, 2)  # (3, C_in, width) views
    if kind == STRIDE1:  # out[r] = sum_k x[r + k - 1] w_k, 1 <= r < R - 1
        out = x.new_empty((rows, width))
        dst = out[1:-1]
        src = [x[k : k + rows - 2] for k in range(3)]
        out[0].zero_()
        out[-1].zero_()
    else:  # out[r] = sum_k x[2 r + k - 1] w_k, 1 <= r < R / 2
        out = x.new_empty((rows // 2, width))
        dst = out[1:]
        src = [x[k + 1 :: 2][: rows // 2 - 1] for k in range(3)]
        out[0].zero_()
    _mm(dst, src[0], w[0], bias)
    dst.addmm_(src[1], w[1]).addmm_(src[2], w[2])
    return out[:, :c_out]


def _conv_backward(grad: Tensor, x: Tensor, taps: Tensor, kind: str, need_input: bool):
    """(input gradient in x's layout, borders unspecified, or None; weight gradient as taps) from
    grad, the (R_out, C_out) output gradient with zero borders."""
    rows, c_in = x.shape
    grad_taps = torch.empty_like(taps)
    grad_x = None
    if kind == TRANSPOSED:
        c_out = taps.shape[2]
        even, odd = grad.view(rows, 2 * c_out).split(c_out, dim=1)
        torch.mm(x.t(), even, out=grad_taps[1])
        torch.mm(x.t(), odd, out=grad_taps[2])
        torch.mm(x[1:].t(), odd[:-1], out=grad_taps[0])
        if need_input:
            grad_x = torch.mm(even, taps[1].t())
            grad_x.addmm_(odd, taps[2].t())
            grad_x[1:].addmm_(odd[:-1], taps[0].t())
        return grad_x, grad_taps
    c_out = taps.shape[1]
    if kind == STRIDE1:
        g = grad[1:-1]
        src = [x[k : k + rows - 2] for k in range(3)]
    else:
        g = grad[1:]
        src = [x[k + 1 :: 2][: rows // 2 - 1] for k in range(3)]
    for k in range(3):
        torch.mm(g.t(), src[k], out=grad_taps[k])
    if need_input:
        grad_x = x.new_empty((rows, c_in))
        if kind == STRIDE1:  # x[r + k - 1] fed out[r]
            inner = grad_x[1:-1]
            torch.mm(g, taps[1], out=inner)
            inner[:-1].addmm_(g[1:], taps[0])
            inner[1:].addmm_(g[:-1], taps[2])
            grad_x[0].zero_()
            grad_x[-1].zero_()
        else:  # x[2 r + k - 1] fed out[r], r >= 1: tap 1 to even rows, taps 0 and 2 to odd ones
            even, odd = grad_x.view(rows // 2, 2 * c_in).split(c_in, dim=1)
            even[0].zero_()
            torch.mm(g, taps[1], out=even[1:])
            torch.mm(g, taps[0], out=odd[:-1])
            odd[-1].zero_()
            odd[1:].addmm_(g, taps[2])
    return grad_x, grad_taps


class _RowConv(torch.autograd.Function):
    """A kernel-3 (transposed) convolution from row layout to row layout (zero borders).

    Its output gradient must be zero at the border rows, as the masked BatchNorm's and a slice's
    are (the output's borders are constant zeros)."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, kind: str, layout: Layout):
        taps = _taps(weight)
        ctx.save_for_backward(x, taps)
        ctx.kind = kind
        return layout.after(kind).zero_borders_(_conv_forward(x, taps, bias, kind))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        x, taps = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x, grad_taps = _conv_backward(grad, x, taps, ctx.kind, ctx.needs_input_grad[0])
        grad_w = grad_taps.permute(1, 2, 0).contiguous() if ctx.needs_input_grad[1] else None
        grad_b = grad.sum(dim=0) if ctx.needs_input_grad[2] else None  # borders are zero
        return grad_x, grad_w, grad_b, None, None


def row_conv(x: Tensor, layout: Layout, conv: torch.nn.Module, kind: str) -> tuple[Tensor, Layout]:
    """Apply `conv` (its weight and bias) to row-layout x; returns the output and its layout."""
    return _RowConv.apply(x, conv.weight, conv.bias, kind, layout), layout.after(kind)


def column_sum(x: Tensor) -> Tensor:
    """(B, n, C) -> (C,): the sum over batch and frames (x may be a view of real rows, which
    torch sums over both dimensions at once some 40 times slower)."""
    return x.sum(dim=1).sum(dim=0)


def column_dot(a: Tensor, b: Tensor) -> Tensor:
    """(B, n, C) x (B, n, C) -> (C,): sum over batch and frames of a * b."""
    return column_sum(a * b)  # a product pass and a column sum: faster here than any matmul form


class _ReluNormRows(torch.autograd.Function):
    """ReLU, then BatchNorm over the real frames, of the real rows of a row-layout convolution
    output h; the result goes into a zero-bordered row layout with `out_pad` border rows, and the
    gradient back into h's layout with zero borders.

    With a = relu(h), m the (B, n, 1) mask (or all ones), c = (a - mean) m, invstd and
    s = weight invstd: y = (c s + bias) m, and backward (g = dy m)
    da = s g - (s sum(g) / n) m - (s invstd^2 sum(g c) / n) c, dh = da [h > 0],
    dweight = invstd sum(g c), dbias = sum(g), as `norm._MaskedBatchNorm`.
    """

    @staticmethod
    def forward(ctx, h, m, weight, bias, eps: float, layout: Layout, out_layout: Layout):
        a = torch.relu(layout.real(h))
        if m is not None:
            a.mul_(m)
            count = m.sum()
        else:
            count = torch.tensor(float(layout.batch * layout.n), dtype=a.dtype)
        total = count.clamp_min(1)
        mean = column_sum(a) / total
        # (a - mean) m in one pass: a is already 0 at padded rows, so it is a - m mean
        centred = a - mean if m is None else torch.addcmul(a, m, -mean)
        var = column_dot(centred, centred) / total
        var = torch.where(count > 0, var, torch.ones_like(var))
        invstd = torch.rsqrt(var + eps)
        scale = weight * invstd
        out = out_layout.empty(a.shape[2], a)
        real = out_layout.real(out)
        torch.addcmul(bias, centred, scale, out=real)
        if m is not None:
            real.mul_(m)
        ctx.save_for_backward(a, centred, m, scale, invstd, total)
        ctx.layouts = (layout, out_layout)
        ctx.mark_non_differentiable(mean, var, count)
        return out, mean, var, count

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor, *_):
        a, centred, m, scale, invstd, total = ctx.saved_tensors
        layout, out_layout = ctx.layouts
        g = out_layout.real(grad_out)
        if m is not None:
            g = g * m
        sum_g = column_sum(g)
        sum_gc = column_dot(g, centred)
        grad_h = None
        if ctx.needs_input_grad[0]:
            # the m-weighted shift term is left unmasked: the ReLU's gradient zeroes padded frames (a = 0)
            grad_a = torch.addcmul(-scale * sum_g / total, g, scale)
            grad_a.addcmul_(centred, -scale * invstd.square() * sum_gc / total)
            grad_h = layout.empty(a.shape[2], a)
            torch.ops.aten.threshold_backward.grad_input(grad_a, a, 0.0, grad_input=layout.real(grad_h))
        grad_weight = sum_gc * invstd if ctx.needs_input_grad[2] else None
        grad_bias = sum_g if ctx.needs_input_grad[3] else None
        return grad_h, None, grad_weight, grad_bias, None, None, None


def relu_norm_rows(
    h: Tensor, layout: Layout, m: Tensor | None, norm: torch.nn.Module, out_pad: int
) -> tuple[Tensor, Layout]:
    """ReLU then `norm` (a MaskedBatchNorm1d: batch statistics of the real frames in training,
    running ones in eval) of the real rows of row-layout h, into a row layout with `out_pad`
    borders; returns it and its layout. m: the (B, n, 1) mask of real frames, or None."""
    out_layout = layout._replace(pad=out_pad)
    if norm.training:
        out, mean, var, count = _ReluNormRows.apply(
            h, m, norm.weight, norm.bias, norm.eps, layout, out_layout
        )
        norm._update_running_stats(mean, var, count)
        return out, out_layout
    scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
    y = torch.addcmul(norm.bias - norm.running_mean * scale, torch.relu(layout.real(h)), scale)
    if m is not None:
        y = y * m
    out = out_layout.empty(y.shape[2], y)
    out_layout.real(out).copy_(y)
    return out, out_layout
