"""Evaluators of the real architecture and file format with random weights, for tests and
benchmarks (the real weights are the user's download)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from motion_rvq.evaluator.files import EvaluatorFiles, evaluator_files
from motion_rvq.evaluator.modules import (
    CHECKPOINT_FILE,
    CONTACT_DIMS,
    DATASETS,
    META_DIR,
    META_STD_FACTOR,
    EvaluatorError,
    MotionEncoderBiGRUCo,
    MovementConvEncoder,
    TextEncoderBiGRUCo,
)
from motion_rvq.features.layout import layout_for_dim


# --------------------------------------------------------------------------- random evaluators
def random_modules(dataset: str = "t2m", seed: int = 0) -> dict[str, nn.Module]:
    """The three modules of a `dataset` evaluator with random weights from `seed`.

    Linear/Conv weights Xavier-normal (as the original initialises them), biases N(0, 0.1) rather
    than zero so that padding that leaks through a bias shows up, LayerNorm weights 1 + N(0, 0.1).
    The global RNG is left as it was.
    """
    if dataset not in DATASETS:
        raise EvaluatorError(f"evaluator dataset {dataset!r}: expected one of {', '.join(DATASETS)}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        modules = {
            "text_encoder": TextEncoderBiGRUCo(),
            "motion_encoder": MotionEncoderBiGRUCo(),
            "movement_encoder": MovementConvEncoder(DATASETS[dataset] - CONTACT_DIMS),
        }
        for module in modules.values():
            for m in module.modules():
                if isinstance(m, nn.Linear | nn.Conv1d):
                    nn.init.xavier_normal_(m.weight)
                    nn.init.normal_(m.bias, std=0.1)
                elif isinstance(m, nn.LayerNorm):
                    nn.init.normal_(m.weight, 1.0, 0.1)
                    nn.init.normal_(m.bias, std=0.1)
    return modules


def save_random_evaluator(
    path: str | os.PathLike, dataset: str = "t2m", seed: int = 0, legacy: bool = False
) -> None:
    """Write a random `dataset` evaluator to `path` in the real finest.tar format.

    The top-level dict holds text_encoder, motion_encoder, movement_encoder, opt_text_encoder and
    opt_motion_encoder (Adam states, unstepped: the file is ~87 MB), epoch and iter. legacy: torch's
    pre-zip format (_use_new_zipfile_serialization=False).
    """
    modules = random_modules(dataset, seed)
    checkpoint = {key: m.state_dict() for key, m in modules.items()}
    for key in ("text_encoder", "motion_encoder"):
        checkpoint[f"opt_{key}"] = torch.optim.Adam(modules[key].parameters(), lr=1e-4).state_dict()
    checkpoint["epoch"], checkpoint["iter"] = 0, 0
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, path, _use_new_zipfile_serialization=not legacy)


def random_meta_stats(dataset: str = "t2m", seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A (mean, std) pair shaped like an evaluator's meta: std constant per feature group (as the
    dataset's Std.npy is), divided by 25 on the root and contact dims."""
    dim = DATASETS[dataset]
    rng = np.random.default_rng(seed)
    mean = rng.normal(0.0, 0.5, dim).astype(np.float32)
    std = np.empty(dim, dtype=np.float32)
    for sl in layout_for_dim(dim).groups().values():
        std[sl] = rng.uniform(0.3, 1.5)
    return mean, evaluator_meta_std(std)


def evaluator_meta_std(dataset_std: np.ndarray) -> np.ndarray:
    """The evaluator's meta std for a dataset Std: root and contact dims divided by 25."""
    std = np.array(dataset_std, dtype=np.float32)
    layout = layout_for_dim(len(std))
    std[layout.root] /= META_STD_FACTOR
    std[layout.contacts] /= META_STD_FACTOR
    return std


def write_random_evaluator_dir(
    root: str | os.PathLike,
    dataset: str = "t2m",
    seed: int = 0,
    legacy: bool = False,
    data_mean: np.ndarray | None = None,
    data_std: np.ndarray | None = None,
) -> EvaluatorFiles:
    """A checkpoints/ folder as users download it, for one random `dataset` evaluator.

    Writes <root>/<dataset>/text_mot_match/model/finest.tar and
    <root>/<dataset>/Comp_v6_KLD005/meta/{mean,std}.npy. With data_mean/data_std (a dataset's
    Mean/Std), the meta is derived from them as the real one is (mean as is, std / 25 on the root and
    contact dims); otherwise random (`random_meta_stats`).
    """
    root = Path(root)
    save_random_evaluator(root / dataset / CHECKPOINT_FILE, dataset, seed, legacy)
    mean, std = random_meta_stats(dataset, seed)
    if data_mean is not None:
        mean = np.asarray(data_mean, dtype=np.float32)
    if data_std is not None:
        std = evaluator_meta_std(data_std)
    meta = root / dataset / META_DIR
    meta.mkdir(parents=True, exist_ok=True)
    np.save(meta / "mean.npy", mean, allow_pickle=False)
    np.save(meta / "std.npy", std, allow_pickle=False)
    return evaluator_files(root, dataset=dataset)
