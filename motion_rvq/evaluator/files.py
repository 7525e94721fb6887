"""Finding the user's evaluator files, loading them safely and strictly, and checking its meta
stats against the data's; see `motion_rvq.evaluator`."""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from motion_rvq.evaluator.modules import (
    CHECKPOINT_FILE,
    CONTACT_DIMS,
    DATASETS,
    META_DIR,
    META_STD_FACTOR,
    MODULE_KEYS,
    MOVEMENT_DIM,
    EvaluatorError,
    MotionEncoderBiGRUCo,
    MovementConvEncoder,
    T2MEvaluator,
    listed,
)
from motion_rvq.features.layout import layout_for_dim

_UNSUPPORTED_GLOBAL = re.compile(r"Unsupported global: GLOBAL (\S+)")


# --------------------------------------------------------------------------- finding the files
@dataclass
class EvaluatorFiles:
    """Where an evaluator's weights and meta stats are; dataset None until the weights are read."""

    checkpoint: Path
    mean: Path
    std: Path
    dataset: str | None


def evaluator_files(
    dir: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    mean_path: str | os.PathLike | None = None,
    std_path: str | os.PathLike | None = None,
    dataset: str = "auto",
    feature_dim: int | None = None,
) -> EvaluatorFiles:
    """The evaluator's files under the user's checkpoints/ folder `dir`, explicit paths overriding.

    dataset "auto" picks t2m for feature_dim 263 and kit for 251; without a feature_dim, the one
    dataset folder under `dir` that holds a finest.tar, or (explicit checkpoint) the weights decide.
    Without `dir`, the meta stats are looked for beside the checkpoint, in its
    <dataset>/Comp_v6_KLD005/meta. Every file must exist.
    """
    if dataset != "auto" and dataset not in DATASETS:
        raise EvaluatorError(f"evaluator.dataset={dataset!r}: expected auto, {' or '.join(DATASETS)}")
    if dir is None and checkpoint is None:
        raise EvaluatorError(
            "evaluator: set evaluator.dir (the checkpoints/ folder holding t2m/ or kit/) or evaluator.checkpoint"
        )
    by_dim = {dim: name for name, dim in DATASETS.items()}
    if feature_dim is not None:
        wanted = by_dim.get(int(feature_dim))
        if wanted is None:
            raise EvaluatorError(
                f"evaluator: feature_dim {feature_dim} has no T2M evaluator (263 = t2m, HumanML3D; 251 = kit, KIT-ML)"
            )
        if dataset not in ("auto", wanted):
            raise EvaluatorError(
                f"evaluator.dataset={dataset} expects {DATASETS[dataset]}-dim features, but the motions have "
                f"{feature_dim} ({wanted})"
            )
        dataset = wanted
    root = None if dir is None else Path(dir)
    if dataset == "auto" and root is not None and checkpoint is None:
        found = [name for name in DATASETS if (root / name / CHECKPOINT_FILE).is_file()]
        if len(found) != 1:
            expected = " or ".join(str(root / name / CHECKPOINT_FILE) for name in DATASETS)
            reason = "both exist: set evaluator.dataset" if found else "neither exists"
            raise EvaluatorError(f"evaluator.dir={root}: expected {expected} ({reason})")
        dataset = found[0]
    known = None if dataset == "auto" else dataset
    if checkpoint is not None:
        weights = Path(checkpoint)
    else:
        assert root is not None and known is not None
        weights = root / known / CHECKPOINT_FILE
    _require_file(
        weights, "evaluator.checkpoint" if checkpoint is not None else "evaluator.dir", "the weights"
    )
    if root is not None and known is not None:
        meta = root / known / META_DIR
    else:  # <dataset>/text_mot_match/model/finest.tar -> <dataset>/Comp_v6_KLD005/meta
        parents = weights.resolve().parents
        meta = (parents[2] if len(parents) > 2 else weights.parent) / META_DIR
    mean = Path(mean_path) if mean_path is not None else meta / "mean.npy"
    std = Path(std_path) if std_path is not None else meta / "std.npy"
    _require_file(mean, "evaluator.mean_path", "the evaluator's mean")
    _require_file(std, "evaluator.std_path", "the evaluator's std")
    return EvaluatorFiles(weights, mean, std, known)


def _require_file(path: Path, key: str, what: str) -> None:
    if not path.is_file():
        raise EvaluatorError(f"{key}: {what} not found: expected the file {path}")


# --------------------------------------------------------------------------- loading
def load_evaluator(
    files: EvaluatorFiles, device: str | torch.device = "cpu", trust_checkpoint: bool = False
) -> T2MEvaluator:
    """The evaluator of `files` on `device`, its modules loaded strictly and its meta stats checked.

    The weights load with `weights_only=True`; `trust_checkpoint` (evaluator.trust_checkpoint=true)
    allows a file that needs arbitrary-code unpickling. Only movement_encoder and motion_encoder
    are used; the text encoder and optimizer states in the file are ignored.
    """
    checkpoint = _read_checkpoint(files.checkpoint, device, trust_checkpoint)
    dataset = _detect_dataset(files.checkpoint, checkpoint)
    if files.dataset is not None and files.dataset != dataset:
        raise EvaluatorError(
            f"evaluator checkpoint {files.checkpoint} holds the {dataset} evaluator ({DATASETS[dataset]}-dim "
            f"features), but the {files.dataset} one ({DATASETS[files.dataset]}-dim) was asked for "
            "(evaluator.dataset, or the motions' feature_dim)"
        )
    _check_state_dicts(files.checkpoint, checkpoint, dataset)
    dim = DATASETS[dataset]
    mean = _read_stats(files.mean, "evaluator.mean_path", dim, positive=False)
    std = _read_stats(files.std, "evaluator.std_path", dim, positive=True)
    evaluator = T2MEvaluator(dataset, mean, std)
    for key in MODULE_KEYS:
        getattr(evaluator, key).load_state_dict(checkpoint[key], strict=True)
    return evaluator.to(device)


def _read_checkpoint(path: Path, device: str | torch.device, trust: bool) -> Any:
    try:
        if trust:  # evaluator.trust_checkpoint=true: the user's explicit opt-in, for this file only
            return torch.load(path, map_location=device, weights_only=False)
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:
        found = _UNSUPPORTED_GLOBAL.search(str(e))
        if "Weights only load failed" not in str(e) and not found:
            raise EvaluatorError(f"evaluator checkpoint {path} cannot be read: {_first_line(e)}") from None
        what = f" (it refers to {found.group(1)})" if found else ""
        raise EvaluatorError(
            f"evaluator checkpoint {path} needs arbitrary-code unpickling{what}, not only tensors and plain "
            "containers; set evaluator.trust_checkpoint=true to load it anyway, only if you trust its source"
        ) from None
    except Exception as e:
        raise EvaluatorError(
            f"evaluator checkpoint {path} cannot be read: {_first_line(e)} (truncated, corrupted or not a torch file)"
        ) from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _detect_dataset(path: Path, checkpoint: Any) -> str:
    """t2m or kit from the movement encoder's input width (dim_pose - 4)."""
    if not isinstance(checkpoint, Mapping) or not all(k in checkpoint for k in MODULE_KEYS):
        found = (
            f"keys {listed(sorted(map(str, checkpoint)))}"
            if isinstance(checkpoint, Mapping)
            else type(checkpoint).__name__
        )
        raise EvaluatorError(
            f"evaluator checkpoint {path} is not a T2M evaluator (text_mot_match/model/finest.tar): expected a "
            f"dict with {' and '.join(MODULE_KEYS)}, found {found}"
        )
    for key in MODULE_KEYS:
        if not isinstance(checkpoint[key], Mapping):
            raise EvaluatorError(
                f"evaluator checkpoint {path}: {key} is a {type(checkpoint[key]).__name__}, expected a state_dict"
            )
    weight = checkpoint["movement_encoder"].get("main.0.weight")
    by_width = {dim - CONTACT_DIMS: name for name, dim in DATASETS.items()}
    if isinstance(weight, Tensor) and weight.ndim == 3 and int(weight.shape[1]) in by_width:
        return by_width[int(weight.shape[1])]
    expected = " or ".join(
        f"({MOVEMENT_DIM}, {dim - CONTACT_DIMS}, 4) ({name})" for name, dim in DATASETS.items()
    )
    found = f"has shape {_shape(weight)}" if isinstance(weight, Tensor) else "is missing"
    raise EvaluatorError(
        f"evaluator checkpoint {path}: movement_encoder.main.0.weight {found}, expected {expected}"
    )


def _shape(x: Any) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__


def expected_shapes(dataset: str) -> dict[str, dict[str, tuple[int, ...]]]:
    """{module key: {parameter name: shape}} of the evaluator file's motion side for `dataset`."""
    with torch.device("meta"):
        modules = {
            "movement_encoder": MovementConvEncoder(DATASETS[dataset] - CONTACT_DIMS),
            "motion_encoder": MotionEncoderBiGRUCo(),
        }
    return {key: {name: tuple(t.shape) for name, t in m.state_dict().items()} for key, m in modules.items()}


def _check_state_dicts(path: Path, checkpoint: Mapping[str, Any], dataset: str) -> None:
    """One error naming every missing, unexpected or misshapen key, before any load_state_dict."""
    missing, unexpected, misshapen = [], [], []
    for key, shapes in expected_shapes(dataset).items():
        state = checkpoint[key]
        missing += [f"{key}.{name}" for name in shapes if name not in state]
        unexpected += [f"{key}.{name}" for name in state if name not in shapes]
        for name, shape in shapes.items():
            value = state.get(name)
            if name in state and (not isinstance(value, Tensor) or tuple(value.shape) != shape):
                misshapen.append(f"{key}.{name} has shape {_shape(value)}, expected {shape}")
    problems = [f"missing {listed(missing)}"] if missing else []
    problems += [f"unexpected {listed(unexpected)}"] if unexpected else []
    problems += [listed(misshapen, 3)] if misshapen else []
    if problems:
        raise EvaluatorError(
            f"evaluator checkpoint {path} does not match the {dataset} T2M evaluator: {'; '.join(problems)}"
        )


def _read_stats(path: Path, key: str, dim: int, *, positive: bool) -> np.ndarray:
    """A (dim,) finite float array from an .npy file (std: every entry > 0)."""
    try:
        values = np.load(path, allow_pickle=False)
    except Exception as e:
        raise EvaluatorError(f"{key}: {path} cannot be read as .npy: {_first_line(e)}") from None
    if values.shape != (dim,) or not np.issubdtype(values.dtype, np.number):
        raise EvaluatorError(
            f"{key}: {path} has shape {values.shape} and dtype {values.dtype}; the evaluator expects ({dim},) numbers"
        )
    values = values.astype(np.float32)
    if not np.isfinite(values).all():
        raise EvaluatorError(
            f"{key}: {path} has non-finite entries at dims {listed(np.flatnonzero(~np.isfinite(values)).tolist())}"
        )
    if positive and (values <= 0).any():
        raise EvaluatorError(
            f"{key}: {path} has entries <= 0 at dims {listed(np.flatnonzero(values <= 0).tolist())}; a std must be > 0"
        )
    return values


# --------------------------------------------------------------------------- the stats check
def std_ratios(evaluator_std: Tensor | np.ndarray, reference_std: Tensor | np.ndarray) -> dict[str, float]:
    """Median of evaluator_std / reference_std over the root, ric and contact dims.

    Against the dataset's Std.npy the evaluator's meta gives about 1/25 on root and contacts and 1
    on ric; about 1 everywhere means the evaluator was handed the dataset's stats.
    """
    ev = np.asarray(torch.as_tensor(evaluator_std).detach().cpu(), dtype=np.float64)
    ref = np.asarray(torch.as_tensor(reference_std).detach().cpu(), dtype=np.float64)
    if ev.shape != ref.shape or ev.ndim != 1:
        raise EvaluatorError(f"std_ratios: shapes {ev.shape} and {ref.shape}; expected two equal (D,)")
    layout = layout_for_dim(len(ev))
    ratio = ev / ref
    return {
        name: float(np.median(ratio[sl]))
        for name, sl in (("root", layout.root), ("ric", layout.ric), ("contacts", layout.contacts))
    }


def meta_std_warning(evaluator_std: Tensor | np.ndarray, reference_std: Tensor | np.ndarray) -> str | None:
    """A warning when the evaluator's std looks like the dataset's (root/ric ratio not ~1/25), else None.

    reference_std: the dataset's (or a tokenizer trained on it) Std. Silent when the ratio of the
    root to the ric ratio is below 1/5, i.e. much nearer the expected 1/25 than 1.
    """
    r = std_ratios(evaluator_std, reference_std)
    relative = r["root"] / r["ric"]
    if relative < 1 / 5:
        return None
    return (
        f"the evaluator's std relative to the dataset's is {r['root']:.3g} on the root dims and {r['ric']:.3g} on "
        f"the ric dims (ratio {relative:.3g}; the evaluator's own meta/std.npy gives about 1/{META_STD_FACTOR:g}): "
        "evaluator.std_path may point at the dataset's Std.npy instead of the evaluator's meta/std.npy, "
        "unless the tokenizer itself was trained on the evaluator's stats"
    )
