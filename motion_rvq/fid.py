"""FID and Diversity of motion embeddings, computed as the text-to-motion evaluators compute them.

Statistics: the mean and the unbiased (N - 1) covariance of the (N, d) embeddings, in float64.
Validation gathers no embeddings: each rank adds up `embedding_sums` per batch, the sums are
all-reduced, and `stats_from_sums` turns them into the same statistics.

FID = |mu1 - mu2|^2 + Tr S1 + Tr S2 - 2 Tr sqrtm(S1 S2). The literature takes the trace from
scipy's `sqrtm` of the (non-symmetric) product; here it is the sum of the square roots of the
eigenvalues of R S2 R, R = S1^(1/2): S1 S2 = R (R S2) and R S2 R = (R S2) R have the same
eigenvalues (AB and BA), and R S2 R is symmetric positive semi-definite: two `eigh`s, no complex roots, the same
value to rounding where scipy's root is well defined, and a finite one where the covariances are
rank-deficient (fewer embeddings than dimensions), where scipy's gives spurious imaginary parts.
It also needs no scipy: installed, scipy would be imported by torchmetrics at every command's start.

Diversity: the mean Euclidean distance over `DIVERSITY_PAIRS` pairs (`DIVERSITY_PAIRS_SMALL`
for N <= `DIVERSITY_PAIRS`), each side drawn without replacement, paired position by position.

Non-finite embeddings are an error that says how many rows are bad: FID never turns NaN quietly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

DIVERSITY_PAIRS = 300
DIVERSITY_PAIRS_SMALL = 100  # used when N <= DIVERSITY_PAIRS
CI95 = 1.96  # the normal quantile of a two-sided 95% interval
FID_KEY = "val/fid"  # what validation logs when an evaluator is configured


def _embeddings(E: np.ndarray, name: str) -> np.ndarray:
    """E as a float64 (N, d) array; an error naming `name` for another shape or non-finite rows."""
    E = np.asarray(E)
    if E.ndim != 2:
        raise ValueError(f"{name}: expected (N, d) embeddings, got an array of shape {E.shape}")
    E = E.astype(np.float64, copy=False)
    bad = int(np.count_nonzero(~np.isfinite(E).all(axis=1)))
    if bad:
        raise ValueError(
            f"{name}: {bad} of {len(E)} embeddings have NaN or Inf entries; "
            "drop the motions that produce them before computing FID or Diversity"
        )
    return E


def embedding_stats(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, d) embeddings -> mean (d,) and unbiased covariance (d, d), float64 (np.cov's N - 1)."""
    E = _embeddings(E, "embedding_stats")
    n, d = E.shape
    if n < 2:
        raise ValueError(f"embedding_stats: a covariance needs at least 2 embeddings, got {n}")
    return E.mean(axis=0), np.cov(E, rowvar=False).reshape(d, d)


def embedding_sums(E: Tensor) -> tuple[Tensor, Tensor]:
    """(B, d) embeddings -> (sum of rows (d,), E^T E (d, d)), float64 on E's device.

    Added up over batches (and all-reduced over ranks) with the count of rows, they give the
    statistics through `stats_from_sums`."""
    if E.ndim != 2:
        raise ValueError(
            f"embedding_sums: expected (B, d) embeddings, got a tensor of shape {tuple(E.shape)}"
        )
    E = E.detach().to(torch.float64)
    return E.sum(dim=0), E.T @ E


def _float64(x: np.ndarray | Tensor) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu()
    return np.asarray(x, dtype=np.float64)


def stats_from_sums(
    n: int | Tensor, s1: np.ndarray | Tensor, s2: np.ndarray | Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (d,) and unbiased covariance (d, d), float64, from the count `n`, the sum of rows
    `s1` (d,) and the sum of outer products `s2` (d, d): what `embedding_stats` gives on the rows."""
    n = int(n)
    s1, s2 = _float64(s1), _float64(s2)
    if n < 2:
        raise ValueError(f"stats_from_sums: a covariance needs at least 2 embeddings, got n = {n}")
    if s1.ndim != 1 or s2.shape != (len(s1), len(s1)):
        raise ValueError(
            f"stats_from_sums: expected sums of shapes (d,) and (d, d), got {s1.shape} and {s2.shape}"
        )
    if not (np.isfinite(s1).all() and np.isfinite(s2).all()):
        raise ValueError("stats_from_sums: the sums are not finite: some embeddings had NaN or Inf entries")
    mu = s1 / n
    sigma = (s2 - np.outer(s1, mu)) / (n - 1)
    return mu, (sigma + sigma.T) / 2


def trace_sqrt_product(sigma1: np.ndarray, sigma2: np.ndarray) -> float:
    """Tr sqrtm(sigma1 sigma2) of two symmetric positive semi-definite (d, d) matrices: the square
    roots of the eigenvalues of R sigma2 R, R the symmetric root of sigma1, summed. Eigenvalues
    within rounding of zero (below d * float64 eps * the largest) count as 0: both matrices are
    PSD, and the square roots of rounding would add up to a bias."""
    w, v = np.linalg.eigh((sigma1 + sigma1.T) / 2)
    root = (v * np.sqrt(_above_rounding(w))) @ v.T
    product = root @ sigma2 @ root
    eigenvalues = np.linalg.eigvalsh((product + product.T) / 2)
    return float(np.sqrt(_above_rounding(eigenvalues)).sum())


def _above_rounding(eigenvalues: np.ndarray) -> np.ndarray:
    tol = len(eigenvalues) * np.finfo(np.float64).eps * float(np.abs(eigenvalues).max(initial=0.0))
    return np.where(eigenvalues > tol, eigenvalues, 0.0)


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray) -> float:
    """The Fréchet distance between the Gaussians N(mu1, sigma1) and N(mu2, sigma2): means (d,),
    covariances (d, d), symmetric positive semi-definite."""
    mu1, mu2 = np.atleast_1d(_float64(mu1)), np.atleast_1d(_float64(mu2))
    sigma1, sigma2 = np.atleast_2d(_float64(sigma1)), np.atleast_2d(_float64(sigma2))
    d = len(mu1)
    if mu1.ndim != 1 or mu2.shape != (d,):
        raise ValueError(
            f"frechet_distance: the means must be (d,) vectors of one size, got {mu1.shape} and {mu2.shape}"
        )
    if sigma1.shape != (d, d) or sigma2.shape != (d, d):
        raise ValueError(
            f"frechet_distance: the covariances must be ({d}, {d}) for means of size {d}, "
            f"got {sigma1.shape} and {sigma2.shape}"
        )
    for name, x in (("mu1", mu1), ("sigma1", sigma1), ("mu2", mu2), ("sigma2", sigma2)):
        if not np.isfinite(x).all():
            raise ValueError(f"frechet_distance: {name} has NaN or Inf entries")

    diff = mu1 - mu2
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2 * trace_sqrt_product(sigma1, sigma2))


def fid(E1: np.ndarray, E2: np.ndarray) -> float:
    """FID between two sets of (N, d) embeddings (e.g. the ground truth's and the reconstructions')."""
    E1, E2 = _embeddings(E1, "fid (first set)"), _embeddings(E2, "fid (second set)")
    if E1.shape[1] != E2.shape[1]:
        raise ValueError(f"fid: the embeddings differ in size: {E1.shape[1]} and {E2.shape[1]}")
    return frechet_distance(*embedding_stats(E1), *embedding_stats(E2))


def diversity(E: np.ndarray, rng: np.random.Generator, times: int | None = None) -> float:
    """Mean Euclidean distance between `times` random pairs of the (N, d) embeddings: two index
    sets drawn without replacement, paired position by position (a pair may repeat a sample).
    `times` defaults to DIVERSITY_PAIRS, or DIVERSITY_PAIRS_SMALL when N <= DIVERSITY_PAIRS."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"diversity: rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng)}"
        )
    E = _embeddings(E, "diversity")
    n = len(E)
    if times is None:
        times = DIVERSITY_PAIRS if n > DIVERSITY_PAIRS else DIVERSITY_PAIRS_SMALL
    if n <= times:
        raise ValueError(f"diversity needs more than {times} embeddings, got {n}")
    first = rng.choice(n, times, replace=False)
    second = rng.choice(n, times, replace=False)
    return float(np.linalg.norm(E[first] - E[second], axis=1).mean())


def interval95(values: Sequence[float]) -> float:
    """Half-width 1.96 * std / sqrt(n) of a 95% interval over repeats (std with ddof=0, as the
    text-to-motion evaluators compute it); 0.0 for fewer than 2 values."""
    if len(values) < 2:
        return 0.0
    return float(CI95 * np.std(values) / math.sqrt(len(values)))
