"""Cluster allocation for MCV's samples (paper §5.3.3, Eq. 16): which cluster each sample draws its
light from, and the Horvitz–Thompson pieces of the unbiased combination.

A sample's cluster is the inverse of the float CDF of the weights V at a uniform: u[CLUSTER] for
"random" (the paper), or for "stratified" the sample's Owen-scrambled radical inverse t
(`sampling.allocation_uniforms`), so the first 2^m samples put one t in each interval of width
2^-m and cluster c gets about V_c n samples at every n, whatever the passes. The widths of the CDF
actually inverted are the selection probabilities used (`selection_cdf`). The CDF lays the clusters
out by decreasing V (`allocation_order`), so the lightest ones, which the stratified form estimates
by Horvitz–Thompson, form one interval at its end and their pool's count is ⌊S V_G⌋ or ⌈S V_G⌉
rather than a sum of each one's rounding (benchmarks/stratified_layout.py measured the difference).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._order import rank_descending
from ._regression import _safe_div

ALLOCATIONS = ("stratified", "random")


def selection_cdf(V: Float[Array, " C"]) -> tuple[Float[Array, " C"], Float[Array, " C"]]:
    """The CDF that allocation inverts (C,) and its widths V_eff (C,), the selection probabilities
    actually used (Σ = 1 exactly at the CDF's end; trailing padding has width 0)."""
    cs = jnp.cumsum(V)
    total = jnp.where(cs[-1] > 0, cs[-1], 1.0)
    cdf = jnp.where(cs >= total, 1.0, cs / total)   # exactly 1 from the last positive weight on,
    return cdf, jnp.diff(jnp.concatenate([jnp.zeros((1,), cdf.dtype), cdf]))   # however XLA divides


def allocate(cdf: Float[Array, " C"], t: Float[Array, " S"]) -> Int[Array, " S"]:
    """Each sample's position in the CDF: its inverse at the allocation uniform t (module doc, 3)."""
    c = jnp.searchsorted(jax.lax.stop_gradient(cdf), t, side="right")
    return jnp.clip(c, 0, cdf.shape[0] - 1).astype(jnp.int32)


def allocation_order(V: Float[Array, " C"]) -> Int[Array, " C"]:
    """The clusters in the order the allocation CDF lays them out (C,): by decreasing weight (ties
    in index order), so that at every spp the Horvitz–Thompson clusters (the lightest) form one
    interval at the CDF's end and their pool gets a nearly fixed count (module doc, 3)."""
    return _order_and_rank(V)[0]


def _order_and_rank(V: Float[Array, " C"]) -> tuple[Int[Array, " C"], Int[Array, " C"]]:
    """(`allocation_order`, each cluster's position in it): the ranks from `_order.rank_descending`
    (no sort for the few dozen clusters of a pixel), the order by scattering them."""
    C = V.shape[0]
    rank = rank_descending(jax.lax.stop_gradient(V))
    return jnp.zeros((C,), jnp.int32).at[rank].set(jnp.arange(C, dtype=jnp.int32), unique_indices=True), rank


def _pool_variance(ht: Bool[Array, " C"], V: Float[Array, " C"], n, sum_y, sum_y2, N):
    """(pooled, Var): the variance estimate of the stratified allocation's Horvitz–Thompson clusters
    ``ht`` (C,) with samples, as one pool (module doc, 7): their estimate is (1/N) Σ_{s∈G} z_s with
    z = y / V_c, of variance n_G s_z² / N² given the pool's count n_G, plus that count's, about
    f (1 − f) (z̄ / N)² with f the fractional part of N V_G (the pool is one interval at the CDF's
    end, so n_G is ⌊N V_G⌋ or ⌈N V_G⌉). pooled: n_G ≥ 2, else s_z² is unknown and each cluster
    keeps its Poisson estimate."""
    inv = _safe_div(jnp.ones_like(V), jnp.where(ht, V, 0.0))
    n_G = jnp.sum(jnp.where(ht, n, 0))
    Z1, Z2 = jnp.sum(sum_y * inv), jnp.sum(sum_y2 * inv * inv)
    zbar = _safe_div(Z1, n_G)
    s2z = jnp.maximum(_safe_div(Z2 - Z1 * zbar, n_G - 1), 0.0)
    NV = N * jnp.sum(jnp.where(ht, V, 0.0))
    f = NV - jnp.floor(jax.lax.stop_gradient(NV))
    pooled = n_G >= 2
    return pooled, jnp.where(pooled, (n_G * s2z + f * (1 - f) * zbar * zbar) / (N * N), 0.0)


def allocation_layout(V: Float[Array, " C"]) -> tuple[Int[Array, " C"], Float[Array, " C"], Float[Array, " C"]]:
    """(order, cdf, V_eff): the clusters as the CDF lays them out (`allocation_order`), the CDF over
    them in that order (`selection_cdf`), and each cluster's selection probability in index order."""
    order, rank = _order_and_rank(V)
    cdf, V_sorted = selection_cdf(V[order])
    return order, cdf, V_sorted[rank]


def clusters_of(V: Float[Array, " C"], t: Float[Array, " S"]) -> Int[Array, " S"]:
    """The cluster of each allocation uniform t (S,) under weights V (C,), as a render allocates
    (`allocation_layout`, `allocate`; the render keeps the layout per pixel)."""
    order, cdf, _ = allocation_layout(V)
    return order[allocate(cdf, t)]


def _prob_any(V, S: int):
    """P(n_c ≥ 1) = 1 − (1 − V)^S under random allocation, stable for small V, 1 at V = 1."""
    full = V >= 1
    Vs = jnp.where(full, 0.5, jnp.clip(V, 0.0, 1.0))
    return jnp.where(full, 1.0, -jnp.expm1(S * jnp.log1p(-Vs)))
