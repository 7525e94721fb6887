"""The EMA codebook and the residual stack: update rule, initialisation, restarts, statistics."""

import torch

from motion_rvq import ResidualVectorQuantizer, VectorQuantizer
from motion_rvq.model.quantizer import code_perplexity, code_usage, laplace_smoothing


def as_steps(x: torch.Tensor) -> torch.Tensor:
    """(M, d) -> (1, d, M): M vectors as one sequence of latent steps."""
    return x.t().unsqueeze(0).contiguous()


def set_codebook(vq: VectorQuantizer, codes: torch.Tensor) -> None:
    vq.codebook.copy_(codes)
    vq.embed_sum.copy_(codes)
    vq.cluster_size.fill_(1.0)
    vq.initialized.fill_(True)


def test_first_training_batch_initialises_the_codebook_from_its_vectors():
    decay = 0.5
    vq = VectorQuantizer(dim=4, num_embeddings=8, decay=decay, dead_code_threshold=0.0)
    x = torch.randn(32, 4)
    z = torch.cat([as_steps(x), torch.full((1, 4, 5), 1000.0)], dim=2)  # 5 padded steps after the 32
    mask = torch.arange(37).lt(32).unsqueeze(0)
    vq.eval()
    vq(z, mask)  # eval never initialises
    assert not bool(vq.initialized)
    vq.train()
    q, idx, _ = vq(z, mask)
    assert bool(vq.initialized)
    idx = idx[0, :32]
    # the forward returns the codes of the codebook it assigned with: the one just drawn
    codes = q[0, :, :32].t()
    # undo the EMA step of this forward (decay 0.5, exact in float32): the codebook it started from
    sums = torch.zeros(8, 4).index_add_(0, idx, x)
    counts = torch.bincount(idx, minlength=8).float()
    torch.testing.assert_close(vq.cluster_size, decay * 1.0 + (1 - decay) * counts)  # unit counts at init
    drawn = (vq.embed_sum - (1 - decay) * sums) / decay
    for row in drawn:  # every code is one of this batch's real vectors, none a padded one
        assert float((x - row).abs().sum(1).min()) < 1e-5
    torch.testing.assert_close(codes, drawn[idx], rtol=0, atol=1e-5)
    assert torch.equal(idx, ((x[:, None] - drawn[None]) ** 2).sum(-1).argmin(1))
    # the next training batch updates the EMA statistics; it does not draw the codebook again
    size, embed_sum = vq.cluster_size.clone(), vq.embed_sum.clone()
    x2 = torch.randn(32, 4) + 50.0
    _, idx2, _ = vq(as_steps(x2))
    counts2 = torch.bincount(idx2[0], minlength=8).float()
    torch.testing.assert_close(vq.cluster_size, decay * size + (1 - decay) * counts2)
    sums2 = torch.zeros(8, 4).index_add_(0, idx2[0], x2)
    torch.testing.assert_close(vq.embed_sum, decay * embed_sum + (1 - decay) * sums2)


def test_ema_update_follows_decay_and_laplace_smoothing():
    vq = VectorQuantizer(dim=3, num_embeddings=4, decay=0.9, eps=1e-5, dead_code_threshold=0.0)
    set_codebook(vq, torch.eye(4, 3) * 10)
    vq.train()
    x = torch.tensor([[10.0, 0, 0], [9.0, 1, 0], [0, 10.0, 0], [0, 0, 11.0]])
    size0, sum0 = vq.cluster_size.clone(), vq.embed_sum.clone()
    q, idx, commit = vq(as_steps(x))
    assert idx.tolist() == [[0, 0, 1, 2]]
    counts = torch.tensor([2.0, 1, 1, 0])
    sums = torch.stack([x[0] + x[1], x[2], x[3], torch.zeros(3)])
    size = 0.9 * size0 + 0.1 * counts
    embed_sum = 0.9 * sum0 + 0.1 * sums
    torch.testing.assert_close(vq.cluster_size, size)
    torch.testing.assert_close(vq.embed_sum, embed_sum)
    torch.testing.assert_close(vq.codebook, embed_sum / laplace_smoothing(size, 1e-5)[:, None])
    # the returned code and the commitment loss use the codebook from before the update
    torch.testing.assert_close(q[0].t(), torch.eye(4, 3)[[0, 0, 1, 2]] * 10)
    torch.testing.assert_close(commit, ((x - torch.eye(4, 3)[[0, 0, 1, 2]] * 10) ** 2).mean())


def test_codes_whose_ema_count_falls_below_the_threshold_restart_from_current_inputs():
    vq = VectorQuantizer(dim=2, num_embeddings=4, decay=0.5, dead_code_threshold=0.9)
    set_codebook(vq, torch.tensor([[0.0, 0], [100, 100], [200, 200], [300, 300]]))
    vq.train()
    x = torch.randn(64, 2) * 0.1  # everything lands on code 0
    _, idx, _ = vq(as_steps(x))
    assert set(idx.flatten().tolist()) == {0}
    assert int(vq.num_dead_codes()) == 0  # restarted at once
    assert int(vq.cluster_size[1:].lt(0.9).sum()) == 0
    for code in vq.codebook[1:]:
        assert (x - code).abs().sum(1).min() < 1e-6  # each restarted code is one of the inputs


def test_a_collapsed_codebook_recovers_high_usage_within_a_few_steps():
    torch.manual_seed(0)
    rvq = ResidualVectorQuantizer(dim=8, num_quantizers=2, num_embeddings=64, quantization_dropout=0.0)
    rvq.train()
    data = lambda: torch.randn(8, 8, 64)  # noqa: E731
    rvq(data())
    collapsed = torch.full((64, 8), 50.0)
    collapsed[0] = 0.0
    for layer in rvq.layers:  # collapse: one code at the data, every other code far away
        set_codebook(layer, collapsed)
    rvq.eval()
    assert [float(u) for u in rvq.quantize(data()).stats.usage()] == [1 / 64, 1 / 64]
    rvq.train()
    for _ in range(3):
        rvq(data())
    rvq.eval()
    usage = [float(u) for u in rvq.quantize(data()).stats.usage()]
    assert min(usage) > 0.8, usage


def test_eval_forward_changes_no_buffer_even_before_initialisation():
    rvq = ResidualVectorQuantizer(dim=8, num_quantizers=3, num_embeddings=16)
    rvq.eval()
    before = {k: v.clone() for k, v in rvq.state_dict().items()}
    rvq(torch.randn(2, 8, 10))
    assert all(torch.equal(before[k], v) for k, v in rvq.state_dict().items())


def test_statistics_report_perplexity_usage_and_restarts_per_layer():
    counts = torch.tensor([5, 5, 0, 0])
    assert abs(float(code_perplexity(counts)) - 2.0) < 1e-5
    assert float(code_usage(counts)) == 0.5
    assert abs(float(code_perplexity(torch.ones(8))) - 8.0) < 1e-4
    rvq = ResidualVectorQuantizer(dim=4, num_quantizers=3, num_embeddings=8, quantization_dropout=0.0)
    rvq.train()
    stats = rvq.quantize(torch.randn(2, 4, 16)).stats
    assert len(stats.counts) == 3 and all(int(c.sum()) == 32 for c in stats.counts)
    assert len(stats.restarted) == 3 and all(0 <= int(r) <= 8 for r in stats.restarted)
    assert len(stats.perplexity()) == 3 and all(1 <= float(p) <= 8 for p in stats.perplexity())


def test_masked_steps_are_zero_in_the_output_and_minus_one_in_the_tokens():
    rvq = ResidualVectorQuantizer(dim=4, num_quantizers=2, num_embeddings=8, quantization_dropout=0.0)
    rvq.train()
    z = torch.randn(2, 4, 6)
    mask = torch.tensor([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)
    q, tokens, _, stats = rvq.quantize(z, mask)
    assert float(q[1, :, 3:].abs().max()) == 0.0
    assert all(t[1, 3:].tolist() == [-1, -1, -1] and int(t[0].min()) >= 0 for t in tokens)
    assert all(int(c.sum()) == 9 for c in stats.counts)
    rvq.eval()  # training moved the codebooks after assigning; decode what eval assigns now
    q, tokens, _ = rvq(z, mask)
    torch.testing.assert_close(rvq.decode(tokens), q, rtol=0, atol=1e-5)
    assert torch.equal(rvq.decode(tokens, check_values=False), rvq.decode(tokens))  # no read, same codes


def test_row_argmax_matches_max_indices_including_ties():
    from motion_rvq.model.quantizer import row_argmax

    scores = torch.randn(300, 512)
    scores[7, 100] = scores[7, 300] = scores[7].max() + 1  # a tie across blocks: the first wins
    scores[8, 40] = scores[8, 41] = scores[8].max() + 1  # a tie inside one block
    assert torch.equal(row_argmax(scores), scores.max(1).indices)
    assert int(row_argmax(scores)[7]) == 100 and int(row_argmax(scores)[8]) == 40
    odd = torch.randn(50, 37)
    assert torch.equal(row_argmax(odd), odd.max(1).indices)


def test_every_method_of_the_ema_sums_and_counts_agrees_with_the_plain_loop():
    from motion_rvq.model.quantizer import SUMS_METHODS, add_code_sums_, code_counts

    torch.manual_seed(0)
    x = torch.randn(300, 8)
    idx = torch.randint(0, 17, (300,))
    idx[:5] = 16  # the padding code is summed like any other
    plain = torch.zeros(17, 8)
    for row, i in zip(x, idx.tolist(), strict=True):
        plain[i] += row
    for method in SUMS_METHODS:
        start = torch.ones(17, 8)
        torch.testing.assert_close(
            add_code_sums_(start.clone(), x, idx, method), start + plain, rtol=1e-5, atol=1e-5
        )
    assert torch.equal(code_counts(idx, 17), torch.bincount(idx, minlength=17).float())


def test_blocked_scores_give_the_same_codes_as_one_block():
    import motion_rvq.model.quantizer as quantizer

    torch.manual_seed(0)
    rvq = ResidualVectorQuantizer(dim=16, num_quantizers=3, num_embeddings=64, quantization_dropout=0.0)
    rvq.train()
    rvq(torch.randn(8, 16, 40))
    rvq.eval()
    z = torch.randn(20, 16, 50)  # 1,000 steps
    mask = torch.arange(50)[None, :] < torch.randint(1, 51, (20,))[:, None]
    whole = rvq(z, mask)
    saved = quantizer.SCORE_BLOCK_BYTES
    try:
        quantizer.SCORE_BLOCK_BYTES = 256 * 64 * 4  # blocks of 256 rows: 4 blocks, the last one short
        assert quantizer.score_block_rows(1000, 64, z.device) == 256
        blocked = rvq(z, mask)
    finally:
        quantizer.SCORE_BLOCK_BYTES = saved
    assert all(torch.equal(a, b) for a, b in zip(whole[1], blocked[1], strict=True))
    torch.testing.assert_close(blocked[0], whole[0], rtol=0, atol=0)
    torch.testing.assert_close(blocked[2], whole[2], rtol=1e-6, atol=1e-7)


def test_a_restart_replaces_exactly_the_dead_rows_and_keeps_the_others_bit_for_bit():
    torch.manual_seed(0)
    vq = VectorQuantizer(dim=16, num_embeddings=64, dead_code_threshold=2.5)
    vq.cluster_size.copy_(torch.rand(64) * 5)
    codebook, embed_sum, size = vq.codebook.clone(), vq.embed_sum.clone(), vq.cluster_size.clone()
    fresh = torch.randn(64, 16) * 100
    restarted = vq.restart_dead_codes(fresh, torch.tensor(True))
    dead = size < 2.5
    assert 0 < int(restarted) == int(dead.sum()) < 64
    assert torch.equal(vq.codebook, torch.where(dead[:, None], fresh, codebook))
    assert torch.equal(vq.embed_sum, torch.where(dead[:, None], fresh * 2.5, embed_sum))
    assert torch.equal(vq.cluster_size, torch.where(dead, torch.tensor(2.5), size))
    vq.cluster_size.zero_()  # every code dead, but a batch with no real step restarts none
    before = vq.codebook.clone()
    assert int(vq.restart_dead_codes(fresh * 2, torch.tensor(False))) == 0
    assert torch.equal(vq.codebook, before)
