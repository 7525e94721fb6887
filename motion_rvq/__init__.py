"""motion-rvq: residual-vector-quantized motion tokenizers.

The public classes load lazily, so `import motion_rvq.features` (or the summarize command)
does not pay for the model's imports.
"""

from __future__ import annotations

from motion_rvq.config import resolvers as _resolvers  # noqa: F401  (the configs' resolvers)
from motion_rvq.lazy import lazy_names

__version__ = "0.1.0"

_LAZY = {
    "RVQVAE": "motion_rvq.model.rvqvae",
    "MotionEncoder": "motion_rvq.model.convnets",
    "MotionDecoder": "motion_rvq.model.convnets",
    "VectorQuantizer": "motion_rvq.model.quantizer",
    "ResidualVectorQuantizer": "motion_rvq.model.quantizer",
    "compute_rvq_loss": "motion_rvq.losses",
    "load_tokenizer": "motion_rvq.inference",
    "Tokenizer": "motion_rvq.inference",
}

__all__ = [*_LAZY, "__version__"]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())
