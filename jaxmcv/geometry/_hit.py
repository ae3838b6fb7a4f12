"""The result of a closest-hit query."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


class Hit(eqx.Module):
    """Closest hit of a batch of rays; every field has the rays' batch shape ``(...)`` in front.

    t: ray parameter of the hit (world units when the direction is unit length); +inf on a miss.
    primitive: primitive id (triangles 0..T-1, then analytic shapes T..T+A-1); -1 on a miss.
    barycentrics (..., 2): (b1, b2) with p = (1 - b1 - b2) p0 + b1 p1 + b2 p2 for triangles;
        zeros for analytic shapes and misses.
    normal (..., 3): unit geometric normal of the primitive (the winding's / shape's orientation,
        not flipped towards the ray); zeros on a miss.
    material: material id; -1 on a miss.
    """

    t: Float[Array, "..."]
    primitive: Int[Array, "..."]
    barycentrics: Float[Array, "... 2"]
    normal: Float[Array, "... 3"]
    material: Int[Array, "..."]

    @property
    def valid(self):
        return self.primitive >= 0


def choose(mask, if_true, if_false):
    """Per ray, `if_true`'s values where `mask` (N,) holds and `if_false`'s elsewhere: two pytrees
    (hits, shadow rays, ...) of the same structure whose leaves have the rays' axis first; the
    result has `if_true`'s dtypes."""
    def one(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b.astype(a.dtype))

    return jax.tree.map(one, if_true, if_false)


def miss(shape=(), dtype=None) -> Hit:
    """All misses, in ``dtype`` (default: the enabled default float)."""
    dtype = dtype or jnp.result_type(float)
    return Hit(
        t=jnp.full(shape, jnp.inf, dtype),
        primitive=jnp.full(shape, -1, jnp.int32),
        barycentrics=jnp.zeros(shape + (2,), dtype),
        normal=jnp.zeros(shape + (3,), dtype),
        material=jnp.full(shape, -1, jnp.int32),
    )
