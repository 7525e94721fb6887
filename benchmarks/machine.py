"""What the benchmarks print beside every figure: the machine they ran on."""

from __future__ import annotations

import platform
from collections.abc import Callable
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what the platform module knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def gemm_cases(rows: int = 4096, inner: int = 256, cols: int = 512) -> dict[str, Callable[[], object]]:
    """One float32 (rows, inner) @ (inner, cols) product per CPU GEMM engine torch has here
    (`cpu_gemm`): torch.mm (its BLAS, MKL on x86) and, where built in, oneDNN. The best of
    them is the machine's GEMM rate, the bounds' denominator."""
    import torch

    from motion_rvq.model import cpu_gemm

    a, b, c = torch.randn(rows, inner), torch.randn(cols, inner), torch.empty(rows, cols)

    def product(engine: str) -> Callable[[], object]:
        def run() -> object:
            with cpu_gemm.using(engine):
                return cpu_gemm.mm_nt(a, b, out=c)  # into one output on the torch.mm path

        return run

    engines = [e for e in cpu_gemm.ENGINES if e == "blas" or cpu_gemm.onednn_available()]
    return {engine: product(engine) for engine in engines}


def engine_line(rates: dict[str, float]) -> str:
    """'torch.mm 239 GFLOP/s, oneDNN 467; engine in use: onednn'."""
    from motion_rvq.model import cpu_gemm

    names = {"blas": "torch.mm", "onednn": "oneDNN"}
    parts = [f"{names[k]} {v / 1e9:.0f} GFLOP/s" for k, v in rates.items()]
    return f"{', '.join(parts)}; engine in use: {cpu_gemm.engine()}"
