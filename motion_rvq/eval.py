"""`motion-rvq-eval ckpt_path=P [overrides]` (and `python -m motion_rvq.eval`): conf/eval.yaml.

Evaluates a checkpoint on a split (default test) by the published tokenizer protocol
(shared/spec/humanml3d.md): batches of `batch_size`, each motion's first `data.max_length` frames
cropped to a multiple of 4, de-normalised, joints recovered, root-relative L2 per joint, mean
over joints, frame-weighted mean over the split. The split's motions are those the datamodule
keeps for validation (its length filters), read RAW from their files and normalised with the
CHECKPOINT's Mean/Std: the data directory's Mean.npy/Std.npy never enter the numbers.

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

The data. `motion-rvq-eval ckpt_path=P` evaluates on the data P was trained on: the `data` of
its run's config.yaml (beside the checkpoint or one level up), with any `data.key=value` of the
command line on top; `data=NAME` on the command line chooses other data. Without a run config
it falls back to data=demo and says so. eval.json and the summary line name the data and split.

Writes `eval.json` (atomically) in the run dir and prints one summary line.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from motion_rvq.train import CONFIG_DIR

SPLITS = ("train", "val", "test")
CROPS = ("first", "random")
UNIT = 4  # the protocol's length multiple
GROUPS = ("root", "ric", "rot6d", "velocity", "contacts")


class EvalConfigError(ValueError):
    """A missing or bad eval/tokenize setting."""


# --------------------------------------------------------------------------- config helpers
def require(cfg: DictConfig, key: str, example: str, command: str) -> str:
    """cfg[key] as a string, or an error saying how to pass it."""
    value = cfg.get(key)
    if value is None or str(value).strip() == "":
        raise EvalConfigError(f"{key} is required: {command} {key}={example} [overrides]")
    return str(value)


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; anything else as torch names it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_datamodule(cfg: DictConfig) -> Any:
    """The configured MotionDataModule, its directory built when it has a builder.

    `cfg.data` is checked first (config_checks.check_data): a data_dir whose parent does not
    exist is one ConfigError naming data.data_dir, before anything is built.
    """
    from hydra.utils import instantiate

    from motion_rvq.config_checks import check_data

    check_data(cfg)
    dm = instantiate(cfg.data, _convert_="all")
    dm.prepare_data()
    return dm


@dataclass(frozen=True)
class DataChoice:
    """Which data a command reads (`name`: demo, synthetic, humanml3d, ...) and how it was chosen."""

    name: str
    source: str


def override_keys(overrides: Sequence[str]) -> list[str]:
    """The config keys that command-line overrides set (`+`, `++`, `~` dropped), hydra.* left out."""
    keys = [item.split("=", 1)[0].lstrip("+~") for item in overrides]
    return [key for key in keys if not key.startswith("hydra.")]


def choose_data(
    cfg: DictConfig, tokenizer: Any, overrides: Sequence[str] | None, choice: str | None = None
) -> tuple[DictConfig, DataChoice]:
    """The config whose `data` an eval or tokenize run reads, and which data that is.

    `overrides` are the command line's (Hydra's task overrides). With `data=NAME` among them, or
    None (an in-process caller composed the config it means), `cfg.data` as it is. Otherwise the
    data the checkpoint was trained on, with the command line's `data.key=value` settings on top:
    the `data` that motion-rvq-train saves in the checkpoint, or for an older checkpoint the `data`
    of its run's config.yaml (`find_run_config`). Without either, `cfg.data`
    (eval.yaml's default, data=demo) and a warning that says so. `choice`: the data group option
    Hydra composed (its runtime choice), for the name.
    """
    import logging

    from motion_rvq.inference import data_label, find_run_config

    keys = None if overrides is None else override_keys(overrides)
    own_name = data_label(cfg.data, choice)
    if keys is None or "data" in keys:
        return cfg, DataChoice(own_name, "as given" if keys is None else "data= on the command line")
    saved = tokenizer.config.get("data")
    if isinstance(saved, dict):  # written by motion-rvq-train into the checkpoint itself
        name = str(tokenizer.config.get("data_name") or own_name)
        return _with_data(cfg, saved, keys), DataChoice(name, "the checkpoint's training data")
    run = find_run_config(tokenizer)  # a checkpoint of an older version: its run's config.yaml
    if run is None:
        logging.getLogger(__name__).warning(
            "no config.yaml of the training run beside %s (or one level up): reading data=%s, the "
            "default; pass data=... for the data the checkpoint was trained on",
            tokenizer.ckpt_path,
            own_name,
        )
        return cfg, DataChoice(own_name, "the default: no run config.yaml found beside the checkpoint")
    data = OmegaConf.to_container(run.config.data, resolve=True)
    return _with_data(cfg, data, keys), DataChoice(
        run.data_name, f"the checkpoint's training data, from {run.path}"
    )


def _with_data(cfg: DictConfig, data: dict[str, Any], keys: Sequence[str]) -> DictConfig:
    """`cfg` with `data` as its data section, the command line's `data.key=value` on top."""
    data = OmegaConf.create(data)
    for key in keys:
        if key.startswith("data."):
            OmegaConf.update(data, key[len("data.") :], OmegaConf.select(cfg, key), force_add=True)
    chosen = cfg.copy()
    with open_dict(chosen):
        chosen.data = data
    return chosen


def describe_data(name: str, data_dir: str | Path, source: str, split: str) -> str:
    """'data=synthetic (/abs/dir; the checkpoint's training data, from ...), test split', for output lines."""
    return f"data={name} ({data_dir}; {source}), {split} split"


@dataclass
class SplitMotions:
    """Raw (not normalised) motions of a split: names and (T_i, D) float32 arrays."""

    split: str
    names: list[str]
    motions: list[np.ndarray]


def read_eval_split(dm: Any, split: str) -> SplitMotions:
    """The motions the datamodule keeps for `split` (its length filters), raw from their files."""
    from datamodules.dataset import motion_path, read_motion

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
class _Sums:
    """Running double-precision sums keyed by name."""

    def __init__(self) -> None:
        self.values: dict[str, torch.Tensor] = {}

    def add(self, key: str, value: torch.Tensor) -> None:
        value = value.detach().double().cpu()
        self.values[key] = self.values[key] + value if key in self.values else value

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.values[key]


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
    from motion_rvq.features.layout import layout_for_dim
    from motion_rvq.metrics import mpjpe_sums

    model, mean, std = tokenizer.model, tokenizer.mean, tokenizer.std
    layout = layout_for_dim(tokenizer.feature_dim)
    groups = {name: getattr(layout, name) for name in GROUPS}
    sums = _Sums()
    counts = [torch.zeros(tokenizer.num_embeddings, dtype=torch.float64) for _ in range(model.num_quantizers)]
    order = np.asarray([i for i in order if crops[i] > 0], dtype=np.int64)
    for begin in range(0, len(order), batch_size):
        rows = order[begin : begin + batch_size]
        x, mask, lengths = _batch(tokenizer, [motions[i] for i in rows], starts[rows], crops[rows])
        use_mask = None if bool(mask.all()) else mask
        recon, _, _ = model(x.transpose(1, 2), use_mask)
        recon = recon.transpose(1, 2)
        err, frames = mpjpe_sums(recon, x, lengths, mean, std)
        sums.add("mpjpe", err)
        sums.add("frames", frames)
        if not details:
            continue
        tokens = model.encode_to_tokens(x.transpose(1, 2), use_mask)
        for k in range(1, model.num_quantizers + 1):
            rec_k = model.decode_from_tokens(tokens[:k])[..., : x.shape[1]].transpose(1, 2)
            sums.add(f"mpjpe_depth{k}", mpjpe_sums(rec_k, x, lengths, mean, std)[0])
        for q, layer_tokens in enumerate(tokens):
            real = layer_tokens[layer_tokens >= 0]
            counts[q] += torch.bincount(real.cpu(), minlength=tokenizer.num_embeddings).double()
        abs_err = (recon * std + mean - (x * std + mean)).abs() * mask[..., None]
        for name, sl in groups.items():
            sums.add(f"mae_{name}", abs_err[..., sl].sum())
    frames = float(sums["frames"].clamp_min(1))
    out: dict[str, Any] = {
        "mpjpe_mm": 1000 * float(sums["mpjpe"]) / frames,
        "num_frames": int(sums["frames"]),
    }
    if details:
        out["mpjpe_mm_by_depth"] = [
            1000 * float(sums[f"mpjpe_depth{k}"]) / frames for k in range(1, model.num_quantizers + 1)
        ]
        out["counts"] = counts
        out["feature_mae"] = {
            name: float(sums[f"mae_{name}"]) / (frames * (sl.stop - sl.start)) for name, sl in groups.items()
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
    from motion_rvq.metrics import bits_per_second
    from motion_rvq.model.quantizer import code_perplexity, code_usage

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


def run_eval(
    cfg: DictConfig,
    run_dir: str | Path,
    overrides: Sequence[str] | None = None,
    data_choice: str | None = None,
) -> dict[str, Any]:
    """Evaluate as `cfg` says; writes and returns eval.json's contents.

    `overrides`: the command line's; without `data=` among them the checkpoint's own training
    data is evaluated (`choose_data`). None: `cfg.data` as composed.
    """
    from datamodules.io import save_json_atomic
    from motion_rvq.inference import load_tokenizer

    ckpt_path = require(cfg, "ckpt_path", "PATH/TO/last.ckpt", "motion-rvq-eval")
    tokenizer = load_tokenizer(ckpt_path, map_location=resolve_device(str(cfg.get("device", "auto"))))
    cfg, data = choose_data(cfg, tokenizer, overrides, data_choice)
    dm = make_datamodule(cfg)
    split = read_eval_split(dm, str(cfg.split))
    if dm.feature_dim != tokenizer.feature_dim:
        raise EvalConfigError(
            f"data {dm.data_dir} has {dm.feature_dim} features per frame, but the checkpoint {ckpt_path} was "
            f"trained on {tokenizer.feature_dim}: evaluate it on matching data (data=...)"
        )
    result = evaluate_motions(
        tokenizer,
        split.motions,
        max_length=int(dm.max_length),
        batch_size=int(cfg.batch_size),
        repeats=int(cfg.repeats),
        crop=str(cfg.crop),
        seed=int(cfg.seed),
    )
    result.update(
        split=str(cfg.split),
        split_file=split.split,
        data=data.name,
        data_source=data.source,
        data_dir=str(dm.data_dir),
        ckpt_path=str(ckpt_path),
        normalization="checkpoint",
    )
    save_json_atomic(Path(run_dir) / "eval.json", result)
    return result


def fail(command: str, error: Exception, run_dir: Path) -> None:
    """Exit 1 with one line on stderr; the traceback goes to run_dir/error.log."""
    from motion_rvq.train import report_failure

    report_failure(command, error, run_dir)
    sys.exit(1)


def _summary(result: dict[str, Any], run_dir: Path) -> str:
    return (
        f"motion-rvq-eval: {describe_data(result['data'], result['data_dir'], result['data_source'], result['split'])}: "
        f"{result['num_motions']} motions, {result['num_frames']} "
        f"frames: MPJPE {result['mpjpe_mm']:.2f} mm (+/- {result['mpjpe_mm_ci95']:.2f}, {result['repeats']} "
        f"repeats, crop={result['crop']}), by depth "
        + " ".join(f"{v:.1f}" for v in result["mpjpe_mm_by_depth"])
        + f", {result['bits_per_second']:.0f} bit/s -> {run_dir / 'eval.json'}"
    )


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="eval")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    from motion_rvq.train import quiet_lightning_tips

    quiet_lightning_tips()
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        result = run_eval(cfg, run_dir, list(hydra_cfg.overrides.task), hydra_cfg.runtime.choices.get("data"))
    except Exception as e:
        fail("motion-rvq-eval", e, run_dir)
    print(_summary(result, run_dir))
    return result["mpjpe_mm"]


def cli() -> None:
    """`motion-rvq-eval`: the command line's keys checked (one line per mistake), then the Hydra app."""
    from motion_rvq.config_checks import checked_hydra_main

    checked_hydra_main("motion-rvq-eval", CONFIG_DIR, "eval", main)


if __name__ == "__main__":
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    cli()
