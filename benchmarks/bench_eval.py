"""One repeat of motion-rvq-eval's FID protocol at the HumanML3D test split's size, and who spends it.

4,384 synthetic raw motions of 40..199 frames (HumanML3D's test split size and length range), the
seed's Motion-S tokenizer (random weights: speed does not depend on them), a random-weight T2M
evaluator of the real architecture. One repeat of protocol=momask as motion-rvq-eval runs it after
its first repeat (the first also measures depths and code statistics): 137 batches of 32 cropped
motions, each zero-padded to 196 frames and reconstructed, the joint errors on the crops, the
evaluator's embeddings of ground truth and reconstruction, FID and Diversity. The shares come from
timers around the tokenizer's forward, the evaluator's `embed` and the FID/Diversity step; the
rest is batching, normalisation and the joint errors.

    python benchmarks/bench_eval.py [--motions 4384] [--threads N] [--json out.json]

Time nothing else on the machine meanwhile.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from machine import cpu_model  # benchmarks/machine.py: run as python benchmarks/<name>.py

from motion_rvq import protocol
from motion_rvq.evaluator import evaluator_files, load_evaluator, write_random_evaluator_dir
from motion_rvq.inference import Tokenizer
from motion_rvq.model import RVQVAE

DIM = 263


class Timers:
    """Wall time spent inside wrapped callables, by name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start

        return timed


def evaluator_flops(length: int) -> float:
    """The evaluator's multiply-adds x 2 for one motion of `length` frames (a multiple of 4): its
    two convolutions and per-token Linear, the folded input projection and the recurrence of both
    GRU directions (hidden 1024) over length / 4 steps, the output MLP."""
    half, tokens, h = length // 2, length // 4, 1024
    conv = half * 512 * (DIM - 4) * 4 + tokens * 512 * 512 * 4 + tokens * 512 * 512
    gru = 2 * tokens * 3 * h * (512 + h)
    head = 2048 * 1024 + 1024 * 512
    return 2.0 * (conv + gru + head)


def tokenizer_flops(model: RVQVAE, frames: int = 196) -> float:
    """The tokenizer's forward FLOPs on one motion of `frames` frames (torch's FLOP counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(torch.zeros(1, DIM, frames))
    return float(counter.get_total_flops())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--motions", type=int, default=4384)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    lengths = rng.integers(40, 200, args.motions)
    motions = [rng.standard_normal((int(n), DIM)).astype(np.float32) for n in lengths]

    with tempfile.TemporaryDirectory() as tmp:
        write_random_evaluator_dir(tmp, "t2m", seed=0)
        evaluator = load_evaluator(evaluator_files(dir=tmp, feature_dim=DIM))
    model = RVQVAE(input_dim=DIM, output_dim=DIM).eval()
    tokenizer = Tokenizer(model, evaluator.mean.clone(), evaluator.std.clone(), {}, "benchmark")

    timers = Timers()
    model.forward = timers.wrap("tokenizer", model.forward)
    evaluator.embed = timers.wrap("evaluator", evaluator.embed)
    protocol.fid = timers.wrap("fid_diversity", protocol.fid)
    protocol.diversity = timers.wrap("fid_diversity", protocol.diversity)

    # warm-up: one small pass, so that one-time costs (weight folding, allocator) are not counted
    few = np.arange(64)
    starts, crops = protocol.random_crops(lengths, 196, np.random.default_rng(1))
    protocol.run_protocol(tokenizer, motions, starts, crops, few, 32, False, evaluator=evaluator, pad_to=196)
    timers.seconds.clear()

    draw = np.random.default_rng([0, 1])
    start = time.perf_counter()
    starts, crops = protocol.random_crops(lengths, 196, draw)
    order = protocol._drop_last(draw.permutation(len(motions)), 32)
    result = protocol.run_protocol(
        tokenizer, motions, starts, crops, order, 32, False, evaluator=evaluator, pad_to=196
    )
    scores = protocol._distribution(result.pop("embeddings"), [0, 1, 1])
    total = time.perf_counter() - start

    flops_eval = 2 * sum(evaluator_flops(int(c)) for c in crops[order])  # ground truth and reconstruction
    flops_tok = len(order) * tokenizer_flops(model)
    shares = {name: seconds / total for name, seconds in timers.seconds.items()}
    shares["other"] = 1 - sum(shares.values())
    report = {
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "motions": int(args.motions),
        "samples": len(order),
        "frames_real": int(crops[order].sum()),
        "seconds_per_repeat": total,
        "seconds": dict(timers.seconds),
        "shares": shares,
        "embeddings_per_second": 2 * len(order) / timers.seconds["evaluator"],
        "fid": scores["fid"],
        "gflop_evaluator": flops_eval / 1e9,
        "gflop_tokenizer": flops_tok / 1e9,
        "evaluator_flop_share": flops_eval / (flops_eval + flops_tok),
        "gflops_evaluator": flops_eval / 1e9 / timers.seconds["evaluator"],
        "gflops_tokenizer": flops_tok / 1e9 / timers.seconds["tokenizer"],
    }
    print(f"cpu {report['cpu']} | torch {report['torch']} | {report['threads']} threads")
    print(f"one momask repeat: {len(order)} samples of {args.motions} motions in {total:.1f} s")
    for name in ("tokenizer", "evaluator", "fid_diversity", "other"):
        seconds = (
            timers.seconds.get(name, total * shares["other"]) if name != "other" else total * shares["other"]
        )
        print(f"  {name:14s} {seconds:7.1f} s  {100 * shares[name]:5.1f}%")
    print(f"  evaluator: {report['embeddings_per_second']:.0f} embeddings/s")
    print(
        f"  arithmetic: evaluator {report['gflop_evaluator']:.0f} GFLOP ({report['gflops_evaluator']:.0f} GFLOP/s), "
        f"tokenizer {report['gflop_tokenizer']:.0f} GFLOP ({report['gflops_tokenizer']:.0f} GFLOP/s): the "
        f"evaluator's share of the FLOPs is {100 * report['evaluator_flop_share']:.0f}%"
    )
    print(f"20 repeats: about {20 * total / 60:.1f} min (plus the first repeat's depths and code statistics)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
