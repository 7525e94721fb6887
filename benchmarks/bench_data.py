"""Speed and padding of the data pipeline, beside what a training step of the seed model consumes.

1. Padding efficiency (real frames / all frames of the padded batches) of the train batch
   sampler at batch 64 on 23,384 lengths uniform in 40..196 (HumanML3D's train split size):
   length-bucketed (mode="motion") against plain random batches. Target: bucketed >= 95%.
2. The train loader's throughput in real frames/s (mode="window", batch 64 x 64 frames, a
   generated HumanML3D-layout directory of 263-dim motions), with 0 and 2 worker processes,
   and memory-mapped with 0 workers.
3. What one training step of `motion_rvq.RVQVAE()` (forward, loss, backward, AdamW) at batch
   64 x 64 frames consumes on this CPU, in frames/s. Target: the loader >= 50x that.

    python benchmarks/bench_data.py [--threads 2] [--batches 48] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from datamodules import EpochRandomSampler, LengthBucketBatchSampler, MotionDataModule
from datamodules.collate import round_up
from datamodules.datamodule import BUCKET_BATCHES

BATCH, WINDOW, DIM, PAD = 64, 64, 263, 4
TRAIN_SIZE = 23_384  # HumanML3D train split, mirrored copies included
TARGETS = {"bucketed_efficiency": 0.95, "loader_over_model": 50.0}


def padding_efficiency(bucketed: bool, epochs: int = 3, seed: int = 0) -> float:
    """Real / padded frames over `epochs` epochs of the train batch sampler."""
    lengths = np.random.default_rng(seed).integers(40, 197, TRAIN_SIZE)
    sampler = LengthBucketBatchSampler(
        EpochRandomSampler(TRAIN_SIZE, seed=seed),
        BATCH,
        lengths=lengths,
        bucket_size=BUCKET_BATCHES * BATCH if bucketed else None,
        seed=seed,
    )
    real = padded = 0
    for epoch in range(epochs):
        for batch in sampler.epoch_batches(epoch):
            real += int(lengths[batch].sum())
            padded += len(batch) * round_up(int(lengths[batch].max()), PAD)
    return real / padded


def write_motion_dir(root: Path, motions: int, seed: int = 0) -> None:
    """A HumanML3D-layout directory of `motions` random-walk motions, lengths uniform in 40..196."""
    rng = np.random.default_rng(seed)
    (root / "new_joint_vecs").mkdir(parents=True)
    names = [f"{i:06d}" for i in range(motions)]
    for name in names:
        x = np.cumsum(rng.normal(0, 0.05, (int(rng.integers(40, 197)), DIM)), 0, dtype=np.float32)
        np.save(root / "new_joint_vecs" / f"{name}.npy", x)
    for split in ("train", "val", "test"):
        (root / f"{split}.txt").write_text("\n".join(names) + "\n")


def loader_frames_per_s(data_dir: Path, num_workers: int, mmap: bool, batches: int) -> float:
    """Real frames/s over `batches` train batches, after one warm-up epoch (worker start-up excluded)."""
    dm = MotionDataModule(data_dir, batch_size=BATCH, num_workers=num_workers, mode="window",
                          window_length=WINDOW, mmap=mmap, seed=0)  # fmt: skip
    dm.setup("fit")
    loader = dm.train_dataloader()
    for _ in loader:  # warm-up: starts the (persistent) workers
        pass
    frames, taken, epoch = 0, 0, 1
    start = time.perf_counter()
    while taken < batches:
        loader.batch_sampler.set_epoch(epoch)
        for batch in loader:
            frames += int(batch["length"].sum())
            taken += 1
            if taken == batches:
                break
        epoch += 1
    return frames / (time.perf_counter() - start)


def model_frames_per_s(steps: int = 3) -> float:
    """Frames/s one RVQVAE() training step (forward, loss, backward, AdamW) consumes at 64 x 64."""
    from motion_rvq import RVQVAE, compute_rvq_loss

    model = RVQVAE()
    model.train()
    optim = torch.optim.AdamW(model.parameters(), lr=2e-4)
    motion = torch.randn(BATCH, DIM, WINDOW)
    mask = torch.ones(BATCH, WINDOW, dtype=torch.bool)

    def step() -> float:
        start = time.perf_counter()
        recon, _, commit = model(motion, mask)
        loss, _ = compute_rvq_loss(recon, motion, commit, mask)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        return time.perf_counter() - start

    step()  # warm-up (codebook initialisation from data, allocator)
    return BATCH * WINDOW / statistics.median(step() for _ in range(steps))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--motions", type=int, default=512, help="motions in the generated directory")
    parser.add_argument("--batches", type=int, default=48, help="train batches timed per loader setting")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    results: dict[str, float] = {
        "bucketed_efficiency": padding_efficiency(bucketed=True),
        "random_efficiency": padding_efficiency(bucketed=False),
    }
    with tempfile.TemporaryDirectory() as tmp:
        write_motion_dir(Path(tmp), args.motions)
        for name, workers, mmap in (
            ("loader_w0", 0, False),
            ("loader_w2", 2, False),
            ("loader_mmap_w0", 0, True),
        ):
            results[f"{name}_frames_per_s"] = loader_frames_per_s(Path(tmp), workers, mmap, args.batches)
    results["model_frames_per_s"] = model_frames_per_s()
    model = results["model_frames_per_s"]
    for name in ("loader_w0", "loader_w2", "loader_mmap_w0"):
        results[f"{name}_over_model"] = results[f"{name}_frames_per_s"] / model

    worst = min(results["loader_w0_over_model"], results["loader_w2_over_model"])
    rows = [
        ("padding efficiency, bucketed (mode=motion)", f"{results['bucketed_efficiency']:.1%}",
         f">= {TARGETS['bucketed_efficiency']:.0%}", results["bucketed_efficiency"] >= TARGETS["bucketed_efficiency"]),
        ("padding efficiency, plain random batches", f"{results['random_efficiency']:.1%}", "", None),
        ("RVQVAE() train step consumes", f"{model:,.0f} frames/s", "", None),
    ]  # fmt: skip
    for name, label in (
        ("loader_w0", "0 workers"),
        ("loader_w2", "2 workers"),
        ("loader_mmap_w0", "mmap, 0 workers"),
    ):
        ratio = results[f"{name}_over_model"]
        rows.append((f"train loader, window, {label}", f"{results[name + '_frames_per_s']:,.0f} frames/s ({ratio:,.0f}x)",
                     f">= {TARGETS['loader_over_model']:.0f}x" if name != "loader_mmap_w0" else "",
                     ratio >= TARGETS["loader_over_model"] if name != "loader_mmap_w0" else None))  # fmt: skip
    width = max(len(r[0]) for r in rows)
    print(f"batch {BATCH} x {WINDOW} frames, D={DIM}, torch threads {torch.get_num_threads()}")
    for name, value, target, ok in rows:
        mark = "" if ok is None else ("ok" if ok else "MISS")
        print(f"{name:<{width}}  {value:>28}  {target:>7}  {mark}")
    results["loader_over_model_worst"] = worst
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
