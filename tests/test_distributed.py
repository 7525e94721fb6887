"""Data-parallel codebooks with real processes (gloo on CPU): two ranks on the two halves of each
batch must build exactly the codebooks that one process builds on the whole batch."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from motion_rvq import ResidualVectorQuantizer

CONFIG = dict(
    dim=8, num_quantizers=3, num_embeddings=16, decay=0.9, quantization_dropout=0.5, dead_code_threshold=3.0
)  # many codes die and restart: restarts are in play


def make_batches(steps: int, masked: bool) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
    g = torch.Generator().manual_seed(5)
    batches = []
    for _ in range(steps):
        z = torch.randn(4, 8, 12, generator=g) * 2
        mask = None
        if masked:
            lengths = torch.randint(3, 13, (4,), generator=g)
            mask = torch.arange(12)[None, :] < lengths[:, None]
        batches.append((z, mask))
    return batches


def train(rvq: ResidualVectorQuantizer, batches, rank: int = 0, world: int = 1) -> list[int]:
    """Training forwards on this rank's half of each batch; returns the depth and the codes
    restarted at each step."""
    torch.manual_seed(123)  # the same random stream in every process
    rvq.train()
    depths = []
    for z, mask in batches:
        half = z.shape[0] // world
        part = slice(rank * half, (rank + 1) * half)
        _, tokens, _ = rvq(z[part], None if mask is None else mask[part])
        depths.append((len(tokens), sum(int(n) for n in rvq.last_stats.restarted)))
    return depths


def _rank(rank: int, world: int, init_file: str, out_dir: str, masked: bool) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)
        rvq = ResidualVectorQuantizer(**CONFIG)
        depths = train(rvq, make_batches(8, masked), rank, world)
        torch.save({"state": rvq.state_dict(), "depths": depths}, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
@pytest.mark.parametrize("masked", [False, True])
def test_distributed_codebooks_equal_one_process_on_the_whole_batch(tmp_path, masked):
    mp.spawn(_rank, args=(2, str(tmp_path / "init"), str(tmp_path), masked), nprocs=2, join=True)
    torch.manual_seed(0)
    single = ResidualVectorQuantizer(**CONFIG)
    depths = train(single, make_batches(8, masked))
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert len({d for d, _ in depths}) > 1, "dropout should vary the depth in this test"
    assert sum(n for _, n in depths[1:]) > 0, "codes should restart in this test"
    assert all(r["depths"] == depths for r in ranks)  # the same dropout draws and restarts
    for key, value in single.state_dict().items():
        for r in ranks:
            torch.testing.assert_close(r["state"][key].float(), value.float(), rtol=0, atol=1e-6, msg=key)
        assert torch.equal(ranks[0]["state"][key], ranks[1]["state"][key]), key  # every rank the same


def test_distributed_helpers_are_the_identity_without_a_process_group():
    from motion_rvq import distributed

    x = torch.randn(5, 3)
    assert distributed.world_size() == 1
    assert distributed.all_gather_rows(x) is x
    y = x.clone()
    distributed.all_reduce_sum_(y)
    assert torch.equal(x, y)
