"""The CPU layouts (motion_rvq/model/rowconv.py): every block kind of the row layout, and both
networks whole in the row layout and channels-last, give the torch modules' values and gradients,
and the networks take each exactly where they should."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from motion_rvq import RVQVAE
from motion_rvq.model import cpu_gemm, rowconv
from motion_rvq.model.norm import MaskedBatchNorm1d

F64 = torch.float64


def close(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-10) -> bool:
    return bool((a - b).abs().max() <= tol * b.abs().max().clamp_min(1e-30))


def conv_of(kind: str) -> nn.Module:
    if kind == rowconv.STRIDE1:
        return nn.Conv1d(5, 7, 3, padding=1)
    if kind == rowconv.STRIDE2:
        return nn.Conv1d(5, 7, 3, stride=2, padding=1)
    return nn.ConvTranspose1d(5, 7, 3, stride=2, padding=1, output_padding=1)


@pytest.mark.parametrize("kind", [rowconv.STRIDE1, rowconv.STRIDE2, rowconv.TRANSPOSED])
@pytest.mark.parametrize("out_pad", [0, 1, 2])
@pytest.mark.parametrize("masked", [False, True])
def test_each_block_kind_gives_the_torch_modules_values_and_gradients(kind, out_pad, masked):
    torch.manual_seed(0)
    conv = conv_of(kind).to(F64)
    norm = MaskedBatchNorm1d(7).to(F64)
    norm.weight.data.uniform_(0.5, 1.5)
    norm.bias.data.normal_()
    x = torch.randn(3, 5, 8, dtype=F64, requires_grad=True)
    pad = rowconv.IN_PAD[kind]
    n_out = rowconv.Layout(3, pad, 8).after(kind).n
    mask = None
    if masked:
        mask = torch.ones(3, n_out, dtype=torch.bool)
        mask[1, n_out // 2 :] = False
    reference = copy.deepcopy(norm)
    y = reference(torch.relu(conv(x)), mask)
    grad_y = torch.randn_like(y)
    expected = torch.autograd.grad(y, [x, conv.weight, conv.bias, reference.weight, reference.bias], grad_y)

    rows, layout = rowconv.to_rows(x, pad)
    assert layout == (3, pad, 8) and rows.shape == (3 * (8 + pad) + pad, 5)
    h, h_layout = rowconv.row_conv(rows, layout, conv, kind)
    assert h_layout.n == n_out and h.shape == (h_layout.rows, 7)
    assert not h_layout.zero_borders_(h.clone()).sub(h).any()  # its borders are zero
    m = None if mask is None else mask.unsqueeze(2).to(F64)
    out, out_layout = rowconv.relu_norm_rows(h, h_layout, m, norm, out_pad)
    assert out_layout == (3, out_pad, n_out) and out.shape == (out_layout.rows, 7)
    assert not out_layout.zero_borders_(out.clone()).sub(out).any()
    real = out_layout.real(out)
    assert close(real.transpose(1, 2), y)
    grad_out = torch.randn_like(out)  # whatever reaches the borders must not matter
    out_layout.real(grad_out).copy_(grad_y.transpose(1, 2))
    got = torch.autograd.grad(out, [x, conv.weight, conv.bias, norm.weight, norm.bias], grad_out)
    for name, g, e in zip(
        ["input", "weight", "bias", "norm weight", "norm bias"], got, expected, strict=True
    ):
        assert close(g, e), name
    for buffer in ("running_mean", "running_var", "num_batches_tracked"):
        assert torch.equal(getattr(norm, buffer), getattr(reference, buffer)) or close(
            getattr(norm, buffer), getattr(reference, buffer)
        ), buffer


@pytest.mark.parametrize("ratio", [1, 2, 4, 8])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("path", ["rows", "channels_last"])
def test_both_networks_whole_equal_the_torch_modules(ratio, masked, train, path):
    torch.manual_seed(ratio)
    model = RVQVAE(input_dim=12, output_dim=12, latent_dim=8, hidden_dim=16, downsampling_ratio=ratio).to(F64)
    model.train(train)
    x = torch.randn(3, 12, 40, dtype=F64)
    mask = None
    if masked:
        mask = torch.ones(3, 40, dtype=torch.bool)
        mask[0, 17:] = False
        x = x * mask[:, None]
    results = []
    for fast in (True, False):
        m = copy.deepcopy(model)
        xx = x.clone().requires_grad_(True)
        if fast:  # called directly: the dispatch takes float32 only
            z, zmask = getattr(m.encoder, f"_forward_{path}")(xx, mask)
            y = getattr(m.decoder, f"_forward_{path}")(z, zmask)
        else:
            with rowconv.disabled():
                z, zmask = m.encoder(xx, mask)
                y = m.decoder(z, zmask)
        weights = torch.linspace(-1, 1, y.numel(), dtype=F64).view_as(y)
        (y * weights).sum().backward()
        grads = {k: p.grad for k, p in m.named_parameters()}
        results.append((z.detach(), zmask, y.detach(), xx.grad, grads, dict(m.named_buffers())))
    (z1, m1, y1, gx1, g1, b1), (z2, m2, y2, gx2, g2, b2) = results
    assert (mask is None and m1 is None and m2 is None) or (
        torch.equal(m1, m2) and torch.equal(m1, mask[:, ::ratio])
    )
    assert z1.shape == z2.shape and close(z1, z2) and close(y1, y2) and close(gx1, gx2)
    for k in g2:
        assert close(g1[k], g2[k]), k
    for k in b2:
        assert close(b1[k].double(), b2[k].double()), k


@pytest.fixture(params=["blas", "onednn"])
def either_engine(request):
    """Each CPU GEMM engine in turn, and so each fast path: the row layout, channels-last."""
    if request.param == "onednn" and not cpu_gemm.onednn_available():
        pytest.skip("this torch has no oneDNN")
    with cpu_gemm.using(request.param):
        yield request.param


def test_the_networks_take_a_fast_cpu_path_only_eager_in_float32_on_the_cpu(either_engine):
    torch.manual_seed(0)
    model = RVQVAE(input_dim=12, output_dim=12, latent_dim=8, hidden_dim=16)
    calls = []
    model.encoder.blocks[0].conv.register_forward_hook(lambda *_: calls.append(1))
    x = torch.randn(2, 12, 16)
    model(x)
    assert calls == []  # the row layout (blas) or channels-last (onednn): the module is not called
    with rowconv.disabled():
        model(x)
    assert len(calls) == 1
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model(x)
    assert len(calls) == 2
    model.encoder.double()(x.double())
    assert len(calls) == 3
    model.encoder.float()
    if either_engine == "blas":
        odd = torch.randn(2, 12, 18)  # not a multiple of the ratio: RVQVAE pads it, then the row layout
        model(odd)
        assert len(calls) == 3
        model.encoder(odd)  # the encoder alone, on a length it cannot halve twice: the modules
        assert len(calls) == 4


@pytest.mark.parametrize("masked", [False, True])
def test_in_float32_both_networks_give_the_torch_modules_values(masked, either_engine):
    """The dispatched path at the seed's sizes, in training mode. Values only: a float32 gradient
    can differ from another float32 gradient wherever a pre-ReLU value within rounding of zero
    takes the other side (either path's error against float64 is then large); the gradients are
    compared in float64 above."""
    torch.manual_seed(0)
    model = RVQVAE(input_dim=263, output_dim=263)
    x = torch.randn(8, 263, 32)
    mask = None
    if masked:
        mask = torch.ones(8, 32, dtype=torch.bool)
        mask[2, 13:] = False
        x = x * mask[:, None]
    rows, torch_modules = copy.deepcopy(model), copy.deepcopy(model)
    z, zmask = rows.encoder(x, mask)
    y = rows.decoder(z, zmask)
    with rowconv.disabled():
        z_ref, _ = torch_modules.encoder(x, mask)
        y_ref = torch_modules.decoder(z, zmask)
    torch.testing.assert_close(z, z_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(y, y_ref, rtol=1e-4, atol=1e-5)
    for (name, a), b in zip(rows.named_buffers(), torch_modules.buffers(), strict=True):
        torch.testing.assert_close(a.double(), b.double(), rtol=1e-4, atol=1e-6, msg=name)
