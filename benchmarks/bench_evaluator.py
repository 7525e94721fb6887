"""Speed of the T2M evaluator's GRU stage, three exact formulations, and of `embed` by chunk size.

The bidirectional GRU (hidden 1024) is nearly all of the evaluator's cost. On movement tokens of
HumanML3D-like lengths (40..196 frames, so 10..49 GRU steps), this times, in one process with the
candidates interleaved round-robin so that drift in the machine's speed hits all alike:
  nn.GRU      input_emb, then nn.GRU on the packed sequence (the plain module, as the literature runs it);
  recurrence  input_emb and both directions' input projections as one GEMM on the real tokens, then
              a Python loop over the steps with the active batch shrinking as sequences end, both
              directions in one batched matmul (the backward one starting at each sequence's last step);
  folded      input_emb folded into the GRU's input weights, then nn.GRU (what `embed` uses);
  recurrence+fold  the recurrence on the folded weights.
It checks that each gives the plain module's final states to 1e-5, and times `embed` on 512
motions per chunk size, which sets `DEFAULT_CHUNK_SIZE`. Ratios are nn.GRU's time / the candidate's
(> 1: faster); only ratios from one run compare.

    python benchmarks/bench_evaluator.py [--threads 1] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from machine import cpu_model  # benchmarks/machine.py: run as python benchmarks/<name>.py
from torch import Tensor

from motion_rvq.evaluator import (
    DATASETS,
    UNIT_LENGTH,
    MotionEncoderBiGRUCo,
    T2MEvaluator,
    fold_input_embedding,
    random_modules,
)

BATCHES = (32, 128, 512)
CHUNKS = (32, 64, 128, 256, 512)
MIN_FRAMES, MAX_FRAMES = 40, 196


def recurrence_states(
    encoder: MotionEncoderBiGRUCo, tokens: Tensor, lengths: Tensor, folded: torch.nn.GRU | None = None
) -> Tensor:
    """The (B, 2H) final states by an explicit recurrence over the steps (see the module docstring);
    with `folded`, its weights (input_emb folded in) instead of input_emb and encoder.gru."""
    gru = encoder.gru if folded is None else folded
    hidden = gru.hidden_size
    order = torch.argsort(lengths, descending=True, stable=True)
    lengths = lengths[order]
    steps = int(lengths[0])
    valid = torch.arange(steps)[None, :] < lengths[:, None]
    active = valid.sum(0)  # sequences still running at each step (a prefix, lengths sorted)
    offsets = torch.cumsum(active, 0) - active
    step_idx, row_idx = valid.T.nonzero(as_tuple=True)  # step-major, as a PackedSequence
    x = tokens[order][row_idx, step_idx]
    x = encoder.input_emb(x) if folded is None else x
    w_ih = torch.cat([gru.weight_ih_l0, gru.weight_ih_l0_reverse])
    b_ih = torch.cat([gru.bias_ih_l0, gru.bias_ih_l0_reverse])
    projected = torch.addmm(b_ih, x, w_ih.T)
    backward_rows = offsets[lengths[row_idx] - 1 - step_idx] + row_idx  # step s reads frame length - 1 - s
    gates_in = torch.stack([projected[:, : 3 * hidden], projected[backward_rows, 3 * hidden :]])
    w_hh = torch.stack([gru.weight_hh_l0, gru.weight_hh_l0_reverse]).transpose(1, 2).contiguous()
    b_hh = torch.stack([gru.bias_hh_l0, gru.bias_hh_l0_reverse])[:, None]
    h = encoder.hidden.expand(-1, len(lengths), -1).clone()
    for n, o in zip(active.tolist(), offsets.tolist(), strict=True):
        h_active = h[:, :n]
        gates_h = torch.baddbmm(b_hh, h_active, w_hh)
        g = gates_in[:, o : o + n]
        rz = gates_h[..., : 2 * hidden].add_(g[..., : 2 * hidden]).sigmoid_()
        cand = gates_h[..., 2 * hidden :].mul_(rz[..., :hidden]).add_(g[..., 2 * hidden :]).tanh_()
        h[:, :n] = h_active.sub(cand).mul_(rz[..., hidden:]).add_(cand)
    out = torch.empty_like(h)
    out[:, order] = h
    return torch.cat([out[0], out[1]], dim=-1)


def make_evaluator() -> T2MEvaluator:
    evaluator = T2MEvaluator("t2m")
    modules = random_modules("t2m", seed=0)
    evaluator.movement_encoder.load_state_dict(modules["movement_encoder"].state_dict())
    evaluator.motion_encoder.load_state_dict(modules["motion_encoder"].state_dict())
    return evaluator


def random_lengths(n: int, gen: torch.Generator) -> Tensor:
    """Frame counts, multiples of 4 in [40, 196]."""
    return (
        torch.randint(MIN_FRAMES // UNIT_LENGTH, MAX_FRAMES // UNIT_LENGTH + 1, (n,), generator=gen)
        * UNIT_LENGTH
    )


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    evaluator = make_evaluator()
    encoder = evaluator.motion_encoder
    folded = fold_input_embedding(encoder)
    candidates = {
        "nn.GRU": lambda t, n: encoder.final_states(
            encoder.gru, encoder.input_emb(t), n, enforce_sorted=False
        ),
        "recurrence": lambda t, n: recurrence_states(encoder, t, n),
        "recurrence+fold": lambda t, n: recurrence_states(encoder, t, n, folded),
        "folded": lambda t, n: encoder.final_states(folded, t, n, enforce_sorted=False),
    }
    cases = {}
    for b in BATCHES:
        tokens_per = random_lengths(b, gen) // UNIT_LENGTH
        cases[b] = (torch.randn(b, MAX_FRAMES // UNIT_LENGTH, 512, generator=gen), tokens_per)
    n_motions = max(CHUNKS)
    frames = random_lengths(n_motions, gen)
    motions = torch.randn(n_motions, MAX_FRAMES, DATASETS["t2m"], generator=gen)
    motions *= (torch.arange(MAX_FRAMES)[None, :] < frames[:, None])[..., None]

    agreement = {}
    with torch.inference_mode():
        for b, (t, n) in cases.items():
            ref = candidates["nn.GRU"](t, n)
            agreement[b] = {
                k: float((f(t, n) - ref).abs().max()) for k, f in candidates.items() if k != "nn.GRU"
            }
        evaluator.embed(motions[:8], frames[:8])  # builds the folded GRU once

    gru_times = {(b, k): [] for b in BATCHES for k in candidates}
    embed_times = {c: [] for c in CHUNKS}
    with torch.inference_mode():
        for r in range(args.rounds):
            for b, (t, n) in cases.items():
                names = list(candidates)
                names = names[r % len(names) :] + names[: r % len(names)]
                for k in names:
                    gru_times[b, k].append(timed(lambda k=k, t=t, n=n: candidates[k](t, n)))
            for c in CHUNKS[r % len(CHUNKS) :] + CHUNKS[: r % len(CHUNKS)]:
                embed_times[c].append(timed(lambda c=c: evaluator.embed(motions, frames, chunk_size=c)))

    med = {key: statistics.median(v) for key, v in gru_times.items()}
    result = {
        "cpu": cpu_model(),
        "threads": args.threads,
        "rounds": args.rounds,
        "gru_speedup_vs_nn_gru": {
            b: {k: med[b, "nn.GRU"] / med[b, k] for k in candidates if k != "nn.GRU"} for b in BATCHES
        },
        "gru_max_abs_diff_vs_nn_gru": agreement,
        "embed_ms_per_motion_by_chunk": {
            c: 1000 * statistics.median(v) / n_motions for c, v in embed_times.items()
        },
    }
    best = min(CHUNKS, key=lambda c: statistics.median(embed_times[c]))
    result["embed_relative_to_best_chunk"] = {
        c: statistics.median(embed_times[c]) / statistics.median(embed_times[best]) for c in CHUNKS
    }
    print(f"CPU: {result['cpu']}, {args.threads} thread(s), median of {args.rounds} interleaved rounds")
    for b in BATCHES:
        speed = ", ".join(f"{k} x{v:.2f}" for k, v in result["gru_speedup_vs_nn_gru"][b].items())
        diff = ", ".join(f"{k} {v:.1e}" for k, v in agreement[b].items())
        print(f"GRU stage, batch {b:3d}: speed vs nn.GRU: {speed}; max |diff|: {diff}")
    for c in CHUNKS:
        rel = result["embed_relative_to_best_chunk"][c]
        print(f"embed, chunk {c:3d}: x{rel:.2f} the best chunk's time")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
