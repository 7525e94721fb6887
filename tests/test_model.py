"""The RVQ-VAE through its public API: shapes, gradients, codebook behaviour, padding, tokens."""

import copy
import itertools
from collections.abc import Callable

import numpy as np
import pytest
import torch

from motion_rvq import RVQVAE, compute_rvq_loss


def small_model(**kw) -> RVQVAE:
    args = dict(input_dim=12, output_dim=12, latent_dim=16, num_embeddings=32, hidden_dim=32)
    args.update(kw)
    return RVQVAE(**args)


def codebook_state(model: RVQVAE) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.quantizer.state_dict().items()}


@pytest.fixture
def train_briefly(wave_motion) -> Callable[..., None]:
    """train_briefly(model, steps=40, seed=0): AdamW steps on wave motion."""

    def train(model: RVQVAE, steps: int = 40, seed: int = 0) -> None:
        opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
        model.train()
        for i in range(steps):
            x = wave_motion(16, model.input_dim, 32, seed=seed + i)
            recon, _, commit = model(x)
            loss, _ = compute_rvq_loss(recon, x, commit)
            opt.zero_grad()
            loss.backward()
            opt.step()

    return train


@pytest.mark.parametrize("frames", [64, 50, 196])
def test_outputs_have_the_contract_shapes_and_dtypes(frames):
    model = RVQVAE(input_dim=263, output_dim=263)
    x = torch.randn(3, 263, frames)
    model.train()
    recon, tokens, commit = model(x)
    n = -(-frames // 4)
    assert recon.shape == x.shape and recon.dtype == torch.float32
    assert commit.dim() == 0 and commit.dtype == torch.float32 and commit.item() >= 0
    assert 1 <= len(tokens) <= 6
    assert all(t.shape == (3, n) and t.dtype == torch.long for t in tokens)
    model.eval()
    tokens = model.encode_to_tokens(x)
    assert len(tokens) == 6
    for t in tokens:
        assert t.shape == (3, n) and t.dtype == torch.long
        assert int(t.min()) >= 0 and int(t.max()) < 512
    assert model.decode_from_tokens(tokens).shape == (3, 263, n * 4)


@pytest.mark.parametrize("dropout", [0.0, 1.0])
def test_encoder_gradient_equals_decoder_input_gradient(dropout, smooth_motion):
    model = small_model(quantization_dropout=dropout)
    model.train()
    seen = {}

    def hook(module, args, output):
        args[0].retain_grad()
        output[0].retain_grad()
        seen["z"], seen["q"], seen["active"] = args[0], output[0], len(output[1])

    model.quantizer.register_forward_hook(hook)
    actives = set()
    for step in range(12):
        model.zero_grad()
        recon, _, _commit = model(smooth_motion(4, 12, 32, seed=step))
        recon.pow(2).mean().backward()  # reconstruction only: the commitment term adds its own gradient
        torch.testing.assert_close(seen["z"].grad, seen["q"].grad, rtol=0, atol=0)
        actives.add(seen["active"])
    if dropout == 0:
        assert actives == {6}
    else:
        assert len(actives) > 1


def test_commitment_gradient_matches_autograd_reference(smooth_motion):
    model = small_model(quantization_dropout=0.0)
    model.train()
    model(smooth_motion(4, 12, 32))  # initialise the codebooks
    model.eval()
    z = torch.randn(4, 16, 8, requires_grad=True)
    _q, tokens, commit = model.quantizer(z)
    commit.backward()
    # reference: sum over layers of mean((r_l - sg(code_l))^2) with autograd
    r, ref = z, 0.0
    for layer, idx in zip(model.quantizer.layers, tokens, strict=True):
        code = layer.codebook[idx].permute(0, 2, 1)
        ref = ref + (r - code.detach()).pow(2).mean()
        r = r - code.detach()
    z_ref = z.detach().clone().requires_grad_(True)
    r, ref2 = z_ref, 0.0
    for layer, idx in zip(model.quantizer.layers, tokens, strict=True):
        code = layer.codebook[idx].permute(0, 2, 1)
        ref2 = ref2 + (r - code).pow(2).mean()
        r = r - code
    ref2.backward()
    torch.testing.assert_close(commit, ref.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(z.grad, z_ref.grad, rtol=1e-4, atol=1e-7)


def test_training_moves_codebooks_and_eval_does_not(smooth_motion):
    model = small_model()
    model.train()
    model(smooth_motion(8, 12, 32, seed=1))
    before = codebook_state(model)
    model(smooth_motion(8, 12, 32, seed=2))
    after_train = codebook_state(model)
    assert any(not torch.equal(before[k], after_train[k]) for k in before)
    model.eval()
    x = smooth_motion(8, 12, 32, seed=3)
    first = model(x)[0]
    second = model(x)[0]
    after_eval = codebook_state(model)
    assert all(torch.equal(after_train[k], after_eval[k]) for k in after_train)
    assert torch.equal(first, second)


def test_tokens_decode_to_the_eval_reconstruction_and_prefixes_decode(smooth_motion, train_briefly):
    model = small_model()
    train_briefly(model, steps=5)
    model.eval()
    x = smooth_motion(3, 12, 48, seed=99)
    recon = model(x)[0]
    tokens = model.encode_to_tokens(x)
    torch.testing.assert_close(model.decode_from_tokens(tokens), recon, rtol=0, atol=1e-5)
    for k in range(1, 7):
        assert model.decode_from_tokens(tokens[:k]).shape == recon.shape
        assert [t.tolist() for t in model.encode_to_tokens(x, num_layers=k)] == [
            t.tolist() for t in tokens[:k]
        ]


def test_error_falls_as_layers_are_added_after_training(wave_motion, train_briefly):
    model = small_model(quantization_dropout=0.5)
    train_briefly(model, steps=80)
    model.eval()
    x = wave_motion(16, 12, 32, seed=1234)
    tokens = model.encode_to_tokens(x)
    errors = [float((model.decode_from_tokens(tokens[:k]) - x).pow(2).mean()) for k in range(1, 7)]
    assert errors[-1] < 0.8 * errors[0], errors
    assert all(b <= a * 1.03 for a, b in itertools.pairwise(errors)), errors


@pytest.mark.parametrize("frames", [64, 50])
def test_padding_does_not_change_real_frames_in_eval(frames, smooth_motion, train_briefly):
    model = small_model()
    train_briefly(model, steps=3)
    model.eval()
    a = smooth_motion(1, 12, frames, seed=5)
    b = smooth_motion(1, 12, 37, seed=6)
    batch = torch.full((2, 12, frames + 7), 123.0)  # garbage, not zeros, in the padding
    batch[0, :, :frames] = a[0]
    batch[1, :, :37] = b[0]
    mask = torch.zeros(2, frames + 7, dtype=torch.bool)
    mask[0, :frames] = True
    mask[1, :37] = True
    with torch.no_grad():
        out, _tokens, _ = model(batch, mask=mask)
    torch.testing.assert_close(out[0, :, :frames], model(a)[0][0], rtol=0, atol=1e-5)
    torch.testing.assert_close(out[1, :, :37], model(b)[0][0], rtol=0, atol=1e-5)
    assert float(out[~mask.unsqueeze(1).expand_as(out)].abs().max()) == 0.0
    padded_tokens = model.encode_to_tokens(batch, mask=mask)
    assert all(int(t[1, -(-37 // 4) :].max()) == -1 for t in padded_tokens)
    assert [t[1, : -(-37 // 4)].tolist() for t in padded_tokens] == [
        t[0].tolist() for t in model.encode_to_tokens(b)
    ]


def test_padded_values_change_no_loss_term_and_no_codebook_statistic(smooth_motion):
    x = smooth_motion(3, 12, 40, seed=7)
    mask = torch.ones(3, 40, dtype=torch.bool)
    mask[1, 25:] = False
    mask[2, 9:] = False
    results = []
    for garbage in (0.0, 1e3):
        torch.manual_seed(11)
        model = small_model(quantization_dropout=0.0)
        model.train()
        xb = x.clone()
        xb[~mask.unsqueeze(1).expand_as(xb)] = garbage
        parts_seen = []
        for _ in range(3):
            recon, _, commit, quantizer_stats = model.reconstruct(xb, mask=mask)
            recon = recon + (~mask).unsqueeze(1) * garbage  # garbage in the prediction's padding too
            _, parts = compute_rvq_loss(recon, xb, commit, mask=mask)
            parts_seen.append(parts)
        stats = [c.clone() for c in quantizer_stats.counts]
        results.append(
            (codebook_state(model), {k: v for k, v in model.state_dict().items()}, parts_seen, stats)
        )
    (cb0, sd0, parts0, st0), (cb1, sd1, parts1, st1) = results
    for k in cb0:
        torch.testing.assert_close(cb0[k].float(), cb1[k].float(), rtol=0, atol=1e-5)
    for k in sd0:  # BatchNorm running statistics too
        torch.testing.assert_close(sd0[k].float(), sd1[k].float(), rtol=0, atol=1e-4)
    for p0, p1 in zip(parts0, parts1, strict=True):
        for k in ("rec", "global", "vel", "commit", "loss"):
            torch.testing.assert_close(p0[k], p1[k], rtol=1e-5, atol=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(st0, st1, strict=True))
    real_steps = int(mask[:, ::4].sum())
    assert all(int(c.sum()) == real_steps for c in st0)


def test_quantization_dropout_draws_every_depth_in_training_only():
    always = small_model(quantization_dropout=1.0)
    always.train()
    seen = {len(always(torch.randn(2, 12, 16))[1]) for _ in range(80)}
    assert seen == set(range(1, 7))
    never = small_model(quantization_dropout=0.0)
    never.train()
    assert {len(never(torch.randn(2, 12, 16))[1]) for _ in range(10)} == {6}
    always.eval()
    assert {len(always(torch.randn(2, 12, 16))[1]) for _ in range(10)} == {6}


def test_state_dict_round_trip_gives_an_identical_model_and_next_step(smooth_motion, train_briefly):
    model = small_model()
    train_briefly(model, steps=3)
    clone = small_model()
    clone.load_state_dict(model.state_dict())
    for k, v in model.state_dict().items():
        assert torch.equal(v, clone.state_dict()[k]), k
    x = smooth_motion(4, 12, 32, seed=8)
    model.eval()
    clone.eval()
    assert torch.equal(model(x)[0], clone(x)[0])
    model.train()
    clone.train()
    torch.manual_seed(5)
    a = model(x)
    torch.manual_seed(5)
    b = clone(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2])
    for k, v in model.state_dict().items():
        assert torch.equal(v, clone.state_dict()[k]), k


def test_state_dict_carries_the_initialised_flag():
    model = small_model()
    keys = set(model.quantizer.state_dict())
    for i in range(6):
        assert {f"layers.{i}.{b}" for b in ("codebook", "cluster_size", "embed_sum", "initialized")} <= keys
    model.train()
    model(torch.randn(4, 12, 32))
    fresh = small_model()
    fresh.load_state_dict(model.state_dict())
    assert bool(fresh.quantizer.layers[0].initialized)


def test_quantizer_runs_in_float32_under_autocast():
    model = small_model()
    model.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        z = torch.randn(2, 16, 8, dtype=torch.bfloat16)
        q, _, commit = model.quantizer(z)
        recon, _, commit2 = model(torch.randn(2, 12, 32))
    assert q.dtype == torch.float32 and commit.dtype == torch.float32 and commit2.dtype == torch.float32
    assert all(layer.codebook.dtype == torch.float32 for layer in model.quantizer.layers)
    assert torch.isfinite(recon.float()).all()


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda m: m(torch.randn(2, 11, 16)), ["motion", "(2, 11, 16)", "input_dim=12"]),
        (lambda m: m(torch.randn(12, 16)), ["motion", "(12, 16)", "3 dims"]),
        (lambda m: m(torch.randn(2, 12, 0)), ["motion", "(2, 12, 0)", ">= 1 frame"]),
        (
            lambda m: m(torch.randn(2, 12, 16), mask=torch.ones(2, 15, dtype=torch.bool)),
            ["mask", "(2, 15)", "(2, 16)"],
        ),
        (lambda m: m(torch.randn(2, 12, 16), mask=torch.ones(2, 16)), ["mask", "float32", "torch.bool"]),
        (lambda m: small_model(num_quantizers=0), ["num_quantizers=0", ">= 1"]),
        (lambda m: small_model(num_embeddings=1), ["num_embeddings=1", ">= 2"]),
        (lambda m: small_model(downsampling_ratio=3), ["downsampling_ratio=3", "power of two"]),
        (lambda m: small_model(downsampling_ratio=0), ["downsampling_ratio=0"]),
        (lambda m: small_model(decay=1.0), ["decay=1.0", "[0.0, 1.0)"]),
        (lambda m: small_model(quantization_dropout=1.5), ["quantization_dropout=1.5"]),
        (
            lambda m: m.decode_from_tokens([torch.full((1, 4), 40)]),
            ["[0, 32)", "layer 0 has 40 at sequence 0, step 0"],
        ),
        (
            lambda m: m.decode_from_tokens([torch.full((1, 4), 1.5)]),
            ["tokens[0]", "torch.float32", "integer"],
        ),
        (lambda m: m.decode_from_tokens([torch.zeros(1, 0, dtype=torch.long)]), ["tokens[0]", "(1, 0)"]),
        (lambda m: m.encode_to_tokens(torch.randn(1, 12, 16), num_layers=0), ["num_layers=0", ">= 1"]),
        (lambda m: m.encode_to_tokens(torch.randn(1, 12, 16), num_layers=-1), ["num_layers=-1"]),
        (lambda m: m.encode_to_tokens(torch.randn(1, 12, 16), num_layers=7), ["num_layers=7", "at most"]),
        (lambda m: m.quantizer(torch.randn(2, 15, 4)), ["z", "(2, 15, 4)", "latent_dim=16"]),
        (lambda m: m.quantizer(np.zeros((2, 16, 4))), ["z", "torch.Tensor", "ndarray"]),
        (lambda m: m(np.zeros((2, 12, 16), dtype=np.float32)), ["motion", "torch.Tensor", "ndarray"]),
        (
            lambda m: m.reconstruct(torch.randn(2, 12, 16), num_active=0),
            ["num_active=0", "1..num_quantizers=6"],
        ),
        (
            lambda m: m.reconstruct(torch.randn(2, 12, 16), num_active=7),
            ["num_active=7", "1..num_quantizers=6"],
        ),
        (lambda m: m.reconstruct(torch.randn(2, 12, 16), num_active=-1), ["num_active=-1"]),
        (lambda m: m.reconstruct(torch.randn(2, 12, 16), num_active=True), ["num_active=True"]),
        (lambda m: m.train()(torch.randn(1, 12, 4)), ["(1, 12, 4)", "one latent step", "at least two"]),
        (lambda m: m.train()(torch.randn(1, 12, 3)), ["(1, 12, 3)", "one latent step"]),
        (
            lambda m: compute_rvq_loss(*[torch.zeros(1, 12, 4)] * 2, torch.zeros(()), global_weight=-1),
            ["global_weight=-1"],
        ),
        (
            lambda m: compute_rvq_loss(*[torch.zeros(1, 12, 4)] * 2, torch.zeros(()), vel_weight="2"),
            ["vel_weight='2'"],
        ),
        (
            lambda m: compute_rvq_loss(*[torch.zeros(1, 12, 4)] * 2, torch.ones(3)),
            ["commit", "scalar", "(3,)"],
        ),
    ],
)
def test_bad_input_raises_a_value_error_naming_the_problem(make, words):
    model = small_model()
    with pytest.raises(ValueError) as info:
        make(model)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_an_integer_mask_zeroes_padding_as_the_bool_mask_does():
    """An integer mask was turned into bool for the networks but multiplied into the output as it
    was: a mask of 2s doubled the reconstruction, one of -1s flipped its sign."""
    model = small_model().eval()
    x = torch.randn(2, 12, 12)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 6:] = False
    expected = model(x, mask)[0]
    for other in (mask.to(torch.uint8) * 2, -mask.long(), mask.int() * 255):
        torch.testing.assert_close(model(x, other)[0], expected, rtol=0, atol=0)


def test_a_double_model_trains_and_decodes_in_float64_and_other_inputs_are_cast():
    """model.double() failed in the quantizer (float32 residuals against float64 codebooks); a
    float64 motion into a float32 model failed in the first convolution."""
    torch.manual_seed(0)
    double = small_model().double()
    x = torch.randn(2, 12, 16, dtype=torch.float64)
    recon, _, commit = double(x)
    (recon.square().mean() + commit).backward()
    assert (
        recon.dtype == commit.dtype == torch.float64
        and double.quantizer.layers[0].codebook.dtype == torch.float64
    )
    double.eval()
    assert double.decode_from_tokens(double.encode_to_tokens(x)).dtype == torch.float64
    model = small_model().eval()
    for dtype in (torch.float64, torch.float16, torch.bfloat16):
        out = model(x.to(dtype))[0]
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, model(x.to(dtype).float())[0], rtol=0, atol=0)


def test_tokens_of_any_integer_dtype_decode_alike():
    """int16 is what motion-rvq-tokenize writes: it decodes as the int64 tokens it came from."""
    model = small_model().eval()
    tokens = model.encode_to_tokens(torch.randn(2, 12, 16))
    expected = model.decode_from_tokens(tokens)
    for dtype in (torch.int16, torch.int32, torch.uint8):
        assert torch.equal(model.decode_from_tokens([t.to(dtype) for t in tokens]), expected), dtype


@pytest.mark.parametrize("ratio", [1, 2, 8])
def test_any_power_of_two_ratio_downsamples_by_that_ratio(ratio):
    model = small_model(downsampling_ratio=ratio)
    strided = [m for m in model.encoder.modules() if isinstance(m, torch.nn.Conv1d) and m.stride[0] == 2]
    assert len(strided) == ratio.bit_length() - 1
    x = torch.randn(2, 12, 37)
    recon, tokens, _ = model(x)
    assert recon.shape == x.shape and tokens[0].shape == (2, -(-37 // ratio))


def test_masked_batch_norm_closed_form_backward_equals_autograd_through_the_moments():
    from motion_rvq.model.norm import MaskedBatchNorm1d, masked_moments

    torch.manual_seed(0)
    bn = MaskedBatchNorm1d(16)
    bn.weight.data.uniform_(0.5, 1.5)
    bn.bias.data.normal_()
    bn.train()
    x = torch.randn(5, 16, 12, requires_grad=True)
    mask = torch.ones(5, 12, dtype=torch.bool)
    mask[1, 7:] = False
    mask[3, 2:] = False
    grad = torch.randn(5, 16, 12)
    bn(x, mask).backward(grad)
    ref_x = x.detach().clone().requires_grad_(True)
    w = bn.weight.detach().clone().requires_grad_(True)
    b = bn.bias.detach().clone().requires_grad_(True)
    m = mask.unsqueeze(1).float()
    mean, var, _ = masked_moments(ref_x, m)
    scale = w * torch.rsqrt(var + bn.eps)
    y = torch.addcmul((b - mean * scale)[None, :, None], ref_x, scale[None, :, None]) * m
    y.backward(grad)
    torch.testing.assert_close(bn(x.detach(), mask), y.detach(), rtol=1e-5, atol=1e-5)
    for got, want in ((x.grad, ref_x.grad), (bn.weight.grad, w.grad), (bn.bias.grad, b.grad)):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_the_optimizer_is_adamw_fused_where_torch_has_it_and_steps_as_the_loop_does():
    from motion_rvq.training.module import adamw

    torch.manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(7, 5)), torch.nn.Parameter(torch.randn(3))]
    reference = [torch.nn.Parameter(p.detach().clone()) for p in params]
    fused = adamw(params, lr=1e-2, betas=(0.9, 0.99), weight_decay=0.01)
    loop = torch.optim.AdamW(reference, lr=1e-2, betas=(0.9, 0.99), weight_decay=0.01, foreach=False)
    assert fused.defaults.get("fused") is True  # torch >= 2.4 has it on the CPU
    for step in range(5):
        for p, q in zip(params, reference, strict=True):
            p.grad = torch.full_like(p, 0.1 * (step + 1)) + p.detach()
            q.grad = p.grad.clone()
        fused.step()
        loop.step()
    for p, q in zip(params, reference, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_freed_activation_memory_is_kept_for_the_next_step_on_linux():
    """After keep_freed_memory (motion-rvq-train calls it), freeing and again allocating the same
    8 MB tensor costs no page faults: the block is reused, not returned to the system."""
    import resource
    import sys

    from motion_rvq.training.fit import keep_freed_memory

    if sys.platform != "linux":
        pytest.skip("glibc's malloc only")
    assert keep_freed_memory()
    torch.ones(2 << 20)  # once, to grow the heap
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        torch.ones(2 << 20)  # 8 MB, freed at once
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 20 * 2048 // 10, faults  # without it: every page of every allocation, 40,960


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("train", [True, False])
def test_masked_batch_norm_on_channels_last_activations_equals_it_on_b_c_n_ones(masked, train):
    from motion_rvq.model.norm import MaskedBatchNorm1d

    torch.manual_seed(0)
    bn = MaskedBatchNorm1d(16).double()
    bn.weight.data.uniform_(0.5, 1.5)
    bn.bias.data.normal_()
    bn.running_var.uniform_(0.5, 2.0)
    bn.train(train)
    x = torch.randn(5, 16, 12, dtype=torch.float64)
    mask = None
    if masked:
        mask = torch.ones(5, 12, dtype=torch.bool)
        mask[1, 7:] = False
    grad = torch.randn(5, 16, 12, dtype=torch.float64)
    results = []
    for channels_last in (False, True):
        b = copy.deepcopy(bn)
        xx = x.clone().requires_grad_(True)
        inp = xx.unsqueeze(2).contiguous(memory_format=torch.channels_last) if channels_last else xx
        y = b(inp, mask)
        y = y.squeeze(2) if channels_last else y
        y.backward(grad)
        results.append((y.detach(), xx.grad, b.weight.grad, b.bias.grad, b.running_mean, b.running_var))
    for got, want in zip(*results, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
