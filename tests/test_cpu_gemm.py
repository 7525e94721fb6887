"""The CPU GEMM engine (motion_rvq/model/cpu_gemm.py): the rule that picks it, its override, and
that both engines give the plain computation's products and nearest codes."""

from __future__ import annotations

import pytest
import torch

from motion_rvq import ResidualVectorQuantizer
from motion_rvq.model import cpu_gemm

needs_onednn = pytest.mark.skipif(not cpu_gemm.onednn_available(), reason="torch built without oneDNN")


@pytest.mark.parametrize(
    ("vendor", "capability", "mkl", "onednn"),
    [
        ("AuthenticAMD", "AVX512", True, True),  # Zen 4 / 5: MKL takes its AVX2 path
        ("GenuineIntel", "AVX512", True, False),  # MKL's own AVX-512 kernels
        ("AuthenticAMD", "AVX2", True, False),  # Zen 2 / 3: both AVX2
        ("", "AVX512", True, False),  # vendor unknown: torch.mm, as before
        ("AuthenticAMD", "AVX512", False, False),  # another BLAS
    ],
)
def test_the_rule_names_onednn_only_for_mkl_on_a_non_intel_avx512_cpu(vendor, capability, mkl, onednn):
    assert cpu_gemm.prefers_onednn(vendor, capability, mkl) is onednn


@pytest.fixture
def configured(monkeypatch):
    """Set MOTION_RVQ_CPU_GEMM and read the configuration again (it is read once per process)."""

    def set_to(value: str) -> str:
        monkeypatch.setenv(cpu_gemm.ENV, value)
        cpu_gemm._configured.cache_clear()
        return cpu_gemm.engine()

    yield set_to
    monkeypatch.delenv(cpu_gemm.ENV, raising=False)
    cpu_gemm._configured.cache_clear()


def test_the_environment_variable_sets_the_engine_and_a_bad_value_names_it(configured):
    assert configured("blas") == "blas"
    assert configured(" AUTO ") in cpu_gemm.ENGINES
    if cpu_gemm.onednn_available():
        assert configured("onednn") == "onednn"
    with pytest.raises(ValueError, match=r"MOTION_RVQ_CPU_GEMM='mkl-fast': expected auto, blas or onednn"):
        configured("mkl-fast")
    with pytest.raises(ValueError, match="expected one of blas, onednn"), cpu_gemm.using("fast"):
        pass


@needs_onednn
def test_both_engines_give_the_product():
    torch.manual_seed(0)
    a, b, bias = torch.randn(300, 40), torch.randn(24, 40), torch.randn(24)
    want = (a.double() @ b.double().t()).float()
    for engine in cpu_gemm.ENGINES:
        with cpu_gemm.using(engine):
            got = cpu_gemm.mm_nt(a, b, out=torch.empty(300, 24))
            with_bias = cpu_gemm.mm_nt(a, b, bias)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5, msg=engine)
        torch.testing.assert_close(with_bias, want + bias, rtol=1e-5, atol=1e-5, msg=engine)


@needs_onednn
@pytest.mark.parametrize("engine", cpu_gemm.ENGINES)
def test_each_engine_finds_the_nearest_codes(engine):
    """Each token is a nearest code by the float64 distances (up to float32 rounding of them),
    padded steps included as -1."""
    torch.manual_seed(0)
    rvq = ResidualVectorQuantizer(dim=32, num_quantizers=3, num_embeddings=64, quantization_dropout=0.0)
    z = torch.randn(6, 32, 20)
    mask = torch.ones(6, 20, dtype=torch.bool)
    mask[1, 7:] = False
    rvq.train()
    rvq(z, mask)  # initialise the codebooks from data
    rvq.eval()
    with cpu_gemm.using(engine):
        out = rvq.quantize(z, mask)
    residual = z.double().transpose(1, 2)[mask]
    for layer, tokens in zip(rvq.layers, out.tokens, strict=True):
        assert bool((tokens[~mask] == -1).all())
        idx = tokens[mask]
        codes = layer.codebook.double()
        dist = torch.cdist(residual, codes).square()
        chosen = dist.gather(1, idx[:, None]).squeeze(1)
        assert bool((chosen <= dist.min(1).values + 1e-4 * dist.min(1).values.abs().clamp_min(1)).all())
        residual = residual - codes[idx]
