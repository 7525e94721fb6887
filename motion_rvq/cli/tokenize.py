"""`motion-rvq-tokenize ckpt_path=P out_dir=O [overrides]` (and `python -m motion_rvq.tokenize`).

Writes the tokens of every motion listed in a split (`split=test` by default; `split=all` for
train, val and test) to `O/<name>.npy`: int16 (num_quantizers, ceil(T / ratio)), whole motions
(no length filter, no crop), raw features normalised with the checkpoint's Mean/Std. Then
`O/index.json`: names, splits, lengths in frames, token lengths, the checkpoint's path and
config, num_quantizers, num_embeddings, downsampling_ratio, fps.

The tokens are written into a staging directory inside O first; only once every motion is
tokenized are they moved into place (the old index.json removed first, the new one written
last), so a run that fails on a bad motion file leaves O as it was. A bad file (unreadable, NaN,
the wrong shape) is an error naming it, or with `data.on_bad_file=skip` left out with a warning
and listed in index.json's `skipped_files`.

The way back: `motion_rvq.inference` (load_tokenizer, load_tokens, Tokenizer.tokens_to_features
and tokens_to_joints; `tokens[:k]` for coarser motion).

The data is the checkpoint's own training data unless `data=NAME` is given (as for
motion-rvq-eval). Motion names are plain file names (a split file line `../x` or `/abs/x` is an
error naming the file and line), and every output path is checked to stay inside out_dir and to
be none of the motion files read, all before the first file is written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig

from datamodules.dataset import motion_path, read_split
from datamodules.names import inside
from datamodules.npy import BadMotionFile, MotionDataError, read_motion
from motion_rvq.atomic import save_json_atomic, save_npy_atomic
from motion_rvq.cli.common import CONFIG_DIR, fail, require, said
from motion_rvq.config.checks import checked_hydra_main
from motion_rvq.inference import load_tokenizer, resolve_device
from motion_rvq.protocol import SPLITS, EvalConfigError
from motion_rvq.runs.data import choose_data, describe_data, make_datamodule

INDEX_FILE = "index.json"
TOKEN_DTYPE = np.int16


def split_names(split: str) -> tuple[str, ...]:
    """The roles `split` stands for: one of train/val/test, or all three."""
    if split == "all":
        return SPLITS
    if split not in SPLITS:
        raise EvalConfigError(f"split={split!r}: expected one of {', '.join(SPLITS)} or all")
    return (split,)


def tokenize_motion(tokenizer: Any, features: np.ndarray) -> np.ndarray:
    """Raw (T, D) -> int16 tokens (num_quantizers, ceil(T / ratio))."""
    return tokenizer.encode(features).cpu().numpy().astype(TOKEN_DTYPE)


def stage_tokens(tokenizer: Any, path: Path, staged: Path, ckpt_path: str) -> tuple[int, int]:
    """Tokenize the motion file `path` into `staged`; (frames, token steps). MotionDataError naming
    the file when it cannot be read or is not (T, feature_dim) as the checkpoint was trained on."""
    try:
        features = np.asarray(read_motion(path), dtype=np.float32)
    except (BadMotionFile, FileNotFoundError) as e:
        reason = getattr(e, "reason", None) or str(e)
        raise MotionDataError(f"motion file {path} cannot be read: {reason}") from None
    if features.ndim != 2 or features.shape[1] != tokenizer.feature_dim or len(features) < 1:
        raise MotionDataError(
            f"motion file {path} has shape {features.shape}: expected (T, {tokenizer.feature_dim}) "
            f"as the checkpoint {ckpt_path} was trained on"
        )
    tokens = tokenize_motion(tokenizer, features)
    save_npy_atomic(staged, tokens)
    return len(features), int(tokens.shape[1])


def output_paths(out_dir: Path, names: Sequence[str], sources: Sequence[Path]) -> list[Path]:
    """OUT_DIR/<name>.npy for each (plain) name, each checked to resolve inside `out_dir` and onto
    none of the `sources` (the motion files read): an EvalConfigError naming out_dir otherwise,
    before anything is written."""
    if out_dir.exists() and not out_dir.is_dir():
        raise EvalConfigError(f"out_dir={out_dir} is a file: expected a directory (new or existing)")
    paths = [out_dir / f"{name}.npy" for name in names]
    read = {source.resolve() for source in sources}
    for path in [*paths, out_dir / INDEX_FILE]:
        if not inside(path, out_dir):
            raise EvalConfigError(
                f"out_dir={out_dir}: {path} resolves to {path.resolve()}, outside out_dir (a symbolic link?); "
                "nothing was written: choose another out_dir"
            )
        if path.resolve() in read:
            raise EvalConfigError(
                f"out_dir={out_dir}: {path} is the motion file it would be computed from (out_dir is the "
                "data's new_joint_vecs?); nothing was written: choose another out_dir"
            )
    return paths


def run_tokenize(
    cfg: DictConfig, overrides: Sequence[str] | None = None, data_choice: str | None = None
) -> dict[str, Any]:
    """Tokenize as `cfg` says; returns index.json's contents.

    `overrides`: the command line's; without `data=` among them the checkpoint's own training
    data is tokenized (`motion_rvq.runs.data.choose_data`). None: `cfg.data` as composed. Every name
    of the split files and every output path is checked before the first file is read or written.
    """
    ckpt_path = require(cfg, "ckpt_path", "PATH/TO/last.ckpt", "motion-rvq-tokenize")
    out_dir = Path(require(cfg, "out_dir", "DIR", "motion-rvq-tokenize"))
    roles = split_names(str(cfg.split))
    tokenizer = load_tokenizer(ckpt_path, map_location=resolve_device(str(cfg.get("device", "auto"))))
    if tokenizer.num_embeddings > np.iinfo(TOKEN_DTYPE).max + 1:
        raise EvalConfigError(
            f"checkpoint {ckpt_path} has {tokenizer.num_embeddings} codes per layer: more than int16 tokens hold"
        )
    cfg, data = choose_data(cfg, tokenizer, overrides, data_choice)
    dm = make_datamodule(cfg)
    listed = [(dm.splits[role], name) for role in roles for name in read_split(dm.data_dir, dm.splits[role])]
    sources = [motion_path(dm.data_dir, name) for _, name in listed]
    targets = output_paths(out_dir, [name for _, name in listed], sources)
    staged, skipped, created = {}, [], not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".tokenize-", suffix=".tmp", dir=out_dir))
    try:
        for path, target in zip(sources, targets, strict=True):
            if target in staged:  # a name listed twice (one split file, or two with split=all)
                continue
            try:
                staged[target] = stage_tokens(tokenizer, path, staging / target.name, ckpt_path)
            except MotionDataError as e:
                if cfg.data.get("on_bad_file", "error") != "skip":
                    raise MotionDataError(
                        f"{e}; out_dir={out_dir} is left as it was (data.on_bad_file=skip leaves such files out)"
                    ) from None
                skipped.append(str(e))
                staged[target] = None
        if skipped:
            warnings.warn(
                f"data.on_bad_file=skip: left out {len(skipped)} bad motion file(s):\n  "
                + "\n  ".join(skipped),
                stacklevel=1,
            )
        (out_dir / INDEX_FILE).unlink(missing_ok=True)  # until the new one: no index over a mixed folder
        for target, shape in staged.items():
            if shape is not None:
                os.replace(staging / target.name, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise
    shutil.rmtree(staging, ignore_errors=True)
    kept = [
        (entry, target) for entry, target in zip(listed, targets, strict=True) if staged[target] is not None
    ]
    names = [name for (_, name), _ in kept]
    splits = [split for (split, _), _ in kept]
    lengths = [staged[target][0] for _, target in kept]
    token_lengths = [staged[target][1] for _, target in kept]
    index = {
        "names": names,
        "splits": splits,
        "lengths": lengths,
        "token_lengths": token_lengths,
        "split": str(cfg.split),
        "data": data.name,
        "data_source": data.source,
        "data_dir": str(dm.data_dir),
        "ckpt_path": str(Path(ckpt_path).resolve()),
        "step": tokenizer.step,
        "config": tokenizer.config,
        "num_quantizers": tokenizer.num_quantizers,
        "num_embeddings": tokenizer.num_embeddings,
        "downsampling_ratio": tokenizer.downsampling_ratio,
        "fps": tokenizer.fps,
        "dtype": np.dtype(TOKEN_DTYPE).name,
        "skipped_files": skipped,
    }
    save_json_atomic(out_dir / INDEX_FILE, index)
    return index


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="tokenize")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        index = run_tokenize(cfg, list(hydra_cfg.overrides.task), hydra_cfg.runtime.choices.get("data"))
    except Exception as e:
        fail("motion-rvq-tokenize", e, run_dir)
    data = describe_data(index["data"], index["data_dir"], index["data_source"], index["split"])
    said(
        f"motion-rvq-tokenize: {len(index['names'])} motions of {data} -> "
        f"{Path(str(cfg.out_dir)) / INDEX_FILE}, {index['num_quantizers']} x {index['num_embeddings']} codes"
    )


def cli() -> None:
    """`motion-rvq-tokenize`: the command line's keys checked (one line per mistake), then the Hydra app."""
    checked_hydra_main("motion-rvq-tokenize", CONFIG_DIR, "tokenize", main)
