"""Speed of the residual quantizer against vector-quantize-pytorch's ResidualVQ.

Both run in this one process, their timing blocks interleaved round-robin so that drift in the
machine's speed hits both alike: a training step (forward + backward) and encoding to indices,
on 512 and 4,096 vectors of dim 256, 6 layers of 512 codes. A 4096x256 @ 256x512 matmul, by
each CPU GEMM engine torch has (torch.mm, oneDNN: motion_rvq/model/cpu_gemm.py), gives the
machine's GEMM rate (the faster one), and with it the distance-matmul lower bound of a
quantizer step: 6 x N x 512 x 256 x 2 FLOP.

    python benchmarks/bench_quantizer.py [--threads 2] [--rounds 9] [--json out.json] [--profile]

Needs the `bench` extra (pip install -e '.[bench]').
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch
from machine import cpu_model, engine_line, gemm_cases  # benchmarks/machine.py: python benchmarks/<x>.py

from motion_rvq import ResidualVectorQuantizer

LAYERS, CODES, DIM, STEPS = 6, 512, 256, 16  # vectors arrive as (B, DIM, STEPS) latent sequences
# at 4,096 vectors: (x ResidualVQ, fraction of the bound or None); and the training step at most
# TRAIN_OVER_ENCODE times the encode
TARGETS = {"train": (3.0, None), "encode": (1.5, 0.70)}
TRAIN_OVER_ENCODE = 1.5


def make_peer():
    from vector_quantize_pytorch import ResidualVQ

    return ResidualVQ(
        dim=DIM,
        codebook_size=CODES,
        num_quantizers=LAYERS,
        decay=0.99,
        commitment_weight=1.0,
        quantize_dropout=False,
        kmeans_init=False,
        rotation_trick=False,
    )


def make_ours() -> ResidualVectorQuantizer:
    """This project's quantizer, as measured: the peer's sizes and decay, no dropout."""
    return ResidualVectorQuantizer(
        dim=DIM, num_quantizers=LAYERS, num_embeddings=CODES, decay=0.99, quantization_dropout=0.0
    )


def train_step(module: torch.nn.Module, x: torch.Tensor) -> Callable[[], None]:
    def run() -> None:
        inp = x.clone().requires_grad_(True)
        q, _, commit = module(inp)
        (q.square().mean() + commit.sum()).backward()

    return run


def encode(module: torch.nn.Module, x: torch.Tensor) -> Callable[[], None]:
    def run() -> None:
        with torch.inference_mode():
            module(x)

    return run


def time_block(fn: Callable[[], None], repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def interleaved_medians(
    cases: dict[str, Callable[[], None]], rounds: int, block_s: float = 0.12
) -> dict[str, float]:
    """Median seconds per call of each case, measured in rotating order over `rounds` rounds."""
    repeats = {}
    for name, fn in cases.items():
        fn()
        repeats[name] = max(1, int(block_s / max(time_block(fn, 2), 1e-6)))
    samples: dict[str, list[float]] = {name: [] for name in cases}
    names = list(cases)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            samples[name].append(time_block(cases[name], repeats[name]))
    return {name: statistics.median(s) for name, s in samples.items()} | {
        f"{name}@best": min(s) for name, s in samples.items()
    }


def quantizer_block_rows() -> int:
    from motion_rvq.model.quantizer import score_block_rows

    return score_block_rows(4096, CODES, torch.device("cpu"))


def method_figures(rounds: int) -> dict[str, float]:
    """Seconds per call of the alternatives the quantizer chooses between, at 4,096 vectors:
    the EMA sums by index_add_ and by a one-hot matmul (K + 1 = 513 rows, one layer), and a
    6-layer eval forward with the scores in cache-sized row blocks against one (M, K) block."""
    import motion_rvq.model.quantizer as quantizer

    x, idx = torch.randn(4096, DIM), torch.randint(0, CODES + 1, (4096,))
    sums = torch.zeros(CODES + 1, DIM)
    cases = {
        f"sums_{m}": (lambda m=m: quantizer.add_code_sums_(sums, x, idx, m)) for m in quantizer.SUMS_METHODS
    }
    rvq = make_ours()
    z = torch.randn(4096 // STEPS, DIM, STEPS)
    rvq.train()
    rvq(z)
    rvq.eval()
    blocked_bytes = quantizer.SCORE_BLOCK_BYTES

    def forward_with(block_bytes: int) -> Callable[[], None]:
        def run() -> None:
            quantizer.SCORE_BLOCK_BYTES = block_bytes
            with torch.inference_mode():
                rvq(z)
            quantizer.SCORE_BLOCK_BYTES = blocked_bytes

        return run

    cases["scores_blocked"] = forward_with(blocked_bytes)
    cases["scores_one_block"] = forward_with(1 << 40)
    return {k: v for k, v in interleaved_medians(cases, rounds).items() if "@" not in k}


GEMM_OPS = ("aten::mm", "aten::addmm", "mkldnn::_linear_pointwise")  # the distance products


def time_split(
    fn: Callable[[], None], repeats: int = 10, top: int = 8
) -> tuple[float, list[tuple[str, float]], float]:
    """Where fn's CPU time goes, per call, from torch's profiler: the distance products' ms, and
    the `top` other operators by their own ms (the work around the matmuls, what a fast GEMM
    leaves), and all operators' own ms together."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            fn()
    own = {e.key: e.self_cpu_time_total / 1e3 / repeats for e in prof.key_averages()}
    gemm = sum(ms for name, ms in own.items() if name in GEMM_OPS)
    rest = sorted(((n, ms) for n, ms in own.items() if n not in GEMM_OPS and n.startswith("aten::")),
                  key=lambda item: -item[1])  # fmt: skip
    return gemm, rest[:top], sum(own.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 4096])
    parser.add_argument("--json", help="also write the figures to this JSON file")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also split the 4,096-vector encode's and step's time by operator",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    gemm = {f"gemm_{k}": fn for k, fn in gemm_cases(4096, DIM, CODES).items()}
    results: dict[str, dict[str, float]] = {}
    for n in args.sizes:
        ours = make_ours()
        peer = make_peer()
        x = torch.randn(n // STEPS, DIM, STEPS)
        x_peer = x.transpose(1, 2).contiguous()  # ResidualVQ takes (B, n, d)
        ours.train()
        peer.train()
        for _ in range(3):  # initialise the codebooks from data, warm up the allocator
            train_step(ours, x)()
            train_step(peer, x_peer)()
        row = interleaved_medians(
            {"ours_train": train_step(ours, x), "peer_train": train_step(peer, x_peer), **gemm},
            args.rounds,
        )
        ours.eval()
        peer.eval()
        row |= {
            k: v
            for k, v in interleaved_medians(
                {"ours_encode": encode(ours, x), "peer_encode": encode(peer, x_peer), **gemm},
                args.rounds,
            ).items()
            if not k.startswith("gemm")
        }
        rates = {k.removeprefix("gemm_"): 2 * 4096 * DIM * CODES / row[f"{k}@best"] for k in gemm}
        gflops = max(rates.values()) / 1e9
        bound = LAYERS * n * CODES * DIM * 2 / (gflops * 1e9)
        row |= {"gemm_gflops": gflops, "bound": bound} | {
            f"gemm_gflops_{k}": v / 1e9 for k, v in rates.items()
        }
        results[str(n)] = row

    print(
        f"{cpu_model()}; torch {torch.__version__}, {args.threads} threads; medians of {args.rounds} "
        "interleaved rounds"
    )
    print(f"GEMM 4096x256 @ 256x512 (best in the last size's rounds): {engine_line(rates)}")
    print(
        f"{'vectors':>8} {'case':>7} {'ours ms':>9} {'ResidualVQ ms':>14} {'speed-up':>9} {'of bound':>9} "
        f"{'bound ms':>9} {'GEMM GFLOP/s':>13}"
    )
    verdicts = []
    for n, row in results.items():
        for case in ("train", "encode"):
            ours_s, peer_s = row[f"ours_{case}"], row[f"peer_{case}"]
            speedup, fraction = peer_s / ours_s, row["bound"] / ours_s
            row[f"{case}_speedup"], row[f"{case}_of_bound"] = speedup, fraction
            print(
                f"{n:>8} {case:>7} {ours_s * 1e3:9.1f} {peer_s * 1e3:14.1f} {speedup:8.2f}x {fraction:9.0%} "
                f"{row['bound'] * 1e3:9.2f} {row['gemm_gflops']:13.0f}"
            )
            if n == "4096":
                want_x, want_f = TARGETS[case]
                verdict = f"{case}: {speedup:.2f}x (target {want_x}x) {'ok' if speedup >= want_x else 'MISS'}"
                if want_f is not None:
                    verdict += f", {fraction:.0%} of bound (target {want_f:.0%}) {'ok' if fraction >= want_f else 'MISS'}"
                verdicts.append(verdict)
        if n == "4096":
            over = row["ours_train"] / row["ours_encode"]
            row["train_over_encode"] = over
            verdicts.append(
                f"train / encode: {over:.2f}x (target at most {TRAIN_OVER_ENCODE}x) "
                f"{'ok' if over <= TRAIN_OVER_ENCODE else 'MISS'}"
            )
    for v in verdicts:
        print(v)
    methods = method_figures(args.rounds)
    print(
        f"EMA sums of 4,096 vectors into 513 codes: index_add_ {methods['sums_index_add'] * 1e3:.2f} ms, "
        f"one-hot matmul {methods['sums_one_hot'] * 1e3:.2f} ms; 6-layer encode with the scores in "
        f"{quantizer_block_rows()}-row blocks {methods['scores_blocked'] * 1e3:.1f} ms, in one block "
        f"{methods['scores_one_block'] * 1e3:.1f} ms"
    )
    results["methods"] = methods
    if args.profile:
        ours = make_ours()
        x = torch.randn(4096 // STEPS, DIM, STEPS)
        for _ in range(3):
            train_step(ours, x)()
        for case in ("train", "encode"):
            ours.train(case == "train")
            gemm, rest, total = time_split(train_step(ours, x) if case == "train" else encode(ours, x))
            print(f"4,096-vector {case} by operator (CPU ms per call, torch's profiler): {total:.1f} in all, "
                  f"the distance products {gemm:.1f}; the most of the rest: "
                  + ", ".join(f"{n.removeprefix('aten::')} {ms:.2f}" for n, ms in rest))  # fmt: skip
            results[f"profile_{case}"] = {"all_ms": total, "gemm_ms": gemm, "others_ms": dict(rest)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"torch": torch.__version__, "threads": args.threads, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
