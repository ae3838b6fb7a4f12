"""Error metrics on linear HDR images (docs/design.md §2).

relMSE is the paper's metric (from its supplemental tools): the mean over pixels and channels of
(test − ref)² / (ref² + ε) with ε = 1e-2.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

EPSILON = 1e-2


def _check(test, ref):
    test, ref = jnp.asarray(test), jnp.asarray(ref)
    if test.shape != ref.shape:
        raise ValueError(f"test image has shape {test.shape} but the reference has {ref.shape}")
    return test, ref


def relmse(test: Float[Array, "H W 3"], ref: Float[Array, "H W 3"], epsilon: float = EPSILON) -> Float[Array, ""]:
    """Mean over pixels and channels of (test − ref)² / (ref² + epsilon)."""
    test, ref = _check(test, ref)
    return jnp.mean((test - ref) ** 2 / (ref**2 + epsilon))


def mse(test: Float[Array, "H W 3"], ref: Float[Array, "H W 3"]) -> Float[Array, ""]:
    """Mean over pixels and channels of (test − ref)²."""
    test, ref = _check(test, ref)
    return jnp.mean((test - ref) ** 2)


def efficiency(relmse_value, seconds) -> Float[Array, ""]:
    """Monte Carlo efficiency 1 / (relMSE · seconds); higher is better."""
    return 1.0 / (jnp.asarray(relmse_value) * jnp.asarray(seconds))
