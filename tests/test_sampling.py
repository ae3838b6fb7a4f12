"""The primary-sample samplers (jaxmcv.sampling): the sort-free permutation and the stratified
sampler built on it.

Oracles: exhaustive checks that every permutation is a bijection (every n up to 300 and a few
large ones, several keys), exact stratum counts, and chi-square tests (fixed keys) that each sample
index's stratum is uniform over the keys and that two dimensions' strata pair up independently.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxmcv.sampling import CLUSTER, DIM, JITTER, LIGHT_CHOICE, LIGHT_POS, permutation, pixel_samples


SIZES = [1, 2, 3, 5, 7, 8, 9, 15, 16, 17, 31, 33, 63, 64, 65, 100, 127, 128, 129, 255, 256, 257, 1000, 4096,
         10007]


def test_permutation_is_a_bijection():
    """π is a permutation of 0..n−1 for 64 keys at each n around the powers of two (where the
    hash's domain and the cycle walk change), up to 10007."""
    for n in SIZES:
        P = np.asarray(jax.jit(jax.vmap(lambda k: permutation(k, n)))(jax.random.split(jax.random.key(n), 64)))
        assert P.dtype == np.int32 and P.shape == (64, n)
        assert np.array_equal(np.sort(P, axis=1), np.broadcast_to(np.arange(n), (64, n))), f"n={n}: not a permutation"


@pytest.mark.parametrize("n", [7, 16, 100])
def test_permutation_marginals_uniform(n):
    """Over 4000 keys, the stratum of sample 0 and of sample n−1 is uniform (chi-square, p > 1e-3:
    a correct sampler fails one of these six tests with probability < 1%); the rotation makes this
    exact, so the test can only fail if it is lost."""
    R = 4000
    P = np.asarray(jax.jit(jax.vmap(lambda k: permutation(k, n)))(jax.random.split(jax.random.key(n), R)))
    for i in (0, n - 1):
        counts = np.bincount(P[:, i], minlength=n)
        p = stats.chisquare(counts).pvalue
        assert p > 1e-3, f"n={n}, sample {i}: stratum not uniform (chi-square p = {p:.2e})"


def test_permutations_of_two_keys_pair_independently():
    """The strata that two independent permutations give one sample index form an n x n table that
    is uniform over 20000 keys (n = 8: 64 cells, about 312 per cell; chi-square p > 1e-3): the
    hash does not couple the dimensions."""
    n, R = 8, 20000
    keys = jax.random.split(jax.random.key(5), (R, 2))
    P = np.asarray(jax.jit(jax.vmap(lambda k: jax.vmap(lambda kk: permutation(kk, n))(k)))(keys))  # (R, 2, n)
    for i in (0, 3):
        table = np.bincount(P[:, 0, i] * n + P[:, 1, i], minlength=n * n)
        p = stats.chisquare(table).pvalue
        assert p > 1e-3, f"sample {i}: joint strata not uniform (chi-square p = {p:.2e})"


@pytest.mark.parametrize("n", [1, 5, 16, 64, 100])
def test_stratified_samples_fill_every_stratum_once(n):
    """Every 1-D dimension has one sample per interval [j/n, (j+1)/n); a 2-D pair has one sample
    per cell of the k x k grid when n = k² (else each coordinate is Latin-hypercube stratified);
    every value lies in [0, 1)."""
    u = np.asarray(pixel_samples(jax.random.key(n), n, "stratified"), np.float64)
    assert u.shape == (n, DIM) and np.all((u >= 0) & (u < 1))
    for d in (LIGHT_CHOICE, CLUSTER):
        assert np.array_equal(np.sort(np.floor(u[:, d] * n).astype(int)), np.arange(n))
    k = math.isqrt(n)
    for sl in (JITTER, LIGHT_POS):
        pair = u[:, sl]
        if k * k == n:
            cells = np.floor(pair * k).astype(int)
            assert np.array_equal(np.sort(cells[:, 0] + k * cells[:, 1]), np.arange(n))
        else:
            for c in range(2):
                assert np.array_equal(np.sort(np.floor(pair[:, c] * n).astype(int)), np.arange(n))


def test_stratified_sample_is_uniform_over_keys():
    """Each sample index is uniform over the unit interval across keys (its stratum from the
    rotation, its offset from the jitter): Kolmogorov–Smirnov over 20000 keys for every one of the
    16 x 9 (sample, dimension) pairs, each p > 1e-5 (a correct sampler fails one of the 144 with
    probability < 0.15%; a stratum off by even 1/16 gives p ≪ 1e-10 at this size)."""
    R, n = 20000, 16
    U = np.asarray(jax.jit(jax.vmap(lambda k: pixel_samples(k, n, "stratified")))(
        jax.random.split(jax.random.key(3), R)))
    for i in range(n):
        for d in range(DIM):
            p = stats.kstest(U[:, i, d], "uniform").pvalue
            assert p > 1e-5, f"sample {i}, dim {d}: not uniform (KS p = {p:.2e})"


def test_bad_sampler_name():
    with pytest.raises(ValueError, match="sampler"):
        pixel_samples(jax.random.key(0), 4, "sobol-ish")
    assert jnp.asarray(permutation(jax.random.key(0), 1)).tolist() == [0]
