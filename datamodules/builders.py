"""The dataset builders by name, for `data.builder` (written once and cached: `datamodules.cache`).

```python
from datamodules.builders import build
data_dir = build("demo", "data/demo")                      # DeepMimic motion capture (pybullet)
data_dir = build("synthetic", "data/synthetic", num_motions=64, seed=0)
```
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from datamodules.demo import build_demo_dataset
from datamodules.synthetic import build_synthetic_dataset

BUILDERS = {"synthetic": build_synthetic_dataset, "demo": build_demo_dataset}


def build(name: str, data_dir: str | os.PathLike, **kwargs: Any) -> Path:
    """Build (or find cached) the dataset of builder `name` in `data_dir` and return its path.

    name: "synthetic" (procedural motion, `build_synthetic_dataset`) or "demo" (DeepMimic motion
    capture, `build_demo_dataset`); kwargs go to that function.
    """
    if name not in BUILDERS:
        raise ValueError(f"unknown dataset builder {name!r}; known builders: {sorted(BUILDERS)}")
    return BUILDERS[name](data_dir, **kwargs)
