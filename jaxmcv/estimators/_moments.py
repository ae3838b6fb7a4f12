"""Streamed moments of per-sample vectors: count, mean and centred co-moment, merged by Chan et
al.'s pairwise update, so that batches in any split give the same moments up to rounding and
identical samples give exactly zero (co)variance. Kernels for ONE pixel (vmap outside)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._regression import _safe_div


class Moments(eqx.Module):
    """n (): sample count; mean (D,); M2 (D, D) = Σ (x − mean)(x − mean)ᵀ."""

    n: Float[Array, ""]
    mean: Float[Array, " D"]
    M2: Float[Array, "D D"]

    @property
    def sum(self) -> Float[Array, " D"]:
        return self.n * self.mean

    def variance_of_mean(self) -> Float[Array, " D"]:
        """The per-coordinate variance of the mean, Σ(x − x̄)² / (n − 1) / n (0 for n ≤ 1)."""
        return _safe_div(jnp.diagonal(self.M2), self.n * (self.n - 1))


def moments_init(D: int, dtype=None) -> Moments:
    dtype = dtype or jnp.result_type(float)
    return Moments(jnp.zeros((), dtype), jnp.zeros((D,), dtype), jnp.zeros((D, D), dtype))


def moments_merge(a: Moments, b: Moments) -> Moments:
    n = a.n + b.n
    f = _safe_div(b.n, n)
    d = b.mean - a.mean
    return Moments(n, a.mean + f * d, a.M2 + b.M2 + (a.n * f) * d[:, None] * d[None, :])


def moments_update(m: Moments, x: Float[Array, "S D"], valid: Bool[Array, " S"]) -> Moments:
    """`m` with the valid rows of x added (two-pass centred batch moments, then `moments_merge`)."""
    w = valid.astype(m.mean.dtype)
    n = jnp.sum(w)
    mean = _safe_div(jnp.sum(w[:, None] * x, axis=0), n)
    dx = jnp.where(valid[:, None], x - mean, 0)
    return moments_merge(m, Moments(n, mean, dx.T @ dx))
