"""The evaluation protocol of motion tokenizers, shared by motion-rvq-eval and the training run's
final train-split figure.

Batches of `batch_size`, each motion's first `max_length` frames cropped to a multiple of 4,
de-normalised, joints recovered, root-relative L2 per joint, mean over joints, frame-weighted mean
over the split (`motion_rvq.metrics.MPJPE`); beside it PA-MPJPE per sequence and per frame and the
acceleration error (`motion_rvq.metrics.joint_errors`), in millimetres whatever the data's unit
(metres for HumanML3D, millimetres for KIT-ML). The motions are raw (read from their files) and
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
evaluators compute it), and the same for each error beside MPJPE. Depth, code statistics and
feature errors come from the first repeat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from datamodules.dataset import motion_path
from datamodules.npy import read_motion
from motion_rvq.evaluator import EMBED_DIM
from motion_rvq.features.layout import layout_for_dim
from motion_rvq.fid import DIVERSITY_PAIRS_SMALL as DIVERSITY_MIN
from motion_rvq.fid import diversity, fid, interval95
from motion_rvq.metrics import (
    JOINT_ERRORS,
    MPJPE,
    UNIT,
    bits_per_second,
    joint_errors,
    update_by_depth,
    update_joint_errors,
)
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
    """The motions the datamodule keeps for `split` (its length filters), raw from their files;
    memory-mapped where the datamodule maps its own (`data.mmap=true`: a split larger than memory,
    HumanML3D's train split for the final figure, is read crop by crop)."""
    if split not in SPLITS:
        raise EvalConfigError(f"split={split!r}: expected one of {', '.join(SPLITS)}")
    names = dm.kept_names(split)
    mmap = bool(getattr(dm, "mmap", False))
    motions = [
        np.asarray(read_motion(motion_path(dm.data_dir, name), mmap=mmap), dtype=np.float32) for name in names
    ]
    return SplitMotions(dm.splits[split], names, motions)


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
    tokenizer: Any,
    motions: list[np.ndarray],
    starts: np.ndarray,
    crops: np.ndarray,
    pad_to: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised (B, N, D) with the checkpoint's stats, mask (B, N), lengths (B,); N is the longest
    crop (or `pad_to`) padded to the ratio, zeros past each crop."""
    ratio = tokenizer.downsampling_ratio
    n = int(math.ceil(max(int(crops.max()), pad_to or 0) / ratio) * ratio)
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
    evaluator: Any = None,
    pad_to: int | None = None,
) -> dict[str, Any]:
    """One pass of the protocol over the motions, batched in `order`.

    Returns the joint errors (`JOINT_ERRORS`: mpjpe_mm, pa_mpjpe_mm, pa_mpjpe_frame_mm, accel_error_mm),
    num_frames and, when `details`: mpjpe_mm_by_depth, code counts per layer and the mean absolute
    error of the raw features per group. With `evaluator` (a `motion_rvq.evaluator.T2MEvaluator`)
    also "embeddings": (ground truth, reconstruction), each (len(order), 512) numpy, in `order`.

    `pad_to=None`: each batch is padded to its longest crop and reconstructed with its mask, which
    is each crop reconstructed alone (padding never leaks). `pad_to=L`: every batch is zero-padded
    to L frames and reconstructed whole, without a mask (MoMask's evaluation).
    """
    model, mean, std = tokenizer.model, tokenizer.mean, tokenizer.std
    layout = layout_for_dim(tokenizer.feature_dim)
    groups = {name: getattr(layout, name) for name in GROUPS}
    errors = {key: metric.to(tokenizer.device) for key, metric in joint_errors(tokenizer.feature_dim).items()}
    by_depth = [MPJPE(tokenizer.feature_dim).to(tokenizer.device) for _ in range(model.num_quantizers)]
    abs_errors = dict.fromkeys(groups, torch.zeros((), dtype=torch.float64))
    counts = [torch.zeros(tokenizer.num_embeddings, dtype=torch.float64) for _ in range(model.num_quantizers)]
    order = np.asarray([i for i in order if crops[i] > 0], dtype=np.int64)
    embeddings = _Embeddings(evaluator, frames=pad_to or EVAL_FRAMES) if evaluator is not None else None
    for begin in range(0, len(order), batch_size):
        rows = order[begin : begin + batch_size]
        x, mask, lengths = _batch(tokenizer, [motions[i] for i in rows], starts[rows], crops[rows], pad_to)
        use_mask = None if pad_to is not None or bool(mask.all()) else mask
        recon, _, _ = model(x.transpose(1, 2), use_mask)
        recon = recon.transpose(1, 2)
        update_joint_errors(errors.values(), recon, x, lengths, mean, std)
        if embeddings is not None:
            embeddings.add(x * std + mean, recon * std + mean, lengths, whole=pad_to is not None)
        if not details:
            continue
        tokens = update_by_depth(by_depth, model, x, use_mask, lengths, mean, std)
        for q, layer_tokens in enumerate(tokens):
            real = layer_tokens[layer_tokens >= 0]
            counts[q] += torch.bincount(real.cpu(), minlength=tokenizer.num_embeddings).double()
        abs_err = (recon * std + mean - (x * std + mean)).abs() * mask[..., None]
        for name, sl in groups.items():
            abs_errors[name] = abs_errors[name] + abs_err[..., sl].sum().detach().double().cpu()
    num_frames = errors["mpjpe_mm"].count
    frames = float(num_frames.clamp_min(1))
    out: dict[str, Any] = {key: float(metric.compute()) for key, metric in errors.items()}
    out["num_frames"] = int(num_frames)
    if embeddings is not None:
        out["embeddings"] = embeddings.result()
    if details:
        out["mpjpe_mm_by_depth"] = [float(metric.compute()) for metric in by_depth]
        out["counts"] = counts
        out["feature_mae"] = {
            name: float(abs_errors[name]) / (frames * (sl.stop - sl.start)) for name, sl in groups.items()
        }
    return out


class _Embeddings:
    """The evaluator's embeddings of ground truth and reconstruction, batch by batch (a few protocol
    batches embedded together: batching changes no embedding, and the GRU is faster in bulk).

    Inputs are zero-padded to `frames` (the loaders' 196): the last movement token of a motion
    reads 3 frames past its length, which are padding frames, or the convolution's own padding
    for a motion of exactly `frames`, as in those loaders."""

    def __init__(self, evaluator: Any, frames: int, bulk: int = 256) -> None:
        self.evaluator, self.frames, self.bulk = evaluator, frames, bulk
        self.pending: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.done: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])

    def add(self, truth: torch.Tensor, recon: torch.Tensor, lengths: torch.Tensor, whole: bool) -> None:
        """Raw (B, N, D) features -> the evaluator's input (`T2MEvaluator.inputs`). Ground truth is
        zero past each length; the reconstruction too unless `whole` (MoMask: the decoder's output
        on the padding stays)."""
        ev = self.evaluator
        self.pending.append(
            (ev.inputs(truth, lengths, self.frames), ev.inputs(recon, lengths, self.frames, whole), lengths)
        )
        if sum(len(p[2]) for p in self.pending) >= self.bulk:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        n = max(p[0].shape[1] for p in self.pending)
        pad = lambda t: torch.nn.functional.pad(t, (0, 0, 0, n - t.shape[1]))  # noqa: E731
        lengths = torch.cat([p[2] for p in self.pending])
        for i in range(2):
            x = torch.cat([pad(p[i]) for p in self.pending])
            self.done[i].append(self.evaluator.embed(x, lengths).cpu())
        self.pending = []

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        self._flush()
        return tuple(torch.cat(d).double().numpy() if d else np.zeros((0, EMBED_DIM)) for d in self.done)  # type: ignore[return-value]


def _drop_last(order: np.ndarray, batch_size: int) -> np.ndarray:
    """The loaders' drop_last: only whole batches, floor(N / batch_size) * batch_size motions."""
    return order[: len(order) // batch_size * batch_size]


def _distribution(embeddings: tuple[np.ndarray, np.ndarray], seed: list[int]) -> dict[str, Any]:
    """One repeat's FID (ground truth vs reconstruction) and Diversity of each (None when there are
    too few samples: Diversity needs more than 100). Both Diversities use the same random pairs, so
    that their difference is the tokenizer's alone."""
    truth, recon = embeddings
    out: dict[str, Any] = {"fid": fid(truth, recon)}
    enough = len(recon) > DIVERSITY_MIN
    out["diversity"] = diversity(recon, np.random.default_rng(seed)) if enough else None
    out["diversity_real"] = diversity(truth, np.random.default_rng(seed)) if enough else None
    return out


def _summarise(values: list[Any]) -> tuple[float | None, float | None]:
    if any(v is None for v in values):
        return None, None
    return float(np.mean(values)), interval95(values)


def evaluate_motions(
    tokenizer: Any,
    motions: list[np.ndarray],
    *,
    max_length: int = 196,
    batch_size: int = 32,
    repeats: int = 20,
    crop: str = "first",
    seed: int = 0,
    protocol: str = "mpjpe",
    evaluator: Any = None,
) -> dict[str, Any]:
    """The eval.json figures of raw motions [(T_i, D)] under `tokenizer` (see the module docstring).

    protocol="mpjpe": the joint errors by `crop`. "momask" / "t2mgpt" (need `evaluator`): FID and
    Diversity by the text-to-motion evaluation loader, the joint errors on the same crops.
    """
    if protocol not in PROTOCOLS:
        raise EvalConfigError(f"eval.protocol={protocol!r}: expected one of {', '.join(PROTOCOLS)}")
    if crop not in CROPS:
        raise EvalConfigError(f"crop={crop!r}: expected one of {', '.join(CROPS)}")
    for key, value in (("batch_size", batch_size), ("repeats", repeats)):
        if int(value) < 1:
            raise EvalConfigError(f"{key}={value}: expected an integer >= 1")
    loader = protocol != "mpjpe"
    if loader and evaluator is None:
        raise EvalConfigError(
            f"eval.protocol={protocol} needs the text-to-motion evaluator: evaluator.dir=<its checkpoints/ folder>"
        )
    crop = "random" if loader else crop
    lengths = np.asarray([len(m) for m in motions], dtype=np.int64)
    usable = int((lengths >= UNIT).sum())
    if loader and usable < int(batch_size):
        raise EvalConfigError(
            f"eval.protocol={protocol} evaluates whole batches of batch_size={batch_size} (the loader drops "
            f"the last incomplete one) but the split has only {usable} motions of at least {UNIT} frames: "
            "evaluate a larger split"
        )
    per_repeat: dict[str, list[Any]] = {key: [] for key in (*JOINT_ERRORS, *DISTRIBUTION)}
    first = None
    for r in range(int(repeats)):
        rng = np.random.default_rng([int(seed), r])
        starts, crops = (
            first_crops(lengths, max_length) if crop == "first" else random_crops(lengths, max_length, rng)
        )
        if loader:  # shuffle=True, drop_last=True, every repeat
            order = _drop_last(rng.permutation(np.flatnonzero(lengths >= UNIT)), int(batch_size))
        else:
            order = np.arange(len(motions)) if r == 0 else rng.permutation(len(motions))
        result = run_protocol(
            tokenizer, motions, starts, crops, order, int(batch_size), details=r == 0,
            evaluator=evaluator if loader else None, pad_to=max_length if protocol == "momask" else None,
        )  # fmt: skip
        if loader:
            result.update(_distribution(result.pop("embeddings"), [int(seed), r, 1]))
        first = result if r == 0 else first
        for key in per_repeat:
            per_repeat[key].append(result.get(key))
    assert first is not None
    ratio = tokenizer.downsampling_ratio
    tokens_per_second = tokenizer.fps / ratio
    counts = first["counts"]
    errors = {}
    for key in JOINT_ERRORS:
        errors[key] = float(np.mean(per_repeat[key]))
        errors[f"{key}_ci95"] = interval95(per_repeat[key])
    out = {
        **errors,
        "mpjpe_mm_repeats": per_repeat["mpjpe_mm"],
        "mpjpe_mm_by_depth": first["mpjpe_mm_by_depth"],
        "perplexity": [float(code_perplexity(c)) for c in counts],
        "usage": [float(code_usage(c)) for c in counts],
        "bits_per_second": bits_per_second(
            tokenizer.num_quantizers, tokenizer.num_embeddings, tokenizer.fps, ratio
        ),
        "tokens_per_second": tokens_per_second,
        "feature_mae": first["feature_mae"],
        "num_motions": usable,
        "num_frames": first["num_frames"],
        "repeats": int(repeats),
        "protocol": protocol,
        "crop": crop,
        "batch_size": int(batch_size),
        "num_quantizers": tokenizer.num_quantizers,
        "num_embeddings": tokenizer.num_embeddings,
        "downsampling_ratio": ratio,
        "fps": tokenizer.fps,
        "note": NOTES[protocol if loader else crop],
    }
    if loader:
        for key in DISTRIBUTION:
            out[key], out[f"{key}_ci95"] = _summarise(per_repeat[key])
        out["fid_repeats"] = per_repeat["fid"]
        out["samples_per_repeat"] = len(order)
        out["drop_last"] = True
        out["max_length"] = int(max_length)
        out["evaluator_dataset"] = evaluator.dataset
        if out["diversity"] is None:
            out["diversity_note"] = (
                f"Diversity needs more than {DIVERSITY_MIN} samples per repeat; this split gives {len(order)}"
            )
    return out


PROTOCOLS = ("mpjpe", "momask", "t2mgpt")
EVAL_FRAMES = 196  # the evaluation loaders' padded length (max_motion_length)
DISTRIBUTION = ("fid", "diversity", "diversity_real")
NOTES = {
    "first": (
        "crop=first: whole motions from frame 0 (length rounded down to a multiple of 4); repeats only "
        "reshuffle the batches, which cannot change a deterministic eval-mode model's per-motion errors, "
        "so mpjpe_mm_ci95 is ~0 by construction"
    ),
    "random": (
        "crop=random: each repeat draws random crops (start, length rounded down to a multiple of 4, "
        "one unit shorter with probability 1/3); mpjpe_mm_ci95 = 1.96 std / sqrt(repeats) over those crops"
    ),
    "momask": (
        "protocol=momask: MoMask's evaluation loader each repeat (random crops as crop=random, shuffled, "
        "whole batches only); each batch zero-padded to max_length and reconstructed whole, the "
        "reconstruction's padding left as decoded; FID and Diversity of the evaluator's embeddings, the "
        "joint errors on the same crops; _ci95 = 1.96 std / sqrt(repeats)"
    ),
    "t2mgpt": (
        "protocol=t2mgpt: the same loader, each crop reconstructed alone and zero-padded (T2M-GPT); FID "
        "and Diversity of the evaluator's embeddings, the joint errors on the same crops; "
        "_ci95 = 1.96 std / sqrt(repeats)"
    ),
}
