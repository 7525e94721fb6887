"""Data-parallel codebooks with real processes (gloo on CPU): two ranks on the two halves of each
batch must build exactly the codebooks that one process builds on the whole batch. The gloo tests
share one spawn of the two ranks (`ranks_dir`), each rank running every test's part in turn."""

from __future__ import annotations

import subprocess
import sys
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
        _, tokens, _, stats = rvq.quantize(z[part], None if mask is None else mask[part])
        depths.append((len(tokens), sum(int(n) for n in stats.restarted)))
    return depths


def _codebook_rank(rank: int, world: int, out_dir: Path, masked: bool) -> None:
    torch.manual_seed(0)
    rvq = ResidualVectorQuantizer(**CONFIG)
    depths = train(rvq, make_batches(8, masked), rank, world)
    torch.save({"state": rvq.state_dict(), "depths": depths}, out_dir / f"rank{rank}-masked{masked}.pt")


def _ranks(rank: int, world: int, init_file: str, out_dir: str) -> None:
    """One rank of the process group that every gloo test below shares (one spawn of two
    processes, not one per test): each part writes its rank's results to `out_dir`."""
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        for masked in (False, True):
            _codebook_rank(rank, world, Path(out_dir), masked)
        _bn_rank(rank, world, Path(out_dir))
        _model_rank(rank, world, Path(out_dir))
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ranks_dir(tmp_path_factory) -> Path:
    """The results of two real gloo ranks, each running every part (_codebook_rank, _bn_rank,
    _model_rank) in turn in one process group."""
    out = tmp_path_factory.mktemp("ranks")
    mp.spawn(_ranks, args=(2, str(out / "init"), str(out)), nprocs=2, join=True)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("masked", [False, True])
def test_distributed_codebooks_equal_one_process_on_the_whole_batch(ranks_dir, masked):
    torch.manual_seed(0)
    single = ResidualVectorQuantizer(**CONFIG)
    depths = train(single, make_batches(8, masked))
    ranks = [torch.load(ranks_dir / f"rank{r}-masked{masked}.pt", weights_only=True) for r in range(2)]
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


# --------------------------------------------------------------------------- masked BatchNorm
BN_LENGTHS = [12, 5, 9, 12, 3, 7]  # rank 0: the first 2 motions (17 real frames), rank 1: 4 (31)
BN_SPLIT = 2


def bn_steps() -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """(x (6, 5, 12), mask (6, 12), weights of the loss (6, 5, 12)) for three training steps; the
    last step's mask is all real on rank 0's part (a rank without a mask takes part too)."""
    g = torch.Generator().manual_seed(11)
    steps = []
    for step in range(3):
        lengths = torch.tensor(BN_LENGTHS if step < 2 else [12, 12, *BN_LENGTHS[2:]])
        x = torch.randn(6, 5, 12, generator=g) * 3 + torch.arange(5.0)[None, :, None]
        steps.append((x, torch.arange(12)[None, :] < lengths[:, None], torch.randn(6, 5, 12, generator=g)))
    return steps


def bn_train(bn, part: slice = slice(None), channels_last: bool = False) -> list[dict[str, torch.Tensor]]:
    """Training forwards / backwards of `bn` on rows `part` of each step's batch, with the loss
    sum(y * w) (a sum, so the ranks' losses add up to the one process's loss). `channels_last`:
    the input as the networks' channels-last (B, C, 1, N) activations, the results as (B, C, N)."""
    bn.train()
    out = []
    for x, mask, w in bn_steps():
        x = x[part].clone().requires_grad_()
        mask = mask[part]
        bn.zero_grad()
        x_in = x.unsqueeze(2).contiguous(memory_format=torch.channels_last) if channels_last else x
        y = bn(x_in, None if bool(mask.all()) else mask)
        y = y.squeeze(2) if channels_last else y
        (y * w[part]).sum().backward()
        out.append(
            {
                "y": y.detach(),
                "x_grad": x.grad,
                "weight_grad": bn.weight.grad.clone(),
                "bias_grad": bn.bias.grad.clone(),
            }
        )
    return out


def make_bn():
    from motion_rvq.model.norm import MaskedBatchNorm1d

    bn = MaskedBatchNorm1d(5)
    with torch.no_grad():
        bn.weight.copy_(torch.linspace(0.5, 2.0, 5))
        bn.bias.copy_(torch.linspace(-1.0, 1.0, 5))
    return bn


def _bn_rank(rank: int, world: int, out_dir: Path) -> None:
    bn = make_bn()
    part = slice(0, BN_SPLIT) if rank == 0 else slice(BN_SPLIT, None)
    steps_cl = bn_train(make_bn(), part, channels_last=True)
    steps = bn_train(bn, part)
    bn.eval()
    eval_y = bn(bn_steps()[0][0][part], bn_steps()[0][1][part])
    torch.save(
        {"steps": steps, "steps_cl": steps_cl, "state": bn.state_dict(), "eval_y": eval_y},
        out_dir / f"bn{rank}.pt",
    )


@pytest.mark.slow
def test_distributed_masked_batchnorm_equals_one_process_on_the_whole_batch(ranks_dir):
    single = make_bn()
    steps = bn_train(single)
    single.eval()
    eval_y = single(*bn_steps()[0][:2])
    ranks = [torch.load(ranks_dir / f"bn{r}.pt", weights_only=True) for r in range(2)]
    parts = [slice(0, BN_SPLIT), slice(BN_SPLIT, None)]
    close = dict(rtol=0, atol=1e-5)
    for s, want in enumerate(steps):
        for kind in ("steps", "steps_cl"):  # (B, C, N) activations, and channels-last ones
            for r, part in enumerate(parts):
                got = ranks[r][kind][s]
                where = f"{kind} {s} rank {r}"
                torch.testing.assert_close(got["y"], want["y"][part], **close, msg=f"{where}: output")
                torch.testing.assert_close(got["x_grad"], want["x_grad"][part], **close, msg=f"{where}: dx")
            for key in ("weight_grad", "bias_grad"):  # each rank's share; data parallelism adds them up
                total = ranks[0][kind][s][key] + ranks[1][kind][s][key]
                torch.testing.assert_close(total, want[key], **close, msg=f"{kind} {s}: {key}")
    for key, value in single.state_dict().items():
        for r in ranks:
            torch.testing.assert_close(r["state"][key], value, **close, msg=key)
        assert torch.equal(ranks[0]["state"][key], ranks[1]["state"][key]), key  # every rank the same
    for r, part in enumerate(parts):
        torch.testing.assert_close(ranks[r]["eval_y"], eval_y[part], **close)


# --------------------------------------------------------------------------- the whole model
MODEL = dict(
    input_dim=12, output_dim=12, latent_dim=8, hidden_dim=16, num_quantizers=3, num_embeddings=16,
    quantization_dropout=0.5, decay=0.9, dead_code_threshold=0.0,
)  # fmt: skip
# (no restarts: a restarted code sits on a data vector, where float noise of 1e-6 can flip the
# nearest code; the quantizer's restarts are pinned exactly by the codebook tests above)
MODEL_LENGTHS = [16, 9, 13, 16, 5, 11]  # rank 0: 3 motions, rank 1: 3, other real frame counts


def model_steps() -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(3)
    mask = torch.arange(16)[None, :] < torch.tensor(MODEL_LENGTHS)[:, None]
    return [
        (torch.randn(6, 12, 16, generator=g), mask, torch.randn(6, 12, 16, generator=g)) for _ in range(3)
    ]


def model_train(model, part: slice = slice(None)) -> list[dict[str, torch.Tensor]]:
    """Forward / backward / SGD steps on rows `part`, loss sum(recon * w); the gradients are
    summed over the ranks (what data parallelism does, up to its constant 1 / ranks)."""
    from motion_rvq import distributed

    torch.manual_seed(7)  # the same dropout stream in every process
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    out = []
    for x, mask, w in model_steps():
        x = x[part].clone().requires_grad_()
        opt.zero_grad()
        recon, tokens, _ = model(x, mask[part])
        (recon * w[part]).sum().backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters()}
        distributed.all_reduce_sum_(*grads.values())
        for n, p in model.named_parameters():
            p.grad.copy_(grads[n])
        opt.step()
        out.append(
            {"recon": recon.detach(), "x_grad": x.grad, "grads": grads, "tokens": [t.clone() for t in tokens]}
        )
    return out


def _model_rank(rank: int, world: int, out_dir: Path) -> None:
    from motion_rvq import RVQVAE

    torch.manual_seed(0)
    model = RVQVAE(**MODEL)
    steps = model_train(model, slice(3 * rank, 3 * rank + 3))
    torch.save({"steps": steps, "state": model.state_dict()}, out_dir / f"model{rank}.pt")


@pytest.mark.slow
def test_distributed_rvqvae_training_steps_equal_one_process_on_the_whole_batch(ranks_dir):
    from motion_rvq import RVQVAE

    torch.manual_seed(0)
    single = RVQVAE(**MODEL)
    steps = model_train(single)
    ranks = [torch.load(ranks_dir / f"model{r}.pt", weights_only=True) for r in range(2)]
    for s, want in enumerate(steps):
        for r in range(2):
            got, part = ranks[r]["steps"][s], slice(3 * r, 3 * r + 3)
            assert len(got["tokens"]) == len(want["tokens"]), s  # the same dropout draws
            assert all(torch.equal(a, b[part]) for a, b in zip(got["tokens"], want["tokens"], strict=True)), s
            assert_close_to_scale(got["recon"], want["recon"][part], f"step {s}: recon")
            assert_close_to_scale(got["x_grad"], want["x_grad"][part], f"step {s}: dx")
            for name, grad in want["grads"].items():
                assert_close_to_scale(got["grads"][name], grad, f"step {s}: {name}")
    for key, value in single.state_dict().items():
        for r in ranks:
            assert_close_to_scale(r["state"][key].float(), value.float(), key)


def assert_close_to_scale(got: torch.Tensor, want: torch.Tensor, what: str, rel: float = 1e-5) -> None:
    """|got - want| <= rel x the largest |want| (float32 sums in another order differ by ~1e-6 of it)."""
    scale = float(want.abs().max()) if want.numel() else 0.0
    error = float((got - want).abs().max()) if want.numel() else 0.0
    assert error <= rel * max(scale, 1.0), f"{what}: max error {error:.3g}, scale {scale:.3g}"


# --------------------------------------------------------------------------- validation under DDP
TINY_MODEL = dict(input_dim=263, output_dim=263, latent_dim=32, hidden_dim=64, num_embeddings=32)


def odd_val_datamodule(data_dir: Path):
    from datamodules import MotionDataModule

    dm = MotionDataModule(
        data_dir=data_dir,
        builder="synthetic",
        builder_kwargs={"num_motions": 50},
        batch_size=2,
        feature_dim=263,
    )
    dm.prepare_data()
    dm.setup("fit")
    return dm


def validate(state: dict, data_dir: Path, **trainer_kwargs) -> dict[str, float]:
    """A real Lightning validation of a fresh module holding `state`, on a fresh datamodule."""
    import lightning as L

    from motion_rvq.training.callbacks import EndProcessGroupAtExit
    from motion_rvq.training.module import RVQVAEModule

    module = RVQVAEModule(model=TINY_MODEL, feature_dim=263)
    module.load_state_dict(state)
    trainer = L.Trainer(
        accelerator="cpu",
        callbacks=[EndProcessGroupAtExit()],
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        **trainer_kwargs,
    )
    return trainer.validate(module, datamodule=odd_val_datamodule(data_dir), verbose=False)[0]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:.*isinstance.treespec")
def test_ddp_spawn_validation_metrics_equal_one_process_on_an_odd_number_of_motions(tmp_path):
    from motion_rvq.training.module import RVQVAEModule

    data_dir = tmp_path / "synthetic"
    dm = odd_val_datamodule(data_dir)
    assert len(dm.dataset("val")) == 5  # odd: 2 ranks x batches of 2 -> rank 0 gets 3 motions, rank 1 gets 2
    torch.manual_seed(0)
    module = RVQVAEModule(model=TINY_MODEL, feature_dim=263, mean=dm.mean, std=dm.std)
    module.model.train()
    with torch.no_grad():  # codebooks and BatchNorm statistics from data
        for _, batch in zip(range(3), dm.train_dataloader(), strict=False):
            module.model(batch["motion"].transpose(1, 2), batch["mask"])
    state = module.state_dict()
    one = validate(state, data_dir, devices=1)
    two = validate(state, data_dir, devices=2, strategy="ddp_spawn")
    keys = ["val/mpjpe_mm", "val/mpjpe_mm_depth1", "val/rec", "val/vel", "val/commit", "val/loss"]
    for key in [*keys, "val/perplexity_q0", "val/usage_q1"]:
        assert two[key] == pytest.approx(one[key], rel=1e-4), key


def test_a_rank_destroys_its_process_group_when_it_exits(tmp_path):
    """`EndProcessGroupAtExit` (every training run has it): without it about one ddp_spawn fit in
    five had a rank abort at exit (SIGABRT, torch 2.13, gloo) after training completed, as
    tests/test_resident.py's two-rank fits did. Checked in a process of its own: at its exit the
    group is gone."""
    script = f"""
import atexit, torch.distributed as dist
from motion_rvq.training.callbacks import EndProcessGroupAtExit
atexit.register(lambda: print("initialised at exit:", dist.is_initialized(), flush=True))  # runs last
dist.init_process_group("gloo", init_method="file://{tmp_path / "store"}", rank=0, world_size=1)
EndProcessGroupAtExit().teardown(None, None, "fit")
print("trained", flush=True)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["trained", "initialised", "at", "exit:", "False"]
