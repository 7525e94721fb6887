"""`motion-rvq-tokenize ckpt_path=P out_dir=O [overrides]` (and `python -m motion_rvq.tokenize`).

Writes the tokens of every motion listed in a split (`split=test` by default; `split=all` for
train, val and test) to `O/<name>.npy`: int16 (num_quantizers, ceil(T / ratio)), whole motions
(no length filter, no crop), raw features normalised with the checkpoint's Mean/Std. Then
`O/index.json`: names, splits, lengths in frames, token lengths, the checkpoint's path and
config, num_quantizers, num_embeddings, downsampling_ratio, fps. Every file is written atomically.

The way back (motion_rvq.inference):

```python
from motion_rvq.inference import load_tokenizer, load_tokens, tokens_to_features, tokens_to_joints
tok = load_tokenizer(index["ckpt_path"])
tokens = load_tokens(f"{O}/{name}.npy")                      # (num_quantizers, n) int16
features = tokens_to_features(tok, tokens, length=T)         # raw (T, D); tokens[:k] for coarser motion
joints = tokens_to_joints(tok, tokens, length=T)             # (T, J, 3) metres
```
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig

from motion_rvq.eval import SPLITS, EvalConfigError, fail, make_datamodule, require, resolve_device
from motion_rvq.train import CONFIG_DIR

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


def run_tokenize(cfg: DictConfig) -> dict[str, Any]:
    """Tokenize as `cfg` says; returns index.json's contents."""
    from datamodules.dataset import BadMotionFile, MotionDataError, motion_path, read_motion, read_split
    from datamodules.io import save_json_atomic, save_npy_atomic
    from motion_rvq.inference import load_tokenizer

    ckpt_path = require(cfg, "ckpt_path", "PATH/TO/last.ckpt", "motion-rvq-tokenize")
    out_dir = Path(require(cfg, "out_dir", "DIR", "motion-rvq-tokenize"))
    roles = split_names(str(cfg.split))
    tokenizer = load_tokenizer(ckpt_path, map_location=resolve_device(str(cfg.get("device", "auto"))))
    if tokenizer.num_embeddings > np.iinfo(TOKEN_DTYPE).max + 1:
        raise EvalConfigError(
            f"checkpoint {ckpt_path} has {tokenizer.num_embeddings} codes per layer: more than int16 tokens hold"
        )
    dm = make_datamodule(cfg)
    names, splits, lengths, token_lengths = [], [], [], []
    for role in roles:
        for name in read_split(dm.data_dir, dm.splits[role]):
            path = motion_path(dm.data_dir, name)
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
            save_npy_atomic(out_dir / f"{name}.npy", tokens)
            names.append(name)
            splits.append(dm.splits[role])
            lengths.append(len(features))
            token_lengths.append(int(tokens.shape[1]))
    index = {
        "names": names,
        "splits": splits,
        "lengths": lengths,
        "token_lengths": token_lengths,
        "split": str(cfg.split),
        "data_dir": str(dm.data_dir),
        "ckpt_path": str(ckpt_path),
        "config": tokenizer.config,
        "num_quantizers": tokenizer.num_quantizers,
        "num_embeddings": tokenizer.num_embeddings,
        "downsampling_ratio": tokenizer.downsampling_ratio,
        "fps": tokenizer.fps,
        "dtype": np.dtype(TOKEN_DTYPE).name,
    }
    save_json_atomic(out_dir / INDEX_FILE, index)
    return index


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="tokenize")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        index = run_tokenize(cfg)
    except Exception as e:
        fail("motion-rvq-tokenize", e, run_dir)
    print(
        f"motion-rvq-tokenize: {len(index['names'])} motions ({index['split']}) -> "
        f"{Path(str(cfg.out_dir)) / INDEX_FILE}, {index['num_quantizers']} x {index['num_embeddings']} codes"
    )


def cli() -> None:
    """`motion-rvq-tokenize`: the command line's keys checked (one line per mistake), then the Hydra app."""
    from motion_rvq.config_checks import checked_hydra_main

    checked_hydra_main("motion-rvq-tokenize", CONFIG_DIR, "tokenize", main)


if __name__ == "__main__":
    os.environ.setdefault("HYDRA_FULL_ERROR", "0")
    cli()
