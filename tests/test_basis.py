"""Shifted-Legendre basis: table, orthonormality (exact quadrature), integral, conditioning."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmcv.estimators import Basis, evaluate, features, integral


_phi = jax.jit(jax.vmap(features, in_axes=(None, 0)))        # Basis has no array leaves: static
_g = jax.jit(jax.vmap(evaluate, in_axes=(None, None, 0)))


def _features_np(basis: Basis, u: np.ndarray) -> np.ndarray:
    return np.asarray(_phi(basis, jnp.asarray(u, jnp.float32)), np.float64)


def _gauss_grid(dim: int, points: int):
    """Tensor Gauss–Legendre rule on [0, 1]^dim: exact for degree ≤ 2·points − 1 per axis."""
    x, w = np.polynomial.legendre.leggauss(points)
    x, w = (x + 1) / 2, w / 2
    nodes = np.array(list(itertools.product(x, repeat=dim)))
    weights = np.prod(np.array(list(itertools.product(w, repeat=dim))), axis=1)
    return nodes, weights


@pytest.mark.parametrize("dim", [1, 2, 3, 5])
@pytest.mark.parametrize("order", [0, 1, 2, 3, 4])
def test_table(dim, order):
    basis = Basis(dim, order)
    table = basis.table
    assert basis.num_coeffs == math.comb(dim + order, order) == table.shape[0]
    assert table.shape == (basis.num_coeffs, dim)
    assert len(set(basis.multi_index)) == basis.num_coeffs
    degrees = table.sum(axis=1)
    assert np.all(np.diff(degrees) >= 0) and degrees.max() == order     # graded by total degree
    assert np.all(table[0] == 0)                                        # φ_0 = 1
    if order >= 1:
        np.testing.assert_array_equal(table[1:dim + 1], np.eye(dim, dtype=int))


def test_one_dimensional_matches_numpy_legendre():
    basis = Basis(1, 5)
    u = np.linspace(0, 1, 11)
    phi = _features_np(basis, u[:, None])
    for k in range(6):
        ref = math.sqrt(2 * k + 1) * np.polynomial.legendre.legval(2 * u - 1, np.eye(6)[k])
        np.testing.assert_allclose(phi[:, k], ref, atol=2e-5)


@pytest.mark.parametrize("dim,order", [(1, 5), (2, 3), (3, 3), (4, 2)])
def test_orthonormal_and_integral(dim, order):
    """Gram matrix under the uniform measure is I (exact quadrature); ∫ c·φ = c[0]."""
    basis = Basis(dim, order)
    nodes, weights = _gauss_grid(dim, order + 1)
    phi = _features_np(basis, nodes)
    gram = phi.T @ (weights[:, None] * phi)
    np.testing.assert_allclose(gram, np.eye(basis.num_coeffs), atol=2e-5)
    c = np.random.default_rng(dim).normal(size=basis.num_coeffs)
    g = np.asarray(_g(basis, jnp.asarray(c, jnp.float32), jnp.asarray(nodes, jnp.float32)))
    assert abs(weights @ g - float(integral(basis, jnp.asarray(c, jnp.float32)))) < 1e-4
    assert float(integral(basis, jnp.asarray(c))) == pytest.approx(c[0], rel=1e-6)


def test_jit_vmap_grad():
    basis = Basis(3, 3)
    u = jax.random.uniform(jax.random.key(0), (8, 3))
    un = np.asarray(u, np.float64)
    psi = [[math.sqrt(2 * k + 1) * np.polynomial.legendre.legval(2 * un[:, d] - 1, np.eye(4)[k])
            for k in range(4)] for d in range(3)]
    ref = np.stack([np.prod([psi[d][a[d]] for d in range(3)], axis=0) for a in basis.multi_index], 1)
    np.testing.assert_allclose(_phi(basis, u), ref, rtol=1e-5, atol=2e-5)
    assert jax.tree.leaves(basis) == []
    c = jax.random.normal(jax.random.key(1), (basis.num_coeffs,))
    grad = jax.jit(jax.grad(lambda x: evaluate(basis, c, x)))(u[0])
    h = 1e-2                       # float32 central differences: O(h²) truncation, O(ε/h) rounding
    steps = jnp.concatenate([u[0] + h * jnp.eye(3), u[0] - h * jnp.eye(3)])
    g = _g(basis, c, steps)
    np.testing.assert_allclose(grad, (g[:3] - g[3:]) / (2 * h), rtol=2e-2, atol=2e-2)
    stacked = evaluate(basis, jnp.stack([c, 2 * c]), u[0])
    np.testing.assert_allclose(stacked[1], 2 * stacked[0], rtol=1e-6)


def test_validation():
    with pytest.raises(ValueError, match="dim"):
        Basis(0, 1)
    with pytest.raises(ValueError, match="order"):
        Basis(2, -1)
    with pytest.raises(ValueError, match="shape"):
        features(Basis(2, 1), jnp.zeros(3))
    with pytest.raises(ValueError, match="coefficients"):
        integral(Basis(2, 1), jnp.zeros(4))


def _monomials(table: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.prod(u[:, None, :] ** table[None], axis=-1)


def test_conditioning_legendre_vs_monomials():
    """cond(XᵀX) at order 3, uniform samples, 100 draws each (float64 condition numbers).

    Observed for Legendre, D = 2 (K = 10): n = 16 median ≈ 160, max ≈ 3e4 (n is barely above K);
    n = 32 median ≈ 14, max ≈ 80; n = 64 median ≈ 6, max ≈ 25. D = 3 (K = 20), n = 64: median ≈ 23,
    max ≈ 300. Monomials on the same samples: median ≈ 4e4–3e5 (D = 2) and ≈ 1e5 (D = 3), i.e. 3–4
    orders of magnitude worse, which float32 normal equations (ε ≈ 1e-7) cannot afford.
    """
    rng = np.random.default_rng(0)
    for dim, n, median_bound, max_bound in [(2, 16, 1e3, 1e6), (2, 32, 60, 1e4), (2, 64, 12, 60),
                                            (3, 64, 60, 1e3)]:
        basis = Basis(dim, 3)
        u = rng.random((100, n, dim))
        X = _features_np(basis, u.reshape(-1, dim)).reshape(100, n, -1)
        cond_leg = np.linalg.cond(np.einsum("snk,snl->skl", X, X))
        M = _monomials(basis.table, u.reshape(-1, dim)).reshape(100, n, -1)
        cond_mono = np.linalg.cond(np.einsum("snk,snl->skl", M, M))
        assert np.median(cond_leg) < median_bound and cond_leg.max() < max_bound, (dim, n)
        if n >= 32:
            assert np.median(cond_mono) > 1e3 * np.median(cond_leg), (dim, n)


def test_float32_integral_error_legendre_vs_monomials():
    """docs/design.md §4 in miniature: float32 normal equations at order 3, D = 3, 256 samples.

    The integrand is a random cubic, so the exact fit has the exact integral. Observed: the Legendre
    fit's integral is off by 6e-8, the monomial fit's (same float32 Cholesky) by 2e-4, 3000× more.
    """
    basis = Basis(3, 3)
    rng = np.random.default_rng(3)
    u = rng.random((256, 3)).astype(np.float32)
    c = rng.normal(size=basis.num_coeffs)
    X = _features_np(basis, u)
    y = (X @ c).astype(np.float32)

    def f32_solve(A, b):
        A, b = jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32)
        return np.asarray(jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(A), True), b), np.float64)

    Xf = X.astype(np.float32)
    err_leg = abs(f32_solve(Xf.T @ Xf, Xf.T @ y)[0] - c[0])
    M = _monomials(basis.table, u.astype(np.float64)).astype(np.float32)
    beta = f32_solve(M.T @ M, M.T @ y)
    # ∫ u^α = Π 1/(α_d + 1); the reference from a float64 monomial solve of the same data.
    moments = np.prod(1.0 / (basis.table + 1.0), axis=1)
    M64 = M.astype(np.float64)
    beta64 = np.linalg.solve(M64.T @ M64, M64.T @ y.astype(np.float64))
    assert abs(moments @ beta64 - c[0]) < 1e-4                     # the data itself is fine
    err_mono = abs(moments @ beta - c[0]) if np.all(np.isfinite(beta)) else np.inf
    assert err_leg < 1e-4
    assert err_mono > 100 * err_leg
