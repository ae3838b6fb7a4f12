"""Orderings of short per-pixel arrays without XLA's multi-operand sort.

On the CPU, XLA sorts a tuple of operands (``jnp.argsort``: the keys and an iota) by calling the
comparator for every comparison, several times slower than its sort of one integer array
(benchmarks/RESULTS.md, "The cost of an MCV sample"). The two orderings MCV needs per pixel are
therefore computed as a sort of one packed integer array, or, for a few dozen entries, by counting.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

INT32_MAX = 2**31 - 1
PAIRWISE_MAX = 64  # entries up to which `rank_descending` counts pairs instead of sorting


def stable_argsort_keys(keys: Int[Array, " n"], num_keys: int) -> Int[Array, " n"]:
    """``jnp.argsort(keys, stable=True)`` for keys in [0, num_keys) (static): one sort of the packed
    keys ``key · n + position`` (distinct, so their order is the stable one), when those fit in
    int32; else the argsort itself."""
    n = keys.shape[-1]
    if num_keys * n > INT32_MAX:
        return jnp.argsort(keys, stable=True).astype(jnp.int32)
    pos = jnp.arange(n, dtype=jnp.int32)
    packed = jax.lax.sort(keys.astype(jnp.int32) * n + pos, is_stable=False)
    return packed % n


def rank_descending(v: Float[Array, " n"]) -> Int[Array, " n"]:
    """Each entry's position when v is ordered by decreasing value, ties in index order (a
    permutation of 0..n−1): #{j: v_j > v_i} + #{j < i: v_j = v_i}, by comparing all pairs for
    n ≤ `PAIRWISE_MAX`, else from a stable argsort. v must hold no NaN."""
    n = v.shape[-1]
    if n > PAIRWISE_MAX:
        order = jnp.argsort(-v, stable=True)
        return jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    i = jnp.arange(n)
    before = (v[None, :] > v[:, None]) | ((v[None, :] == v[:, None]) & (i[None, :] < i[:, None]))
    return jnp.sum(before, axis=1, dtype=jnp.int32)
