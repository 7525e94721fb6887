"""The evaluation protocol of motion tokenizers, shared by motion-rvq-eval and the training run's
final train-split figure.

Batches of `batch_size`, each motion's first `max_length` frames cropped to a multiple of 4,
de-normalised, joints recovered, root-relative L2 per joint, mean over joints, frame-weighted mean
over the split (`motion_rvq.metrics.MPJPE`). The motions are raw (read from their files) and
normalised with the CHECKPOINT's Mean/Std: a data directory's Mean.npy/Std.npy never enter the
numbers.

Repeats. The literature repeats the evaluation 20 times and reports a mean and 95% interval;
its variance comes from the evaluation loader's random crops. Here:
  crop=first (default): whole motions from their first frame; each repeat reshuffles which
      motions share a batch (seed + repeat). The model is deterministic in eval mode and padding
      never leaks, so every repeat gives the same MPJPE up to float rounding: the interval is ~0
      and only says that batching does not matter. mpjpe_mm then equals the validation MPJPE.
  crop=random: each repeat draws, per motion, a random start and a length rounded down to a
      multiple of 4 (one unit shorter with probability 1/3), as the text-to-motion evaluation
      loaders do; the interval then reflects that cropping.
The half-width is 1.96 * std / sqrt(repeats) over the repeats' MPJPEs (std with ddof=0, as those
evaluators compute it). Depth, code statistics and feature errors come from the first repeat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from datamodules.dataset import motion_path
from datamodules.npy import read_motion
from motion_rvq.features.layout import layout_for_dim
from motion_rvq.metrics import MPJPE, UNIT, bits_per_second, update_by_depth
from motion_rvq.model.quantizer import code_perplexity, code_usage

SPLITS = ("train", "val", "test")
CROPS = ("first", "random")
GROUPS = ("root", "ric", "rot6d", "velocity", "contacts")


class EvalConfigError(ValueError):
    """A missing or bad eval/tokenize setting."""


@dataclass
class SplitMotions:
    """Raw (not normalised) motions of a split: names and (T_i, D) float32 arrays."""

    split: str
    names: list[str]
    motions: list[np.ndarray]


def read_eval_split(dm: Any, split: str) -> SplitMotions:
    """The motions the datamodule keeps for `split` (its length filters), raw from their files."""
    if split not in SPLITS:
        raise EvalConfigError(f"split={split!r}: expected one of {', '.join(SPLITS)}")
    dataset = dm.dataset(split)
    motions = [
        np.asarray(read_motion(motion_path(dm.data_dir, name)), dtype=np.float32) for name in dataset.names
    ]
    return SplitMotions(dm.splits[split], list(dataset.names), motions)


# --------------------------------------------------------------------------- crops
def first_crops(lengths: np.ndarray, max_length: int) -> tuple[np.ndarray, np.ndarray]:
    """(start, length) per motion: from frame 0, min(T, max_length) rounded down to a multiple of 4."""
    crop = np.minimum(lengths, max_length) // UNIT * UNIT
    return np.zeros_like(crop), crop


def random_crops(
    lengths: np.ndarray, max_length: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(start, length) per motion as the text-to-motion evaluation loaders draw them.

    length: min(T, max_length) rounded down to a multiple of 4, one unit less with probability
    1/3 (never below one unit); start uniform in [0, T - length].
    """
    base = np.minimum(lengths, max_length) // UNIT
    shorter = rng.random(len(lengths)) < 1 / 3
    crop = np.maximum(base - shorter.astype(np.int64), np.minimum(base, 1)) * UNIT
    start = np.floor(rng.random(len(lengths)) * (lengths - crop + 1)).astype(np.int64)
    return start, crop


# --------------------------------------------------------------------------- the evaluation
def _batch(
    tokenizer: Any, motions: list[np.ndarray], starts: np.ndarray, crops: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised (B, N, D) with the checkpoint's stats, mask (B, N), lengths (B,); N padded to the ratio."""
    ratio = tokenizer.downsampling_ratio
    n = int(math.ceil(int(crops.max()) / ratio) * ratio)
    x = torch.zeros(len(motions), n, tokenizer.feature_dim, device=tokenizer.device)
    for i, (m, s, c) in enumerate(zip(motions, starts, crops, strict=True)):
        x[i, :c] = tokenizer.normalize(torch.from_numpy(m[s : s + c]))
    lengths = torch.as_tensor(crops, dtype=torch.long, device=tokenizer.device)
    mask = torch.arange(n, device=x.device)[None, :] < lengths[:, None]
    return x, mask, lengths


@torch.no_grad()
def run_protocol(
    tokenizer: Any,
    motions: list[np.ndarray],
    starts: np.ndarray,
    crops: np.ndarray,
    order: np.ndarray,
    batch_size: int,
    details: bool,
) -> dict[str, Any]:
    """One pass of the protocol over the motions, batched in `order`.

    Returns mpjpe_mm, num_frames and, when `details`: mpjpe_mm_by_depth, code counts per layer
    and the mean absolute error of the raw features per group.
    """
    model, mean, std = tokenizer.model, tokenizer.mean, tokenizer.std
    layout = layout_for_dim(tokenizer.feature_dim)
    groups = {name: getattr(layout, name) for name in GROUPS}
    mpjpe = MPJPE().to(tokenizer.device)
    by_depth = [MPJPE().to(tokenizer.device) for _ in range(model.num_quantizers)]
    abs_errors = dict.fromkeys(groups, torch.zeros((), dtype=torch.float64))
    counts = [torch.zeros(tokenizer.num_embeddings, dtype=torch.float64) for _ in range(model.num_quantizers)]
    order = np.asarray([i for i in order if crops[i] > 0], dtype=np.int64)
    for begin in range(0, len(order), batch_size):
        rows = order[begin : begin + batch_size]
        x, mask, lengths = _batch(tokenizer, [motions[i] for i in rows], starts[rows], crops[rows])
        use_mask = None if bool(mask.all()) else mask
        recon, _, _ = model(x.transpose(1, 2), use_mask)
        recon = recon.transpose(1, 2)
        mpjpe.update(recon, x, lengths, mean, std)
        if not details:
            continue
        tokens = update_by_depth(by_depth, model, x, use_mask, lengths, mean, std)
        for q, layer_tokens in enumerate(tokens):
            real = layer_tokens[layer_tokens >= 0]
            counts[q] += torch.bincount(real.cpu(), minlength=tokenizer.num_embeddings).double()
        abs_err = (recon * std + mean - (x * std + mean)).abs() * mask[..., None]
        for name, sl in groups.items():
            abs_errors[name] = abs_errors[name] + abs_err[..., sl].sum().detach().double().cpu()
    frames = float(mpjpe.frames.clamp_min(1))
    out: dict[str, Any] = {"mpjpe_mm": float(mpjpe.compute()), "num_frames": int(mpjpe.frames)}
    if details:
        out["mpjpe_mm_by_depth"] = [float(metric.compute()) for metric in by_depth]
        out["counts"] = counts
        out["feature_mae"] = {
            name: float(abs_errors[name]) / (frames * (sl.stop - sl.start)) for name, sl in groups.items()
        }
    return out


def interval95(values: list[float]) -> float:
    """Half-width 1.96 * std / sqrt(n) (std with ddof=0, as the text-to-motion evaluators compute it)."""
    if len(values) < 2:
        return 0.0
    return float(1.96 * np.std(values) / math.sqrt(len(values)))


def evaluate_motions(
    tokenizer: Any,
    motions: list[np.ndarray],
    *,
    max_length: int = 196,
    batch_size: int = 32,
    repeats: int = 20,
    crop: str = "first",
    seed: int = 0,
) -> dict[str, Any]:
    """The eval.json figures of raw motions [(T_i, D)] under `tokenizer` (see the module docstring)."""
    if crop not in CROPS:
        raise EvalConfigError(f"crop={crop!r}: expected one of {', '.join(CROPS)}")
    for key, value in (("batch_size", batch_size), ("repeats", repeats)):
        if int(value) < 1:
            raise EvalConfigError(f"{key}={value}: expected an integer >= 1")
    lengths = np.asarray([len(m) for m in motions], dtype=np.int64)
    per_repeat, first = [], None
    for r in range(int(repeats)):
        rng = np.random.default_rng([int(seed), r])
        starts, crops = (
            first_crops(lengths, max_length) if crop == "first" else random_crops(lengths, max_length, rng)
        )
        order = np.arange(len(motions)) if r == 0 else rng.permutation(len(motions))
        result = run_protocol(tokenizer, motions, starts, crops, order, int(batch_size), details=r == 0)
        first = result if r == 0 else first
        per_repeat.append(result["mpjpe_mm"])
    assert first is not None
    ratio = tokenizer.downsampling_ratio
    tokens_per_second = tokenizer.fps / ratio
    counts = first["counts"]
    return {
        "mpjpe_mm": float(np.mean(per_repeat)),
        "mpjpe_mm_ci95": interval95(per_repeat),
        "mpjpe_mm_repeats": per_repeat,
        "mpjpe_mm_by_depth": first["mpjpe_mm_by_depth"],
        "perplexity": [float(code_perplexity(c)) for c in counts],
        "usage": [float(code_usage(c)) for c in counts],
        "bits_per_second": bits_per_second(
            tokenizer.num_quantizers, tokenizer.num_embeddings, tokenizer.fps, ratio
        ),
        "tokens_per_second": tokens_per_second,
        "feature_mae": first["feature_mae"],
        "num_motions": int((lengths >= UNIT).sum()),
        "num_frames": first["num_frames"],
        "repeats": int(repeats),
        "crop": crop,
        "batch_size": int(batch_size),
        "num_quantizers": tokenizer.num_quantizers,
        "num_embeddings": tokenizer.num_embeddings,
        "downsampling_ratio": ratio,
        "fps": tokenizer.fps,
        "note": (
            "crop=first: whole motions from frame 0 (length rounded down to a multiple of 4); repeats only "
            "reshuffle the batches, which cannot change a deterministic eval-mode model's per-motion errors, "
            "so mpjpe_mm_ci95 is ~0 by construction"
            if crop == "first"
            else "crop=random: each repeat draws random crops (start, length rounded down to a multiple of 4, "
            "one unit shorter with probability 1/3); mpjpe_mm_ci95 = 1.96 std / sqrt(repeats) over those crops"
        ),
    }
