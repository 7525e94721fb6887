import random

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_everything():
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    yield


def smooth_motion(batch: int, dim: int, frames: int, seed: int = 0) -> torch.Tensor:
    """Smooth, structured test motion (B, D, N): sums of a few sinusoids per feature."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(frames, dtype=torch.float32)
    freq = torch.rand(batch, dim, 3, generator=g) * 0.3 + 0.02
    phase = torch.rand(batch, dim, 3, generator=g) * 6.28
    amp = torch.randn(batch, dim, 3, generator=g)
    return (amp[..., None] * torch.sin(freq[..., None] * t + phase[..., None])).sum(2)


def wave_motion(batch: int, dim: int, frames: int, seed: int = 0) -> torch.Tensor:
    """A learnable family of motions (B, D, N): one travelling wave with random phase and speed."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(frames, dtype=torch.float32)
    phase = torch.rand(batch, 1, 1, generator=g) * 6.28
    speed = torch.rand(batch, 1, 1, generator=g) * 0.2 + 0.1
    harmonic = torch.linspace(0.5, 1.5, dim)[None, :, None]
    return torch.sin(speed * harmonic * t + phase * harmonic)


# Overrides for a real but tiny training on the synthetic data, shared by the command tests.
TINY_TRAINING = [
    "data=synthetic",
    "model.latent_dim=32",
    "model.hidden_dim=64",
    "model.num_embeddings=32",
    "data.batch_size=16",
    "callbacks.progress_bar=none",
]
