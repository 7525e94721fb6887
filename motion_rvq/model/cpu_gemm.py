"""Which library multiplies float32 matrices fastest on this CPU: torch's BLAS or oneDNN.

torch's CPU matmul calls its BLAS (MKL in the x86 builds), whose AVX-512 kernels run only on
Intel processors: on another x86 processor with AVX-512 (AMD's Zen 4 and Zen 5) it takes its
AVX2 path, at about half the rate that oneDNN (torch's convolutions, and the linear op used
below) reaches there. Measured on an AMD EPYC with AVX-512, 2 threads, 4096x256 @ 256x512:
torch.mm 239 GFLOP/s, oneDNN 467 (`benchmarks/bench_quantizer.py` prints both on any machine).

Where oneDNN is the faster engine ("onednn"), the quantizer's distance matmuls go through it
and the encoder and decoder run as oneDNN's channels-last convolutions instead of the row
layout (rowconv.py, which is built on torch.mm). Elsewhere ("blas") both stay on torch.mm. The choice follows from
the processor (a fixed rule, not a timing: the same machine always computes the same numbers)
and can be set with the environment variable MOTION_RVQ_CPU_GEMM=auto|blas|onednn.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator

import torch
from torch import Tensor

ENV = "MOTION_RVQ_CPU_GEMM"
ENGINES = ("blas", "onednn")
_forced: str | None = None


def cpu_vendor() -> str:
    """The x86 vendor string ("GenuineIntel", "AuthenticAMD", ...), "" where it is not known."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def prefers_onednn(vendor: str, capability: str, blas_is_mkl: bool) -> bool:
    """Whether oneDNN outruns torch's BLAS: MKL on a known non-Intel x86 CPU with AVX-512."""
    return blas_is_mkl and capability.startswith("AVX512") and vendor not in ("", "GenuineIntel")


def onednn_available() -> bool:
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def _capability() -> str:
    try:
        return torch.backends.cpu.get_cpu_capability()
    except AttributeError:  # torch < 2.1
        return ""


def _require(name: str, source: str) -> str:
    """`name` as an engine, after checking this torch build has it (`source` names the setting)."""
    if name == "onednn" and not onednn_available():
        raise RuntimeError(f"{source}=onednn: this torch build has no oneDNN linear op")
    return name


@functools.cache
def _configured() -> str:
    choice = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if choice not in ("auto", *ENGINES):
        raise ValueError(f"{ENV}={os.environ[ENV]!r}: expected auto, blas or onednn")
    if choice != "auto":
        return _require(choice, ENV)
    fast = onednn_available() and prefers_onednn(
        cpu_vendor(), _capability(), torch.backends.mkl.is_available()
    )
    return "onednn" if fast else "blas"


def engine() -> str:
    """ "onednn" or "blas": the engine of this process's float32 CPU matrix products."""
    return _forced or _configured()


@contextlib.contextmanager
def using(name: str) -> Iterator[None]:
    """Within it `engine()` is `name` (tests and benchmarks compare the two on any machine)."""
    global _forced
    if name not in ENGINES:
        raise ValueError(f"CPU GEMM engine {name!r}: expected one of {', '.join(ENGINES)}")
    before, _forced = _forced, _require(name, "cpu_gemm.using")
    try:
        yield
    finally:
        _forced = before


def mm_nt(a: Tensor, b: Tensor, bias: Tensor | None = None, out: Tensor | None = None) -> Tensor:
    """a (M, k) @ b (N, k).t() (+ bias (N,)) by the faster engine (oneDNN adds the bias as it
    writes the product); `out` (M, N) is written on the BLAS path only: use the returned tensor."""
    if (
        a.device.type == "cpu"
        and a.dtype == torch.float32
        and b.dtype == torch.float32
        and not torch.compiler.is_compiling()
        and engine() == "onednn"
    ):
        return torch.ops.mkldnn._linear_pointwise(a, b.contiguous(), bias, "none", [], "")
    product = torch.mm(a, b.t(), out=out)  # then a pass in cache: addmm's broadcast copy costs more
    return product if bias is None else product.add_(bias)
