"""motion-rvq: residual-vector-quantized motion tokenizers.

The public classes load lazily, so `import motion_rvq.features` (or the summarize command)
does not pay for the model's imports.
"""

from __future__ import annotations

import importlib
from typing import Any

from motion_rvq import resolvers as _resolvers  # noqa: F401  (the configs' resolvers)

__version__ = "0.1.0"

_LAZY = {
    "RVQVAE": "motion_rvq.model.rvqvae",
    "MotionEncoder": "motion_rvq.model.convnets",
    "MotionDecoder": "motion_rvq.model.convnets",
    "VectorQuantizer": "motion_rvq.model.quantizer",
    "ResidualVectorQuantizer": "motion_rvq.model.quantizer",
    "compute_rvq_loss": "motion_rvq.losses",
}

__all__ = [*_LAZY, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'motion_rvq' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
