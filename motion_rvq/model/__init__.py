"""The Motion-S RVQ-VAE: plain nn.Modules, no training framework inside."""

from motion_rvq.model.convnets import MotionDecoder, MotionEncoder
from motion_rvq.model.norm import MaskedBatchNorm1d
from motion_rvq.model.quantizer import (
    QuantizerStats,
    ResidualVectorQuantizer,
    VectorQuantizer,
    code_perplexity,
    code_usage,
)
from motion_rvq.model.rvqvae import RVQVAE

__all__ = [
    "RVQVAE",
    "MaskedBatchNorm1d",
    "MotionDecoder",
    "MotionEncoder",
    "QuantizerStats",
    "ResidualVectorQuantizer",
    "VectorQuantizer",
    "code_perplexity",
    "code_usage",
]
