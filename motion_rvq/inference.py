"""A trained checkpoint as a tokenizer: raw motion features in, tokens out, and back.

```python
from motion_rvq.inference import load_tokenizer
tok = load_tokenizer("outputs/.../checkpoints/last.ckpt")
tokens = tok.encode(features)                  # raw (T, D) -> (num_quantizers, ceil(T / ratio)) long
recon = tok.decode(tokens[:3])                 # the first 3 layers -> raw (n * ratio, D) tensor
feats = tok.tokens_to_features(tokens, length=T)   # -> raw (T, D) float32 numpy
joints = tok.tokens_to_joints(tokens, length=T)    # -> (T, J, 3) metres
```

(`tokens_to_features(tok, tokens)` and `tokens_to_joints(tok, tokens)` are the same as functions.)

Everything comes from the checkpoint alone (its hyper_parameters and state_dict, read with
`weights_only=True`): the model's config and the normalisation statistics it was trained with.
Raw features of any data are normalised with the checkpoint's Mean/Std, never the data's. The model is in eval mode: deterministic, no codebook updates.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from motion_rvq.features import recover_joints
from motion_rvq.model import RVQVAE
from motion_rvq.training.checkpoints import CheckpointError, load_checkpoint

MODEL_PREFIX = "model."
STAT_KEYS = ("mean", "std")


def _as_tensor(x: Any, like: Tensor) -> tuple[Tensor, bool]:
    """(tensor on like's device, float32; whether x was numpy)."""
    if isinstance(x, Tensor):
        return x.to(device=like.device, dtype=torch.float32), False
    return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=like.device), True


@dataclass
class Tokenizer:
    """An eval-mode `RVQVAE` with the normalisation statistics (D,) of its checkpoint."""

    model: RVQVAE
    mean: Tensor
    std: Tensor
    config: dict
    ckpt_path: str
    step: int | None = None  # the training step the checkpoint was saved at

    # ------------------------------------------------------------------ properties
    @property
    def num_quantizers(self) -> int:
        return self.model.num_quantizers

    @property
    def num_embeddings(self) -> int:
        return self.model.quantizer.num_embeddings

    @property
    def downsampling_ratio(self) -> int:
        return self.model.downsampling_ratio

    @property
    def feature_dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def fps(self) -> float:
        return float(self.config.get("fps") or 20.0)

    @property
    def device(self) -> torch.device:
        return self.mean.device

    # ------------------------------------------------------------------ normalisation
    def normalize(self, features: Any) -> Any:
        """Raw (..., T, D) -> normalised with the checkpoint's statistics; numpy or torch, same out."""
        x, was_numpy = _as_tensor(features, self.mean)
        out = (x - self.mean) / self.std
        return out.cpu().numpy() if was_numpy else out

    def denormalize(self, features: Any) -> Any:
        """Normalised (..., T, D) -> raw features; numpy or torch in, same kind out."""
        x, was_numpy = _as_tensor(features, self.mean)
        out = x * self.std + self.mean
        return out.cpu().numpy() if was_numpy else out

    # ------------------------------------------------------------------ tokens
    def _motion(self, features: Any) -> Tensor:
        """One raw motion (T, D) -> normalised model input (1, D, T)."""
        x, _ = _as_tensor(features, self.mean)
        if x.dim() != 2 or x.shape[1] != self.feature_dim or x.shape[0] < 1:
            raise ValueError(
                f"features have shape {tuple(x.shape)}: expected one motion (T, {self.feature_dim}) of raw "
                f"features (the checkpoint {self.ckpt_path} was trained on {self.feature_dim} dims)"
            )
        finite = torch.isfinite(x).all(dim=1)
        if not bool(finite.all()):
            frame = int((~finite).nonzero()[0, 0])
            dim = int((~torch.isfinite(x[frame])).nonzero()[0, 0])
            raise ValueError(
                f"features contain NaN or Inf (first at frame {frame}, dim {dim}): expected finite raw features"
            )
        return ((x - self.mean) / self.std).T.unsqueeze(0)

    @torch.no_grad()
    def encode(self, features: Any) -> Tensor:
        """ONE raw motion (T, D) -> tokens (num_quantizers, ceil(T / ratio)) long, values in [0, K)."""
        tokens = self.model.encode_to_tokens(self._motion(features))
        return torch.cat(tokens, dim=0).long()

    @torch.no_grad()
    def decode(self, tokens: Any) -> Tensor:
        """Tokens (k, n) of the first k layers (1 <= k <= num_quantizers) -> raw features (n * ratio, D)."""
        t = torch.as_tensor(np.asarray(tokens) if not isinstance(tokens, Tensor) else tokens)
        if t.dim() == 1:
            t = t.unsqueeze(0)
        if t.dim() != 2 or not 1 <= t.shape[0] <= self.num_quantizers or t.shape[1] < 1:
            raise ValueError(
                f"tokens have shape {tuple(t.shape)}: expected (k, n) with 1 <= k <= {self.num_quantizers} "
                "and n >= 1"
            )
        if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"tokens have dtype {t.dtype}: expected integer code indices")
        t = t.to(device=self.device, dtype=torch.long)
        recon = self.model.decode_from_tokens([row.unsqueeze(0) for row in t])  # (1, D, n * ratio)
        return self.denormalize(recon[0].T)

    @torch.no_grad()
    def reconstruct(self, features: Any) -> Tensor:
        """Raw (T, D) -> the eval-mode reconstruction, raw (T, D)."""
        recon, _, _ = self.model(self._motion(features))
        return self.denormalize(recon[0].T)

    # ------------------------------------------------------------------ the way back
    def tokens_to_features(self, tokens: Any, length: int | None = None) -> np.ndarray:
        """Tokens (k, n) of the first k layers -> raw features (n * ratio, D) float32 numpy, cropped
        to `length` frames if given (a motion of T frames: length=T)."""
        features = self.decode(tokens).cpu().numpy()
        if length is None:
            return features
        if isinstance(length, bool) or int(length) != length or not 1 <= length <= len(features):
            raise ValueError(
                f"length={length!r}: expected a whole number of frames in 1..{len(features)} "
                f"(these tokens decode to {len(features)} frames)"
            )
        return features[: int(length)]

    def tokens_to_joints(self, tokens: Any, length: int | None = None) -> np.ndarray:
        """Tokens (k, n) -> joint positions (T, J, 3) metres, T = length or n * ratio; the skeleton
        from D (263: SMPL-22, 251: KIT-21), through `recover_joints`."""
        return recover_joints(self.tokens_to_features(tokens, length))


# --------------------------------------------------------------------------- loading
def _hyper_parameters(checkpoint: dict[str, Any], path: str) -> dict[str, Any]:
    hp = checkpoint.get("hyper_parameters")
    if not isinstance(hp, dict) or not isinstance(hp.get("model"), dict):
        raise CheckpointError(
            f"checkpoint {path} has no hyper_parameters with a 'model' dict: not written by motion-rvq-train"
        )
    return dict(hp)


def _check_state(model: RVQVAE, state: dict[str, Tensor], path: str) -> None:
    """Raise one error listing every key missing, unexpected or of another shape."""
    expected = model.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [
        f"{k}: checkpoint {tuple(state[k].shape)}, config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if problems:
        shown = problems[:20] + ([f"... {len(problems) - 20} more"] if len(problems) > 20 else [])
        raise CheckpointError(
            f"checkpoint {path}: the state_dict does not fit the model config in its hyper_parameters "
            f"({len(problems)} mismatch(es)): " + "; ".join(shown)
        )


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; anything else as torch names it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device={name!r}: {e} (expected auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r}: no CUDA device is available here (expected auto or cpu)")
    return device


def load_tokenizer(ckpt_path: str | os.PathLike, map_location: Any = "cpu") -> Tokenizer:
    """The `Tokenizer` of a motion-rvq-train checkpoint, built from the checkpoint only."""
    path = str(ckpt_path)
    checkpoint = load_checkpoint(path, map_location=map_location)
    hp = _hyper_parameters(checkpoint, path)
    state = checkpoint["state_dict"]
    missing_stats = [k for k in STAT_KEYS if k not in state]
    if missing_stats:
        raise CheckpointError(
            f"checkpoint {path} has no normalisation statistics ({', '.join(missing_stats)} missing from "
            "its state_dict)"
        )
    try:
        model = RVQVAE(**hp["model"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: its model config cannot build an RVQVAE: {e}") from None
    weights = {k[len(MODEL_PREFIX) :]: v for k, v in state.items() if k.startswith(MODEL_PREFIX)}
    _check_state(model, weights, path)
    model.load_state_dict(weights)
    mean, std = state["mean"].float(), state["std"].float()
    if mean.shape != (model.input_dim,) or std.shape != (model.input_dim,):
        raise CheckpointError(
            f"checkpoint {path}: mean {tuple(mean.shape)} / std {tuple(std.shape)} do not match the "
            f"model's input_dim={model.input_dim}"
        )
    if not bool(torch.isfinite(mean).all()) or not bool((torch.isfinite(std) & (std > 0)).all()):
        raise CheckpointError(
            f"checkpoint {path}: its normalisation statistics are not usable (expected a finite mean and "
            "a finite std > 0 in every dim)"
        )
    device = mean.device
    model = model.to(device).eval()
    step = checkpoint.get("global_step")
    step = int(step) if isinstance(step, int) else None
    return Tokenizer(model=model, mean=mean, std=std, config=hp, ckpt_path=path, step=step)


# --------------------------------------------------------------------------- the way back
def load_tokens(path: str | os.PathLike) -> np.ndarray:
    """A tokens file of motion-rvq-tokenize: (num_quantizers, n) int16, never unpickled."""
    return np.load(path, allow_pickle=False)


def tokens_to_features(tokenizer: Tokenizer, tokens: Any, length: int | None = None) -> np.ndarray:
    """`tokenizer.tokens_to_features(tokens, length)`, as a function."""
    return tokenizer.tokens_to_features(tokens, length)


def tokens_to_joints(tokenizer: Tokenizer, tokens: Any, length: int | None = None) -> np.ndarray:
    """`tokenizer.tokens_to_joints(tokens, length)`, as a function."""
    return tokenizer.tokens_to_joints(tokens, length)
