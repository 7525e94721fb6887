"""FID, Diversity and their statistics: closed forms, an independent trace, the sqrtm edge cases,
the pair rule, the sums validation all-reduces, and the 95% interval."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from motion_rvq.fid import (
    diversity,
    embedding_stats,
    embedding_sums,
    fid,
    frechet_distance,
    interval95,
    stats_from_sums,
    trace_sqrt_product,
)


@pytest.fixture(scope="module")
def embeddings_512() -> np.ndarray:
    """1000 float32 embeddings of size 512 with a non-zero mean and correlated dims, like the
    evaluator's."""
    rng = np.random.default_rng(12)
    mix = rng.normal(size=(512, 512)) / math.sqrt(512)
    return (rng.normal(size=(1000, 512)) @ mix + rng.normal(size=512)).astype(np.float32)


@pytest.fixture(scope="module")
def stats_512(embeddings_512) -> tuple[np.ndarray, np.ndarray]:
    return embedding_stats(embeddings_512)


def reference_fid(E1: np.ndarray, E2: np.ndarray) -> float:
    """FID with Tr sqrtm(S1 S2) as the nuclear norm of Xc1 Xc2^T / sqrt((n1-1)(n2-1)), Xc the
    centred embeddings (S1 S2 and (Xc1 Xc2^T)(Xc1 Xc2^T)^T share their non-zero eigenvalues)."""
    X1, X2 = E1.astype(np.float64), E2.astype(np.float64)
    X1c, X2c = X1 - X1.mean(0), X2 - X2.mean(0)
    root_trace = np.linalg.svd(X1c @ X2c.T, compute_uv=False).sum() / math.sqrt((len(X1) - 1) * (len(X2) - 1))
    diff = X1.mean(0) - X2.mean(0)
    trace1, trace2 = (X1c**2).sum() / (len(X1) - 1), (X2c**2).sum() / (len(X2) - 1)
    return float(diff @ diff + trace1 + trace2 - 2 * root_trace)


def test_stats_are_the_mean_and_the_unbiased_covariance_in_float64(embeddings_512):
    mu, sigma = embedding_stats(embeddings_512[:50, :8])
    X = embeddings_512[:50, :8].astype(np.float64)
    assert mu.dtype == sigma.dtype == np.float64
    np.testing.assert_allclose(mu, X.mean(0), rtol=1e-12)
    np.testing.assert_allclose(sigma, (X - X.mean(0)).T @ (X - X.mean(0)) / 49, rtol=1e-10)
    assert embedding_stats(np.arange(4.0)[:, None])[1].shape == (1, 1)


def test_stats_reject_a_single_embedding_and_non_2d_input():
    with pytest.raises(ValueError, match="at least 2 embeddings, got 1"):
        embedding_stats(np.zeros((1, 8)))
    with pytest.raises(ValueError, match=r"expected \(N, d\) embeddings, got an array of shape \(8,\)"):
        embedding_stats(np.zeros(8))


def test_non_finite_embeddings_are_an_error_that_counts_them():
    E = np.random.default_rng(0).normal(size=(200, 16))
    E[[3, 50, 51], 2] = np.nan
    E[199, 0] = np.inf
    for call in (lambda: embedding_stats(E), lambda: fid(E, np.ones_like(E))):
        with pytest.raises(ValueError, match="4 of 200 embeddings have NaN or Inf"):
            call()
    with pytest.raises(ValueError, match="4 of 200 embeddings"):
        diversity(E, np.random.default_rng(0))


def test_stats_from_sums_accumulated_over_chunks_equal_embedding_stats(embeddings_512):
    E = torch.from_numpy(embeddings_512)
    s1 = torch.zeros(512, dtype=torch.float64)
    s2 = torch.zeros(512, 512, dtype=torch.float64)
    for chunk in torch.split(E, [300, 1, 256, 443]):
        a, b = embedding_sums(chunk)
        assert a.dtype == b.dtype == torch.float64
        s1 += a
        s2 += b
    mu_ref, sigma_ref = embedding_stats(embeddings_512)
    for mu, sigma in (
        stats_from_sums(len(E), s1, s2),
        stats_from_sums(torch.tensor(len(E)), s1.numpy(), s2.numpy()),
    ):
        assert np.abs(mu - mu_ref).max() <= 1e-10 * np.abs(mu_ref).max()
        assert np.abs(sigma - sigma_ref).max() <= 1e-10 * np.abs(sigma_ref).max()


def test_stats_from_sums_reject_bad_sums():
    with pytest.raises(ValueError, match="at least 2 embeddings, got n = 1"):
        stats_from_sums(1, np.zeros(3), np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"shapes \(d,\) and \(d, d\), got \(3,\) and \(3, 4\)"):
        stats_from_sums(5, np.zeros(3), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="not finite"):
        stats_from_sums(5, np.full(3, np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"expected \(B, d\) embeddings"):
        embedding_sums(torch.zeros(3))


def test_fid_of_a_set_with_itself_is_zero(stats_512):
    mu, sigma = stats_512
    value = frechet_distance(mu, sigma, mu, sigma)
    assert isinstance(value, float)
    assert abs(value) < 1e-6 * (np.trace(sigma) + 1)


def test_fid_of_a_shifted_set_is_the_squared_shift(embeddings_512):
    X = embeddings_512[:, :64].astype(np.float64)
    bound = 1e-6 * (np.trace(np.cov(X, rowvar=False)) + 1)
    shift = np.random.default_rng(1).normal(size=64) * 0.5
    assert abs(fid(X, X)) < bound
    assert abs(fid(X + shift, X) - shift @ shift) < bound


def test_fid_matches_an_independent_trace_and_is_symmetric():
    rng = np.random.default_rng(2)
    E1 = rng.normal(size=(300, 48))
    E2 = rng.normal(size=(250, 48)) * 1.3 + 0.2
    value = fid(E1, E2)
    assert value == pytest.approx(reference_fid(E1, E2), rel=1e-10)
    assert fid(E2, E1) == pytest.approx(value, rel=1e-9)


def test_fid_with_fewer_embeddings_than_dims_is_finite_and_exact():
    """Rank-deficient covariances (N < d), where a general matrix root of S1 S2 is ill-defined."""
    rng = np.random.default_rng(3)
    E1, E2 = rng.normal(size=(40, 64)), rng.normal(size=(40, 64)) + 0.5
    assert fid(E1, E2) == pytest.approx(reference_fid(E1, E2), rel=1e-6)


@pytest.mark.parametrize("c", [0.5, 2.0, -0.5])
def test_fid_of_a_scaled_gaussian_is_the_closed_form(c):
    """(c m, c^2 S) against (m, S): (1 - c)^2 |m|^2 + (1 - |c|)^2 Tr S."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(32, 32))
    m, S = rng.normal(size=32), A @ A.T / 32 + 0.1 * np.eye(32)
    expected = (1 - c) ** 2 * (m @ m) + (1 - abs(c)) ** 2 * np.trace(S)
    assert frechet_distance(c * m, c**2 * S, m, S) == pytest.approx(expected, rel=1e-9)


def test_fid_of_diagonal_gaussians_is_the_closed_form():
    rng = np.random.default_rng(5)
    m1, m2 = rng.normal(size=48), rng.normal(size=48)
    a, b = rng.uniform(0.1, 3.0, size=48), rng.uniform(0.1, 3.0, size=48)
    expected = (m1 - m2) @ (m1 - m2) + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum()
    assert frechet_distance(m1, np.diag(a), m2, np.diag(b)) == pytest.approx(expected, rel=1e-10)


def test_fid_grows_with_the_noise_added_to_one_set():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(600, 32))
    noise = rng.normal(size=X.shape)
    values = [fid(X, X + sigma * noise) for sigma in (0.0, 0.01, 0.1, 0.5, 1.0)]
    assert abs(values[0]) < 1e-9
    assert all(a < b for a, b in itertools.pairwise(values)), values


def test_the_trace_of_the_root_is_finite_and_exact_for_singular_and_degenerate_covariances():
    """Singular covariances, where a general matrix root of S1 S2 is ill-defined: S1 = v v^T with
    v = (c, 1) and S2 = diag(1, 0) give S1 S2 the eigenvalues c^2 and 0; rank-1 pairs in closed form."""
    c = 1e-4
    S1, S2 = np.array([[c * c, c], [c, 1.0]]), np.diag([1.0, 0.0])
    assert trace_sqrt_product(S1, S2) == pytest.approx(c, rel=1e-9)  # R S2 R has the one eigenvalue c^2
    u, v = np.array([1.0, 2.0, 2.0]) / 3, np.array([0.0, 0.6, 0.8])
    value = trace_sqrt_product(4 * np.outer(u, u), 9 * np.outer(v, v))
    assert value == pytest.approx(6 * abs(u @ v), rel=1e-9)  # sqrt(4 * 9 * (u.v)^2)
    assert trace_sqrt_product(np.zeros((3, 3)), np.eye(3)) == 0.0


def test_the_trace_of_the_root_equals_the_eigenvalues_of_the_product():
    rng = np.random.default_rng(7)
    A, B = rng.normal(size=(20, 20)), rng.normal(size=(20, 8))
    S1, S2 = A @ A.T, B @ B.T  # S2 of rank 8
    # S1 S2 = S1 B B^T has the nonzero eigenvalues of the symmetric B^T S1 B: computed that way
    # (eigvalsh), the reference is accurate on every LAPACK, unlike eigvals of the product
    expected = np.sqrt(np.clip(np.linalg.eigvalsh(B.T @ S1 @ B), 0, None)).sum()
    assert trace_sqrt_product(S1, S2) == pytest.approx(expected, rel=1e-8)
    assert trace_sqrt_product(S2, S1) == pytest.approx(expected, rel=1e-8)


def test_frechet_distance_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"means must be \(d,\) vectors of one size, got \(3,\) and \(4,\)"):
        frechet_distance(np.zeros(3), np.eye(3), np.zeros(4), np.eye(4))
    with pytest.raises(
        ValueError, match=r"covariances must be \(3, 3\) for means of size 3, got \(3, 3\) and \(4, 4\)"
    ):
        frechet_distance(np.zeros(3), np.eye(3), np.zeros(3), np.eye(4))
    with pytest.raises(ValueError, match="sigma2 has NaN or Inf"):
        frechet_distance(np.zeros(3), np.eye(3), np.zeros(3), np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="the embeddings differ in size: 3 and 4"):
        fid(np.zeros((5, 3)), np.zeros((5, 4)))


def test_diversity_is_zero_for_identical_rows():
    assert diversity(np.tile(np.arange(8.0), (400, 1)), np.random.default_rng(0)) == 0.0


def test_diversity_scales_with_abs_c_and_ignores_translation():
    X = np.random.default_rng(7).normal(size=(500, 16))
    base = diversity(X, np.random.default_rng(8))
    assert diversity(-2.5 * X, np.random.default_rng(8)) == pytest.approx(2.5 * base, rel=1e-12)
    assert diversity(X + 10.0, np.random.default_rng(8)) == pytest.approx(base, rel=1e-9)


def test_diversity_of_isotropic_normals_is_about_sqrt_2d():
    X = np.random.default_rng(9).normal(size=(1000, 512))
    assert diversity(X, np.random.default_rng(10)) == pytest.approx(math.sqrt(2 * 512), rel=0.03)


@pytest.mark.parametrize(("n", "pairs"), [(301, 300), (300, 100), (101, 100)])
def test_diversity_uses_300_pairs_above_300_embeddings_and_100_otherwise(n, pairs):
    X = np.random.default_rng(11).normal(size=(n, 8))
    draw = np.random.default_rng(12)
    first, second = draw.choice(n, pairs, replace=False), draw.choice(n, pairs, replace=False)
    expected = np.linalg.norm(X[first] - X[second], axis=1).mean()
    assert diversity(X, np.random.default_rng(12)) == pytest.approx(expected, rel=1e-12)


def test_diversity_needs_more_embeddings_than_pairs():
    with pytest.raises(ValueError, match="diversity needs more than 100 embeddings, got 100"):
        diversity(np.zeros((100, 8)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs more than 50 embeddings, got 50"):
        diversity(np.zeros((50, 8)), np.random.default_rng(0), times=50)
    with pytest.raises(TypeError, match="numpy Generator"):
        diversity(np.zeros((400, 8)), 0)


def test_interval95_is_1_96_std_ddof0_over_sqrt_n():
    values = [0.11, 0.09, 0.13, 0.10, 0.12, 0.08, 0.1, 0.14]
    mean = sum(values) / len(values)
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
    assert interval95(values) == pytest.approx(1.96 * std / math.sqrt(len(values)), rel=1e-12)
    assert interval95(np.array(values)) == interval95(values)
    assert interval95([0.3]) == 0.0
    assert interval95([]) == 0.0
