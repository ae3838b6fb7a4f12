"""The orderings MCV computes without XLA's multi-operand sort (jaxmcv.estimators._order), against
NumPy's stable argsort, ties included, on both paths of each (packed / fallback, pairs / sort)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmcv.estimators import _order


@pytest.mark.parametrize("n, num_keys", [(64, 33), (7, 1), (1, 5), (200, 2**24)])   # the last: packed keys overflow int32
def test_stable_argsort_keys_is_numpys_stable_argsort(n, num_keys):
    rng = np.random.default_rng(n)
    for high in (num_keys, min(num_keys, 3)):   # few distinct keys: many ties
        keys = rng.integers(0, high, size=(5, n)).astype(np.int32)
        got = jax.jit(jax.vmap(lambda k: _order.stable_argsort_keys(k, num_keys)))(keys)
        np.testing.assert_array_equal(np.asarray(got), np.argsort(keys, axis=1, kind="stable"))


@pytest.mark.parametrize("n", [1, 5, 33, _order.PAIRWISE_MAX, _order.PAIRWISE_MAX + 1, 150])
def test_rank_descending_is_the_position_in_a_stable_descending_sort(n):
    rng = np.random.default_rng(n)
    for v in (rng.random((4, n)), rng.integers(0, 3, size=(4, n)) / 4.0, np.zeros((1, n))):   # distinct, ties, all equal
        v = v.astype(np.float32)
        rank = np.asarray(jax.jit(jax.vmap(_order.rank_descending))(jnp.asarray(v)))
        want = np.empty_like(rank)
        for r, row in zip(want, v):
            r[np.argsort(-row, kind="stable")] = np.arange(n)
        np.testing.assert_array_equal(rank, want)
