"""Speed and padding of the data pipeline, beside what a training step of the seed model consumes.

1. Padding efficiency (real frames / all frames of the padded batches) of the train batch
   sampler at batch 64 on 23,384 lengths uniform in 40..196 (HumanML3D's train split size):
   length-bucketed (mode="motion") against plain random batches. Target: bucketed >= 95%.
2. The train loader's throughput in real frames/s (mode="window", batch 64 x 64 frames, a
   generated HumanML3D-layout directory of 263-dim motions), with 0 and 2 worker processes,
   and memory-mapped with 0 workers.
3. What one training step of `motion_rvq.RVQVAE()` (forward, loss, backward, AdamW) at batch
   64 x 64 frames consumes on this CPU, in frames/s. Target: the loader >= 50x that.
4. Resident data (data.resident) at HumanML3D's scale: 29,232 motions of 40..199 frames, 263 dims
   (3.7 GB of float32, generated in memory, never on disk), batches of 256 x 64-frame windows with
   masks, in batches/s: ResidentBatches gathering from the one tensor (motions shorter than the
   window padded, as short_windows=pad, and left out, as HumanML3D's short_windows=drop), beside
   the DataLoader path with 0 workers on the same data. Target: resident >= 200 batches/s (a GPU
   step of 6 ms, MoMask's 300k steps in 30 minutes, takes 167/s).

    python benchmarks/bench_data.py [--threads 2] [--batches 48] [--json out.json]
    python benchmarks/bench_data.py --resident-only [--threads 2] [--device cuda]   # part 4 alone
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
from machine import cpu_model  # benchmarks/machine.py: run as python benchmarks/<name>.py

from datamodules import (
    EpochRandomSampler,
    InMemoryFeatures,
    LengthBucketBatchSampler,
    MotionCollate,
    MotionDataModule,
    MotionDataset,
    ResidentBatches,
    ResidentFeatures,
    ResumableDataLoader,
)
from datamodules.collate import round_up
from datamodules.datamodule import BUCKET_BATCHES

BATCH, WINDOW, DIM, PAD = 64, 64, 263, 4
TRAIN_SIZE = 23_384  # HumanML3D train split, mirrored copies included
TARGETS = {"bucketed_efficiency": 0.95, "loader_over_model": 50.0, "resident_batches_per_s": 200.0}
RESIDENT_MOTIONS, RESIDENT_BATCH = 29_232, 256  # HumanML3D's motions, mirrored ones included; MoMask's batch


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


def humanml3d_scale_features(seed: int = 0) -> tuple[InMemoryFeatures, np.ndarray]:
    """RESIDENT_MOTIONS motions of 40..199 frames (uniform) x DIM in one float32 tensor, in memory:
    (the features, their lengths). Values uniform in [-1, 1): every page written, as real data is."""
    lengths = np.random.default_rng(seed).integers(40, 200, RESIDENT_MOTIONS)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    frames = torch.empty(int(offsets[-1]) + 1, DIM).uniform_(
        -1, 1, generator=torch.Generator().manual_seed(seed)
    )
    frames[-1] = 0.0  # InMemoryFeatures' padding row
    features = InMemoryFeatures(frames, offsets)
    features.normalised = True
    return features, lengths


def window_dataset(features: InMemoryFeatures, lengths: np.ndarray, short_windows: str) -> MotionDataset:
    """The train dataset MotionDataModule makes in window mode: 64-frame random crops; motions
    shorter than the window whole (pad) or left out (drop)."""
    rows = np.flatnonzero(lengths >= WINDOW) if short_windows == "drop" else np.arange(len(lengths))
    return MotionDataset(features, [f"{r:06d}" for r in rows], lengths[rows], rows, crop_length=WINDOW,
                         random_crop=True, seed=0)  # fmt: skip


def batches_per_s(batches: ResidentBatches | ResumableDataLoader, count: int, device: torch.device) -> float:
    """Batches/s over `count` batches after one warm-up batch, crossing epochs as Lightning does."""
    sampler = batches.batch_sampler
    taken, epoch, start = -1, 0, 0.0
    while taken < count:
        sampler.set_epoch(epoch)
        for _ in batches:
            taken += 1
            if taken == 0:
                start = time.perf_counter()
            if taken == count:
                break
        epoch += 1
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return count / (time.perf_counter() - start)


def resident_figures(device: torch.device, batches: int) -> dict[str, float]:
    """Part 4: resident batches/s (short windows padded, and dropped) and the 0-worker loader's."""
    features, lengths = humanml3d_scale_features()
    results = {"resident_gigabytes": features.features.numel() * 4 / 1e9}
    for short_windows in ("pad", "drop"):
        dataset = window_dataset(features, lengths, short_windows)
        sampler = LengthBucketBatchSampler(EpochRandomSampler(len(dataset)), RESIDENT_BATCH, drop_last=True,
                                           lengths=dataset.item_lengths)  # fmt: skip
        store = ResidentFeatures.of(dataset, device, DIM)
        resident = ResidentBatches(dataset, sampler, store, PAD)
        results[f"resident_{short_windows}_batches_per_s"] = batches_per_s(resident, batches, device)
        del store, resident
    dataset = window_dataset(features, lengths, "pad")
    sampler = LengthBucketBatchSampler(EpochRandomSampler(len(dataset)), RESIDENT_BATCH, drop_last=True,
                                       lengths=dataset.item_lengths)  # fmt: skip
    loader = ResumableDataLoader(dataset, batch_sampler=sampler, collate_fn=MotionCollate(PAD), num_workers=0)
    results["loader_w0_batches_per_s"] = batches_per_s(loader, max(8, batches // 8), torch.device("cpu"))
    return results


def resident_rows(results: dict[str, float], device: torch.device) -> list[tuple[str, str, str, bool | None]]:
    target = TARGETS["resident_batches_per_s"]
    rows = []
    for short_windows, how in (("pad", "short motions padded"), ("drop", "short motions left out")):
        value = results[f"resident_{short_windows}_batches_per_s"]
        rows.append((f"resident on {device}, {RESIDENT_BATCH} x {WINDOW}, {how}", f"{value:,.1f} batches/s",
                     f">= {target:.0f}/s", value >= target))  # fmt: skip
    rows.append((f"train loader, 0 workers, {RESIDENT_BATCH} x {WINDOW}, padded",
                 f"{results['loader_w0_batches_per_s']:,.1f} batches/s", "", None))  # fmt: skip
    return rows


def print_rows(rows: list[tuple[str, str, str, bool | None]]) -> None:
    width = max(len(r[0]) for r in rows)
    for name, value, target, ok in rows:
        mark = "" if ok is None else ("ok" if ok else "MISS")
        print(f"{name:<{width}}  {value:>28}  {target:>7}  {mark}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--motions", type=int, default=512, help="motions in the generated directory")
    parser.add_argument("--batches", type=int, default=48, help="train batches timed per loader setting")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--resident-only", action="store_true", help="run part 4 (resident data) alone")
    parser.add_argument(
        "--resident-batches", type=int, default=400, help="resident batches timed per setting"
    )
    parser.add_argument("--device", default="cpu", help="where the resident features go (cpu, cuda, ...)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"CPU {cpu_model()}, torch threads {torch.get_num_threads()}")
    if args.resident_only:
        results = resident_figures(device, args.resident_batches)
        print(f"HumanML3D scale: {RESIDENT_MOTIONS:,} motions of 40..199 frames, D={DIM}, "
              f"{results['resident_gigabytes']:.2f} GB")  # fmt: skip
        print_rows(resident_rows(results, device))
        if args.json:
            args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
        return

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
    print(f"batch {BATCH} x {WINDOW} frames, D={DIM}, torch threads {torch.get_num_threads()}")
    print_rows(rows)
    results["loader_over_model_worst"] = worst
    results.update(resident_figures(device, args.resident_batches))
    print(f"HumanML3D scale: {RESIDENT_MOTIONS:,} motions of 40..199 frames, D={DIM}, "
          f"{results['resident_gigabytes']:.2f} GB")  # fmt: skip
    print_rows(resident_rows(results, device))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
