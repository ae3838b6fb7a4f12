"""Regression machinery: statistics, LS, SGD, CV estimates, α, cross-fitting, degenerate input."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fast_compile_env

from jaxmcv.estimators import (Basis, crossfit_estimate, crossfit_masks, cv_estimate, features, fit_ls,
                               fit_mask, optimal_alpha, sgd_fit, solve_ls, stats_cv_estimate,
                               stats_init, stats_mean, stats_merge, stats_optimal_alpha, stats_update)

_phi = jax.jit(jax.vmap(features, in_axes=(None, 0)))
B23 = Basis(2, 3)                 # the standard case of most tests: K = 10, n = 64, C = 3 (one compile)
N, C3 = 64, 3


def _samples(basis, n, seed, C=1):
    rng = np.random.default_rng(seed)
    u = rng.random((n, basis.dim)).astype(np.float32)
    return jnp.asarray(u), _phi(basis, jnp.asarray(u)), jnp.asarray(rng.integers(0, C, n), jnp.int32)


@functools.partial(jax.jit, static_argnames=("C", "basis", "full", "cross"))
def _pipeline(X, y, cl, mask, min_samples, *, C, basis, full, cross=True):
    """Everything a caller does with one pixel's samples, in one compilation (cross: + a cross-fit;
    full: + SGD and a cross-fit with optimal α)."""
    coeffs = fit_ls(X, y, cl, C, mask, min_samples=min_samples)
    stats = stats_update(stats_init(C, basis.num_coeffs, X.dtype), X, y, cl, None, mask)
    alpha = optimal_alpha(coeffs, X, y, cl, mask)
    fit = lambda p, yy, c, m: fit_ls(p, yy, c, C, m, min_samples=min_samples)
    out = dict(coeffs=coeffs, est=cv_estimate(coeffs, basis, X, y, 1.0, cl, mask), alpha=alpha,
               est_opt=cv_estimate(coeffs, basis, X, y, alpha, cl, mask),
               stats_est=stats_cv_estimate(stats, coeffs), stats_alpha=stats_optimal_alpha(stats, coeffs),
               mean=stats_mean(stats), n=stats.n, fitted=fit_mask(stats, min_samples),
               g=jnp.sum(coeffs[jnp.clip(cl, 0, C - 1)] * X, -1))
    if cross or full:
        out["cross"] = crossfit_estimate(fit, basis, X, y, cl, C, mask)
    if full:
        out["cross_opt"] = crossfit_estimate(fit, basis, X, y, cl, C, mask, "optimal")
        out["sgd"] = sgd_fit(X, y, cl, C, 0.01, mask=mask)
    return out


def _std(X, y, cl, mask=None, min_samples=0.0):
    """The standard shapes (N × 10, C = 3), always with a mask: one compilation for all tests."""
    mask = jnp.ones(y.shape, bool) if mask is None else mask
    return _pipeline(X, y, cl, mask, min_samples, C=C3, basis=B23, full=True)


def _finite(out):
    return all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(out))


# ---------------------------------------------------------------------------------------- statistics

def test_stats_streaming_merge_and_masks():
    """Every call has the same shapes and arguments (weights, masks): one compilation."""
    _, X, cl = _samples(B23, N, 0, C=C3)
    K = B23.num_coeffs
    y = jnp.asarray(np.random.default_rng(1).normal(size=N) + 3, jnp.float32)
    w = jnp.asarray(np.random.default_rng(2).random(N) + 0.5, jnp.float32)
    idx = jnp.arange(N)
    update = lambda X, y, cl, m: stats_update(stats_init(C3, K), X, y, cl, w, m)
    full = update(X, y, cl, idx >= 0)
    merged = stats_merge(update(X, y, cl, idx < 20), update(X, y, cl, idx >= 20))
    for got, ref in zip(jax.tree.leaves(merged), jax.tree.leaves(full)):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    Xn, yn, wn, cn = (np.asarray(v, np.float64) for v in (X, y, w, cl))
    derived = jax.jit(lambda st: (st.n, st.W, st.XtX, st.Xty, st.sum_y, st.sum_y2))(full)
    n, W, XtX, Xty, sum_y, sum_y2 = (np.asarray(v, np.float64) for v in derived)
    for c in range(C3):
        s = cn == c
        assert n[c] == s.sum() and np.isclose(W[c], wn[s].sum(), rtol=1e-5)
        np.testing.assert_allclose(XtX[c], (wn[s, None] * Xn[s]).T @ Xn[s], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(Xty[c], (wn[s] * yn[s]) @ Xn[s], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(sum_y[c], wn[s] @ yn[s], rtol=1e-5)
        np.testing.assert_allclose(sum_y2[c], wn[s] @ yn[s] ** 2, rtol=1e-5)
    # Padding: masked entries are ignored even when they hold NaN / inf; so are out-of-range clusters.
    keep = idx < 48
    masked = update(jnp.where(keep[:, None], X, jnp.nan), jnp.where(keep, y, jnp.inf), cl, keep)
    stray = update(X, y, jnp.where(keep, cl, jnp.where(cl > 0, -1, 7)), idx >= 0)
    ref = update(X, y, cl, keep)
    for got_a, got_b, r in zip(jax.tree.leaves(masked), jax.tree.leaves(stray), jax.tree.leaves(ref)):
        np.testing.assert_allclose(got_a, r, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(got_b, r, rtol=1e-6, atol=1e-6)
    # Identical samples: the centred moments are exactly zero (no Σφφᵀ − nφ̄φ̄ᵀ cancellation).
    same = update(jnp.tile(X[:1], (N, 1)), jnp.full((N,), 0.1), cl, idx >= 0)
    assert float(jnp.abs(same.M_phiphi).max()) < 1e-10 and float(jnp.abs(same.M_yy).max()) < 1e-10


# ---------------------------------------------------------------------------- polynomial exactness

@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_polynomial_exactness(dim, order):
    """y = c·φ exactly, 3 clusters with their own polynomials and 2K+1, 3K, 4K samples: LS
    recovers c (normal equations in float32: error ≈ cond·ε ≲ 1e-4) and the CV estimate (α = 1 or
    optimal, same-sample, streamed, cross-fitted) is the integral c[0]."""
    basis = Basis(dim, order)
    K = basis.num_coeffs
    rng = np.random.default_rng(10 * dim + order)
    counts = [2 * K + 1, 3 * K, 4 * K]
    cl = jnp.asarray(np.repeat(np.arange(C3), counts)[rng.permutation(sum(counts))], jnp.int32)
    X = _phi(basis, jnp.asarray(rng.random((sum(counts), dim)), jnp.float32))
    c_true = jnp.asarray(rng.normal(size=(C3, K)), jnp.float32)
    y = jnp.sum(c_true[cl] * X, axis=-1)
    out = _pipeline(X, y, cl, jnp.ones(cl.shape, bool), 0.0, C=C3, basis=basis, full=False,
                    cross=order == 3)
    np.testing.assert_allclose(out["coeffs"], c_true, atol=2e-4)
    for key in ("est", "est_opt", "stats_est"):
        np.testing.assert_allclose(out[key], c_true[:, 0], atol=2e-5, err_msg=key)
    if order > 0:                                 # in-sample LS with an intercept: Cov(y, g) = Var(g)
        np.testing.assert_allclose(out["alpha"], 1.0, atol=1e-3)
        np.testing.assert_allclose(out["stats_alpha"], 1.0, atol=1e-3)
    if order == 3:                                # (compiled at order 3 only, to keep the file fast)
        # Cross-fitting on halves of 1.5K and 2K samples (halves of ≈ K are ill-conditioned). At
        # 1.5K, A's smallest eigenvalue can be ≈ 3λ: the refined ridge keeps (1/4)³ of its bias
        # there (observed 2e-3 for D = 2, order 3; float64 gives the same, so it is not rounding).
        np.testing.assert_allclose(out["cross"][1:], c_true[1:, 0], atol=5e-3)


def test_scale_invariance_no_rescaling_needed():
    """Radiance 1e-8 … 1e8 (docs/design.md §4): the solve is linear in y, so c(s·y) = s·c(y) in float32."""
    _, X, cl = _samples(B23, N, 3, C=C3)
    y = jnp.exp(3 * X[:, 1] / np.sqrt(3)) * (1 + 0.1 * X[:, 5])
    ref = _std(X, y, cl)
    for s in (1e-8, 1e8):
        got = _std(X, s * y, cl)
        for key in ("coeffs", "est", "stats_est", "mean", "cross", "sgd"):
            # Cross-fit halves have ≈ K samples here: their cond amplifies rounding, hence 1e-3.
            tol = 1e-3 if key == "cross" else 2e-5
            scale = float(jnp.abs(ref[key]).max())
            np.testing.assert_allclose(got[key] / s, ref[key], rtol=tol, atol=tol * scale, err_msg=key)
        np.testing.assert_allclose(got["alpha"], ref["alpha"], rtol=1e-4)
    wide = jnp.asarray(np.logspace(-8, 8, N), jnp.float32)       # one pixel spanning the whole range
    assert _finite(_std(X, wide, cl))


# ------------------------------------------------------------------------------- degenerate input

def test_degenerate_inputs_are_finite_and_fall_back():
    """Every case uses the standard shapes (padding by mask), so they share one compilation."""
    K = B23.num_coeffs
    _, X, cl = _samples(B23, N, 4, C=2)                         # cluster 2 is empty
    y = jnp.exp(X[:, 1])
    idx = jnp.arange(N)

    # Fewer samples than coefficients (4 < K): fitted with the ridge (finite), or not under 3K.
    few = idx < 4
    out = _std(X, y, cl * 0, few)
    assert _finite(out)
    out = _std(X, y, cl * 0, few, 3.0 * K)
    assert not bool(out["fitted"][0])
    np.testing.assert_array_equal(out["coeffs"], 0)
    np.testing.assert_allclose(out["est"][0], jnp.mean(y[:4]), rtol=1e-6)           # plain mean
    np.testing.assert_allclose(out["cross"][0], jnp.mean(y[:4]), rtol=1e-6)

    # Identical samples (rank-1 XᵀX): g interpolates the value, every estimate is the mean.
    X1 = jnp.tile(X[:1], (N, 1))
    out = _std(X1, jnp.full((N,), 5.0), cl * 0)
    assert _finite(out)
    np.testing.assert_allclose(out["g"], 5.0, rtol=1e-6)
    for key in ("est", "est_opt", "stats_est", "cross", "cross_opt"):
        np.testing.assert_allclose(out[key][0], 5.0, rtol=1e-6, err_msg=key)
    np.testing.assert_allclose(out["alpha"][0], 1.0)                                   # Var(g) = 0

    # Collinear samples (u0 = u1): a cubic in t is still fitted exactly on the diagonal. (∫g over
    # the square is not determined by such data; the ridge keeps it finite and float64 agrees.)
    t = jnp.linspace(0, 1, N)[:, None]
    Xc = _phi(B23, jnp.concatenate([t, t], 1))
    yc = 1 + t[:, 0] - 2 * t[:, 0] ** 2 + t[:, 0] ** 3
    out = _std(Xc, yc, cl * 0)
    assert _finite(out)
    np.testing.assert_allclose(out["g"], yc, atol=1e-4)

    # A single sample; all-zero y; a cluster without samples (coefficients 0, estimate 0, α = 1).
    out = _std(X, y, cl * 0, idx < 1)
    np.testing.assert_allclose(out["est"][0], y[0], rtol=1e-6)
    out = _std(X, 0 * y, cl)
    assert _finite(out)
    for key in ("coeffs", "est", "cross", "sgd"):
        np.testing.assert_array_equal(out[key], 0, err_msg=key)
    out = _std(X, y, cl)
    assert _finite(out) and out["n"][2] == 0
    np.testing.assert_array_equal(out["coeffs"][2], 0)
    for key in ("est", "est_opt", "stats_est", "mean", "cross", "cross_opt"):
        assert float(out[key][2]) == 0.0, key
    assert float(out["alpha"][2]) == 1.0 and float(out["stats_alpha"][2]) == 1.0
    assert _finite(solve_ls(stats_init(C3, K)))                                      # no data at all

    # Gradients through a degenerate solve stay finite too.
    est = lambda yy: jnp.sum(cv_estimate(fit_ls(X1, yy, None, 1), B23, X1, yy))
    grad = jax.jit(jax.grad(est))(jnp.full((N,), 5.0))
    assert _finite(grad)


# --------------------------------------------------------------------- variance reduction & bias

_INTEGRANDS = {   # name: (f, exact integral over [0, 1]^2)
    "smooth": (lambda u: jnp.exp(u[:, 0] + u[:, 1]), (np.e - 1) ** 2),
    "step": (lambda u: (u[:, 0] + u[:, 1] > 1.2).astype(jnp.float32), 0.8 ** 2 / 2),
    "checker": (lambda u: ((jnp.floor(4 * u[:, 0]) + jnp.floor(4 * u[:, 1])) % 2).astype(jnp.float32),
                0.5),
}


@functools.partial(jax.jit, static_argnames=("basis", "cross"))
def _fit_estimate(X, y, basis, cross):
    fit = lambda p, yy, c, m: fit_ls(p, yy, c, 1, m)
    if cross:
        return crossfit_estimate(fit, basis, X, y, None, 1)[0]
    return cv_estimate(fit(X, y, None, None), basis, X, y)[0]


@functools.lru_cache(maxsize=None)
def _study(order: int, cross: bool, n: int = 64, keys: int = 512):
    """CV vs plain MC on the same samples, 512 replicates × 64 samples (fixed key), every integrand at
    once (one vmap over keys × integrands, so one compilation). Returns {name: summary}."""
    basis = Basis(2, order)
    u = jax.random.uniform(jax.random.key(42), (keys, n, 2))
    X = jax.vmap(_phi, in_axes=(None, 0))(basis, u)
    ys = jnp.stack([jax.vmap(f)(u) for f, _ in _INTEGRANDS.values()])           # (3, keys, n)
    cv = jax.vmap(jax.vmap(_fit_estimate, (0, 0, None, None)), (None, 0, None, None))(X, ys, basis, cross)
    summary = {}
    for (name, (_, F)), cv_k, y_k in zip(_INTEGRANDS.items(), np.asarray(cv, np.float64),
                                         np.asarray(ys, np.float64)):
        mc = y_k.mean(axis=1)
        d = (cv_k - F) ** 2 - (mc - F) ** 2                     # paired: same samples for both
        summary[name] = dict(ratio=np.mean((cv_k - F) ** 2) / np.mean((mc - F) ** 2),
                             d_se=d.mean() / (d.std(ddof=1) / np.sqrt(keys)), bias=cv_k.mean() - F,
                             bias_se=(cv_k.mean() - F) / (cv_k.std(ddof=1) / np.sqrt(keys)))
    return summary


def test_variance_reduction_smooth():
    """exp(u0 + u1). Observed MSE ratio to MC: order 1 ≈ 0.05, order 3 ≈ 4e-5. Same-sample order-3
    bias is visible against that tiny variance (≈ −7 se, −3e-4 absolute, 1e-4 of F); cross-fitting
    removes it (≈ −1 se) at ≈ 1.45× the same-sample MSE."""
    F = _INTEGRANDS["smooth"][1]
    r1, r3, x3 = _study(1, False)["smooth"], _study(3, False)["smooth"], _study(3, True)["smooth"]
    assert r1["ratio"] < 0.1 and r1["d_se"] < -10
    assert r3["ratio"] < 1e-3 and abs(r3["bias"]) < 1e-3 * F
    assert x3["ratio"] < 1e-3 and abs(x3["bias_se"]) < 3


def test_step_integrand_no_worse_than_mc():
    """A step u0 + u1 > 1.2: the paired MSE difference CV − MC is at most 3 standard errors above
    zero (observed: CV is better, ratio ≈ 0.4, −9 se); cross-fitted: unbiased within 3 se."""
    for order in (1, 3):
        r = _study(order, False)["step"]
        assert r["d_se"] < 3 and r["ratio"] < 1.0
    x = _study(3, True)["step"]
    assert x["d_se"] < 3 and abs(x["bias_se"]) < 3


def test_integrand_orthogonal_to_basis_costs_little():
    """Adversarial: a 4×4 checkerboard is (nearly) orthogonal to low-order polynomials, so the CV
    only adds fitting noise. Observed MSE ratio to MC: order 1 ≈ 1.04, order 3 ≈ 1.3 (K = 10 of 64
    samples); bounds 1.15 and 1.6. This is why clusters below ≈ 3K samples are not fitted."""
    assert _study(1, False)["checker"]["ratio"] < 1.15
    assert _study(3, False)["checker"]["ratio"] < 1.6


# ------------------------------------------------------------------------------------------- alpha

def test_optimal_alpha_matches_numpy():
    _, X, cl = _samples(B23, N, 6, C=C3)
    coeffs = jnp.asarray(np.random.default_rng(5).normal(size=(C3, 10)), jnp.float32)
    g = np.asarray(jnp.sum(coeffs[cl] * X, -1), np.float64)
    noise = np.random.default_rng(7).normal(size=N)
    y = jnp.asarray(np.asarray([0.7, -1.5, 2.0])[np.asarray(cl)] * g + noise, jnp.float32)
    alpha = optimal_alpha(coeffs, X, y, cl)
    for c in range(C3):
        s = np.asarray(cl) == c
        cov = np.cov(np.asarray(y, np.float64)[s], g[s], bias=True)
        np.testing.assert_allclose(alpha[c], cov[0, 1] / cov[1, 1], rtol=1e-4)
    stats = stats_update(stats_init(C3, 10), X, y, cl)
    np.testing.assert_allclose(stats_optimal_alpha(stats, coeffs), alpha, rtol=1e-4)
    np.testing.assert_allclose(optimal_alpha(coeffs.at[:, 1:].set(0), X, y, cl), 1.0)
    # Eq. 4: α multiplies G too, so a constant CV (g ≡ G) gives the plain mean for any α.
    const = jnp.zeros((C3, 10)).at[:, 0].set(7.0)
    np.testing.assert_allclose(cv_estimate(const, B23, X, y, 0.3, cl), stats_mean(stats),
                               rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------------- SGD

def test_sgd_single_pass_matches_reference_loop():
    """One pass, batch 1, lr 0.01 (the paper's setting) against a NumPy loop; clusters independent."""
    _, X, cl = _samples(B23, N, 8, C=C3)
    y = jnp.asarray(np.random.default_rng(9).normal(size=N) + 2, jnp.float32)
    got = sgd_fit(X, y, cl, C3, 0.01)
    ref = np.zeros((C3, 10))
    Xn, yn, cn = np.asarray(X, np.float64), np.asarray(y, np.float64), np.asarray(cl)
    for i in range(N):
        ref[cn[i]] -= 0.01 * (ref[cn[i]] @ Xn[i] - yn[i]) * Xn[i]
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    # A cluster's coefficients depend only on its own samples, in stream order (masked others).
    alone = sgd_fit(X, y, cl * 0, C3, 0.01, mask=cl == 1)
    np.testing.assert_allclose(got[1], alone[0], rtol=1e-6, atol=1e-7)
    # Two passes from given coefficients, some samples masked: the per-sample path (a scan over
    # the samples sorted by cluster) against the NumPy loop in stream order.
    c0 = np.random.default_rng(10).normal(size=(C3, 10)) * 0.1
    keep = np.random.default_rng(11).random(N) < 0.7
    got2 = sgd_fit(X, y, cl, C3, 0.01, passes=2, mask=jnp.asarray(keep), coeffs0=jnp.asarray(c0, jnp.float32))
    ref2 = c0.copy()
    for _ in range(2):
        for i in np.flatnonzero(keep):
            ref2[cn[i]] -= 0.01 * (ref2[cn[i]] @ Xn[i] - yn[i]) * Xn[i]
    # the same tolerance as above: float32 updates against the float64 loop over ~2N steps
    np.testing.assert_allclose(got2, ref2, rtol=1e-5, atol=1e-6)
    # Batches average each cluster's own samples; min_samples zeroes sparse clusters.
    np.testing.assert_array_equal(sgd_fit(X, y, cl, C3, 0.01, batch_size=4, min_samples=1000), 0)


def test_sgd_converges_to_direct_solution():
    """exp(u0 + u1), order 1, 64 samples; passes 1, 10, 100, 1000 (continued with coeffs0 in chunks
    of 10 passes, which is exactly more passes: plain SGD has no optimizer state). Full batch
    (gradient descent, lr 0.5) reaches the LS solution; batch 1 at lr 1e-3 decreases to the O(lr)
    limit cycle of constant-step SGD (observed ≈ 2e-3)."""
    basis = Basis(2, 1)
    _, X, cl = _samples(basis, N, 11)
    y = jnp.exp(X[:, 1] / np.sqrt(3) + X[:, 2] / np.sqrt(3) + 1)
    direct = fit_ls(X, y, cl, 1)
    zero = jnp.zeros((1, 3))
    for batch, lr, final in [(N, 0.5, 1e-5), (1, 1e-3, 5e-3)]:
        one = lambda passes, c0: sgd_fit(X, y, cl, 1, lr, passes, batch, coeffs0=c0)
        c1, c10 = one(1, zero), one(10, zero)
        c = c1
        for _ in range(9):
            c = one(1, c)
        np.testing.assert_allclose(c, c10, rtol=1e-6, atol=1e-6)
        c, errs = c10, [float(jnp.abs(c1 - direct).max()), float(jnp.abs(c10 - direct).max())]
        for chunk in range(1, 100):
            c = one(10, c)
            if chunk in (9, 99):
                errs.append(float(jnp.abs(c - direct).max()))
        assert all(b <= a * 1.001 for a, b in zip(errs, errs[1:])), errs
        assert errs[0] > 0.1 and errs[-1] < final, errs


# ------------------------------------------------------------------------- the step-size guard

LR_SWEEP = [1e-6, 1e-4, 1e-2, 0.1, 0.5, 1.0, 10.0, 100.0, 1e3]


def test_sgd_step_never_overshoots():
    """One step on one sample (order 3 in 2-D: ‖φ‖² up to 70) from random coefficients, lr swept:
    the sample's residual shrinks by exactly 1 − min(lr, 1/‖φ‖²)‖φ‖² ∈ [0, 1) (no overshoot, 0 once
    lr ≥ 1/‖φ‖²: the projection), the same for the centred SGD (‖φ'‖²) and a batch (the mean ‖φ‖²
    of its samples bounds its Hessian's largest eigenvalue, so a full-batch step never increases
    the batch's loss); plain SGD while lr‖φ‖² ≤ 1."""
    from jaxmcv.estimators._regression import sgd_fit_centred

    rng = np.random.default_rng(21)
    u = rng.random((8, 2)).astype(np.float32)
    u[0] = (0.97, 0.03)                                          # near a corner: ‖φ‖² ≈ 50
    X = _phi(B23, jnp.asarray(u))
    c0 = jnp.asarray(rng.normal(size=(1, 10)), jnp.float32)
    y = jnp.asarray(rng.normal(size=8) * 3, jnp.float32)
    one = jnp.arange(8) == 0
    phi2 = float(X[0] @ X[0])
    assert phi2 > 20                                             # lr 0.1 would overshoot unguarded
    r0 = float(c0[0] @ X[0] - y[0])
    z = jnp.zeros((1,))
    # Tolerances: float32 residuals c·φ − y of ten terms with ‖φ‖² ≈ 50 and |c| ~ 1 carry rounding
    # of about 1e-6 of the terms' size, a few times |r0|·1e-6; rtol 1e-4 (with atol 1e-5 |r| for a
    # residual the projection drives to 0) is a hundred times that, while a step that overshoots or
    # is unguarded misses by O(1). The plain-SGD branch compares one fused update c0 − lr r0 φ:
    # rtol/atol 1e-6, a few ulps of coefficients of size ~1.
    for lr in LR_SWEEP:
        c = sgd_fit(X, y, None, 1, lr, mask=one, coeffs0=c0)
        gain = min(lr, 1 / phi2) * phi2
        np.testing.assert_allclose(float(c[0] @ X[0] - y[0]), (1 - gain) * r0, rtol=1e-4, atol=1e-5 * abs(r0))
        if lr * phi2 <= 1:   # plain SGD: the guard's factor is exactly 1
            np.testing.assert_allclose(c, c0 - lr * r0 * X[0], rtol=1e-6, atol=1e-6)
        # centred: c_0 is set to the running mean (y_0), then the slopes step by min(lr, 1/‖φ'‖²)
        cc, _, _ = sgd_fit_centred(X, y, jnp.zeros(8, jnp.int32), 1, lr, one, c0, z, z)
        p2 = phi2 - 1.0
        r1 = float(c0[0, 1:] @ X[0, 1:])                          # residual after c_0 = y_0
        np.testing.assert_allclose(float(cc[0] @ X[0] - y[0]), (1 - min(lr, 1 / p2) * p2) * r1,
                                   rtol=1e-4, atol=1e-5 * abs(r1))
        # a full batch of 8: gradient descent with step min(lr, 1/mean‖φ‖²) never increases the loss
        loss = lambda c: float(jnp.mean((X @ c[0] - y) ** 2))  # noqa: E731
        assert loss(sgd_fit(X, y, None, 1, lr, batch_size=8, coeffs0=c0)) <= loss(c0) * (1 + 1e-6)


def test_sgd_stays_bounded_at_any_learning_rate():
    """Ten passes over 64 noisy samples of exp(u0 + u1) (order 3: ‖φ‖² up to 70): finite, and
    bounded by the projection property (each step moves c towards every point that fits its sample
    exactly, so the distance to the LS solution, which fits them nearly, cannot run away; 10× the
    LS solution's norm is a loose bound; unguarded, lr 0.5 already overflowed to NaN here)."""
    u, X, cl = _samples(B23, N, 22)
    y = jnp.exp(u[:, 0] + u[:, 1]) + jnp.asarray(np.random.default_rng(22).normal(size=N) * 0.3, jnp.float32)
    bound = 10 * float(jnp.abs(fit_ls(X, y, cl, 1)).max())
    for lr in LR_SWEEP:
        for batch in (1, 8):
            c = sgd_fit(X, y, cl, 1, lr, passes=10, batch_size=batch)
            assert np.isfinite(np.asarray(c)).all() and float(jnp.abs(c).max()) < bound, (lr, batch, c)


def test_sgd_guard_rule():
    """`sgd_guard` (the divergence fallback): a fit whose residuals vary more than DIVERGED_RATIO ×
    y's, or with a non-finite coefficient or α, is diverged and zeroed (the plain mean); an LS fit,
    a small SGD fit and an empty cluster are returned bit for bit; α = optimal never diverges."""
    from jaxmcv.estimators._regression import DIVERGED_RATIO, sgd_guard, stats_residual_m2

    u, X, cl = _samples(B23, N, 23, C=C3)
    y = jnp.exp(u[:, 0] + u[:, 1])
    stats = stats_update(stats_init(4, 10), X, y, cl)            # cluster 3 is empty
    ls = fit_ls(X, y, cl, 4)
    ok = jnp.concatenate([ls[:2], sgd_fit(X, y, cl, 4, 0.01)[2:]])
    c, d = sgd_guard(stats, ok)
    assert not np.asarray(d).any()
    np.testing.assert_array_equal(c, ok)
    bad = ok.at[0, 1:].multiply(40.0).at[1, 2].set(jnp.nan).at[2].set(jnp.inf)
    c, d = sgd_guard(stats, bad)
    np.testing.assert_array_equal(d, [True, True, True, False])
    np.testing.assert_array_equal(c[:3], 0)
    ratio = stats_residual_m2(stats, bad.at[1:].set(0)) / stats.M_yy
    assert float(ratio[0]) > DIVERGED_RATIO
    np.testing.assert_array_equal(sgd_guard(stats, ok, jnp.nan)[1], [True] * 4)
    alpha = stats_optimal_alpha(stats, bad.at[1:].set(0))
    assert not bool(sgd_guard(stats, bad.at[1:].set(0), alpha)[1][0])   # M2(α*) ≤ M_yy always


def lr_sweep_arrays(path):
    """The rendered lr sweep (module doc of `jaxmcv.estimators._regression`): RMC (SGD from zero,
    light tree) and MCV (SGD from the running mean, light-tree regime) on cornell-box:lights=32,
    8×8 at 32 spp, over R = 8 fixed keys, against MC with the light tree on the same keys; one
    compilation per estimator (lr is a traced leaf; value and d/d lr together). Written to the
    .npz ``path``, keys "MC" and "name|i|field" (i: the index into LR_SWEEP)."""
    import equinox as eqx

    import jaxmcv
    from jaxmcv import MC, MCV, RMC, render

    scene = jaxmcv.load_scene("cornell-box:lights=32", resolution=(8, 8))
    spp, keys = 32, [jax.random.key(100 + k) for k in range(8)]
    mc = jax.jit(lambda key: render(scene, MC(light_sampler="tree", sampler="independent"), spp=spp, key=key).rgb)
    out = {"MC": np.stack([np.asarray(mc(k)) for k in keys])}
    for name, est in (("RMC", RMC(solver="sgd", light_sampler="tree", sampler="independent")), ("MCV", MCV(solver="sgd", sampler="independent"))):
        def loss(lr, key, est=est):
            r = render(scene, eqx.tree_at(lambda e: e.lr, est, lr), spp=spp, key=key)
            return jnp.mean(r.rgb), (r.rgb, r.variance, r.stats["diverged"])

        f = jax.jit(jax.value_and_grad(loss, has_aux=True))
        for i, lr in enumerate(LR_SWEEP):
            runs = [f(jnp.asarray(lr, jnp.result_type(float)), k) for k in keys]
            out[f"{name}|{i}|rgb"] = np.stack([np.asarray(r[0][1][0]) for r in runs])
            out[f"{name}|{i}|var"] = np.stack([np.asarray(r[0][1][1]) for r in runs])
            out[f"{name}|{i}|diverged"] = np.array(sum(int(r[0][1][2].sum()) for r in runs))
            out[f"{name}|{i}|grad"] = np.array([float(r[1]) for r in runs])
    np.savez(path, **out)


@pytest.fixture(scope="module")
def lr_sweep(tmp_path_factory):
    """`lr_sweep_arrays`, run in a subprocess with XLA's faster-compiling legacy emitters
    (conftest.fast_compile_env; three compile-bound programs): the same keys and samples, the same
    values to float32 rounding, and the checks below are in standard errors. As a dict: "MC", and
    (name, lr) -> dict(rgb, var, diverged, grad)."""

    path = tmp_path_factory.mktemp("lr_sweep") / "lr_sweep.npz"
    code = (f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import test_regression; "
            f"test_regression.lr_sweep_arrays({str(path)!r})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=fast_compile_env(JAX_PLATFORMS="cpu"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = {}
    with np.load(path) as z:
        out["MC"] = z["MC"]
        for name in ("RMC", "MCV"):
            for i, lr in enumerate(LR_SWEEP):
                r = {k: z[f"{name}|{i}|{k}"] for k in ("rgb", "var", "grad")}
                out[name, lr] = dict(r, diverged=int(z[f"{name}|{i}|diverged"]))
    return out


@pytest.mark.parametrize("name", ["RMC", "MCV"])
def test_sgd_learning_rate_sweep_renders(lr_sweep, name):
    """lr 1e-6 … 1e3 (unguarded, on these renders: RMC's CV moved pixels by 25 standard errors at
    lr 0.5 and its image mean to 8000× MC's at lr 1, MCV's by 300 SE at lr 1; both gave Inf at 10):
    - every image and every d(image mean)/d lr is finite;
    - no runaway: in every pixel-channel the CV's correction to the estimate from the same samples
      at lr 1e-6 (practically the plain mean) is within 10 of that estimate's standard errors. With
      the guard a fit's residuals vary at most √2× as much as y, so g varies at most (1 + √2)× as
      much, and a correction mean(α g) of 4 of its own SE is (1 + √2)·4 ≈ 10 SE (measured ≤ 3);
    - the image mean over the 8 keys is within 3 standard errors of MC's over the same keys (the
      standard error of the difference of two means, each from the spread of its 8 image means,
      about 5% here: the same-sample bias of SGD from zero, about −lr (K − 1) relative at small lr,
      −2% at 0.01, is below this resolution);
    - a CV estimate α G + mean(y − α g) is not positivity-preserving (a linear correction, as for
      LS CVs), so pixels may be negative where the integrand is not, but only by noise: no
      pixel-channel below −4 of its own standard errors (measured ≥ −0.6)."""
    ref = lr_sweep["MC"].mean(axis=(1, 2, 3))
    base = lr_sweep[name, LR_SWEEP[0]]
    lines = []
    for lr in LR_SWEEP:
        r = lr_sweep[name, lr]
        rgb, var = r["rgb"], r["var"]
        assert np.isfinite(rgb).all() and np.isfinite(var).all() and np.isfinite(r["grad"]).all(), lr
        jump = float(np.max(np.abs(rgb - base["rgb"]) / np.sqrt(base["var"] + 1e-30)))
        a = rgb.mean(axis=(1, 2, 3))
        se = np.sqrt(a.var(ddof=1) / a.size + ref.var(ddof=1) / ref.size)
        z = (a.mean() - ref.mean()) / se
        low = float((rgb / np.sqrt(np.maximum(var, 1e-30))).min())
        lines.append(f"{name} lr {lr:g}: mean {a.mean():.4f} (MC {ref.mean():.4f}, {z:+.2f} SE), CV correction "
                     f"≤ {jump:.2f} SE, min {rgb.min():.3f} ({low:+.2f} own SE), diverged fits {r['diverged']}, "
                     f"d/dlr {np.mean(r['grad']):.3g}")
        assert jump < 10 and abs(z) < 3 and low > -4, lines[-1]
    print("\n" + "\n".join(lines))


# ---------------------------------------------------------------------------------- cross-fitting

def test_crossfit_masks_balanced():
    _, _, cl = _samples(B23, N, 12, C=C3)
    mask = jnp.arange(N) < 61
    even, odd = crossfit_masks(cl, C3, N, mask)
    assert not bool(jnp.any(even & odd)) and bool(jnp.all((even | odd) == mask))
    for c in range(C3):
        s = cl == c
        assert abs(int(jnp.sum(even & s)) - int(jnp.sum(odd & s))) <= 1
    with pytest.raises(ValueError, match="alpha"):
        crossfit_estimate(lambda *a: None, B23, None, jnp.zeros(N), cl, C3, mask, "best")


# ------------------------------------------------------------------ float64 agreement and gradients

# Run with the default float dtype of the process: float32 here, float64 in a JAX_ENABLE_X64=1
# subprocess. Every case has the same shapes (n = 60, mask), so each process compiles `case` once.
_SCRIPT = textwrap.dedent('''
    import functools, jax, jax.numpy as jnp, numpy as np
    from jaxmcv.estimators import Basis, features, fit_ls, sgd_fit, cv_estimate, optimal_alpha

    def compute():
        dt = jnp.result_type(float)
        basis, b1 = Basis(2, 3), Basis(2, 1)
        phi = jax.vmap(features, in_axes=(None, 0))
        rng = np.random.default_rng(0)
        u = jnp.asarray(rng.random((60, 2)).astype(np.float32), dt)
        cl = jnp.asarray(rng.integers(0, 2, 60), jnp.int32)
        y = jnp.exp(u[:, 0] + 2 * u[:, 1]) * (1 + (u[:, 0] > 0.6))
        X, all_ = phi(basis, u), jnp.ones(60, bool)

        @jax.jit
        def case(X, y, cl, mask):
            c = fit_ls(X, y, cl, 3, mask)
            return [cv_estimate(c, basis, X, y, 1.0, cl, mask), optimal_alpha(c, X, y, cl, mask),
                    jnp.where(mask, jnp.sum(c[cl] * X, -1), 0)]

        t = u[:, :1]
        cases = dict(regular=(X, y, cl, all_),                       # cluster 2 is empty
                     few=(X, y, cl, jnp.arange(60) < 4),
                     identical=(jnp.tile(X[:1], (60, 1)), jnp.tile(y[:1], 60), 0 * cl, all_),
                     zeros=(X, 0 * y, cl, all_),
                     collinear=(phi(basis, jnp.concatenate([t, t], 1)), y, cl, all_),
                     huge=(X, 1e8 * y, cl, all_), tiny=(X, 1e-8 * y, cl, all_))
        out = {k: [np.asarray(v).tolist() for v in case(*args)] for k, args in cases.items()}

        X1, V = phi(b1, u), jnp.asarray([0.3, 0.7], dt)
        @jax.jit
        def est(lr, alpha):                                            # Eq. 16 over 2 clusters
            return jnp.sum(V * cv_estimate(sgd_fit(X1, y, cl, 2, lr), b1, X1, y, alpha, cl))
        lr, alpha = jnp.asarray(0.01, dt), jnp.asarray(0.8, dt)
        g_lr, g_alpha = jax.jit(jax.grad(est, argnums=(0, 1)))(lr, alpha)
        h = 1e-6 if dt == jnp.float64 else 1e-3
        out["grad"] = [float(g_lr), float((est(lr + h, alpha) - est(lr - h, alpha)) / (2 * h)),
                       float(g_alpha), float((est(lr, alpha + h) - est(lr, alpha - h)) / (2 * h))]
        return out
''')


@pytest.fixture(scope="module", autouse=True)
def _x64_process():
    '''Start the float64 run at the module's first test, so that it overlaps the others.'''
    env = fast_compile_env(JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")   # compared to a tolerance
    code = _SCRIPT + "\nimport json; print(json.dumps(compute()))\n"
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def x64_and_x32(_x64_process):
    out, err = _x64_process.communicate(timeout=300)
    assert _x64_process.returncode == 0, err[-2000:]
    scope: dict = {}
    exec(_SCRIPT, scope)
    return json.loads(out.strip().splitlines()[-1]), scope["compute"]()


def test_float64_agrees_with_float32(x64_and_x32):
    '''Same inputs (float32-representable), default dtype float32 vs float64: estimates, α and the
    fitted g at the samples agree to 2e-3 of their scale (the ridge-damped cases "few" and
    "collinear" included; observed ≤ 5e-4), and float32 is finite everywhere.'''
    r64, r32 = x64_and_x32
    for name in ("regular", "few", "identical", "zeros", "collinear", "huge", "tiny"):
        for a, b in zip(r64[name], r32[name]):
            a, b = np.asarray(a), np.asarray(b)
            assert np.all(np.isfinite(b)), name
            scale = max(np.abs(a).max(), 1e-30)
            np.testing.assert_allclose(b, a, rtol=2e-3, atol=2e-3 * scale, err_msg=name)


def test_gradients_match_finite_differences(x64_and_x32):
    '''d(estimate)/d lr through one SGD pass, and d/dα (Eqs. 4, 16). float64: central differences
    with h = 1e-6, rtol 1e-6. float32: h = 1e-3 gives rounding error ≈ ε|f|/h ≈ 1e-3 of |f| ≈ 5
    against derivatives of order 1–50, so rtol 2e-2.'''
    r64, r32 = x64_and_x32
    g_lr, fd_lr, g_a, fd_a = r64["grad"]
    assert abs(g_lr) > 1e-3 and abs(g_a) > 1e-3
    np.testing.assert_allclose(g_lr, fd_lr, rtol=1e-6)
    np.testing.assert_allclose(g_a, fd_a, rtol=1e-6)
    g_lr32, fd_lr32, g_a32, fd_a32 = r32["grad"]
    np.testing.assert_allclose(g_lr32, fd_lr32, rtol=2e-2)
    np.testing.assert_allclose(g_a32, fd_a32, rtol=2e-2)
    np.testing.assert_allclose([g_lr32, g_a32], [g_lr, g_a], rtol=1e-3)


# ----------------------------------------------------------------------- the LAPACK-free solve

@pytest.mark.parametrize("n", [1, 3, 19])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_plain_cholesky_solve_matches_numpy(n, dtype):
    """`_cholesky` / `_cho_solve` (plain jnp, used in place of jaxlib's LAPACK, whose concurrent
    custom calls hung CI) against NumPy on random SPD systems (condition ≲ 1e3): relative error
    within 1e-4 in float32 (≈ κ ε) and 1e-10 in float64; a matrix that is not positive definite
    gives NaN, which `solve_ls` turns into the zero (plain-mean) fit."""
    from jaxmcv.estimators._regression import _cho_solve, _cholesky

    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(n)
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        A = (Q * np.geomspace(1.0, 1e-3, n)) @ Q.T
        b = rng.normal(size=n)
        L = _cholesky(jnp.asarray(A, dtype))
        x = _cho_solve(L, jnp.asarray(b, dtype))
        tol = 1e-4 if dtype == jnp.float32 else 1e-10
        # tol: ≈ κ ε with κ ≤ 1e3 (the docstring); the solve's error scales with κ once more
        np.testing.assert_allclose(np.asarray(L, np.float64), np.linalg.cholesky(A), rtol=tol, atol=tol)
        ref = np.linalg.solve(A, b)
        assert np.abs(np.asarray(x, np.float64) - ref).max() <= tol * 1e3 * np.abs(ref).max()
        if n > 1:
            assert np.isnan(np.asarray(_cholesky(jnp.asarray(-A, dtype)))).any()


def test_fit_ls_compiles_without_lapack():
    """The direct fit's program holds no LAPACK custom call (the CI hang's trigger)."""
    _, X, cl = _samples(B23, N, 3, C=C3)
    y = jnp.asarray(np.random.default_rng(3).normal(size=N), jnp.float32)
    import re

    hlo = fit_ls.lower(X, y, cl, C3).compile().as_text()
    targets = set(re.findall(r'custom_call_target="([^"]+)"', hlo))
    assert not [t for t in targets if re.search("lapack|potrf|trsm|getrf", t, re.I)], targets
    # the check can fail: jnp.linalg.cholesky compiles to a LAPACK custom call here
    ref = jax.jit(jnp.linalg.cholesky).lower(jnp.eye(3)).compile().as_text()
    assert re.search(r'custom_call_target="[^"]*potrf', ref)
