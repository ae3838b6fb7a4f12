"""Brute-force ray casting: the oracle the BVH traversal must match exactly.

Same watertight test as the BVH leaves (`_shapes.triangles`), over all T triangles at once, the
lowest triangle id winning ties in t. Compare with traced inputs (jit arguments, as the tests do):
when the vertices AND the rays are compile-time constants, XLA constant-folds this whole
computation in its interpreter, whose t can differ by 1-2 ulps (the traversal, a while loop, is
not folded).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from ._bvh import NO_PRIM
from ._shapes import prepare_ray, triangles
from ._traverse import hit_barycentrics, scene_scale


def _all_t(vertices, o, d):
    T = vertices.shape[0]
    rows = jnp.asarray(vertices, jnp.float32).reshape(T, 9).T  # (9, T)
    load = lambda r: lax.dynamic_slice(rows, (r, 0), (1, T), allow_negative_indices=False)[0]  # noqa: E731
    R = scene_scale(vertices)  # the same margins as the BVH's (see _shapes.BOX_MARGIN)
    return jax.vmap(lambda o, d: triangles(prepare_ray(o, d, scale=R), load))(o, d)  # (N, T)


def brute_trace(vertices: Float[Array, "T 3 3"], origins: Float[Array, "N 3"],
                directions: Float[Array, "N 3"]):
    """Closest hit in (0, inf) of every ray: (t (N,), prim (N,), b1 (N,), b2 (N,)).

    A miss gives t = inf, prim = 2**31 - 1 and zero barycentrics.
    """
    N, T = origins.shape[0], vertices.shape[0]
    if T == 0:
        z = jnp.zeros((N,), jnp.float32)
        return jnp.full((N,), jnp.inf, jnp.float32), jnp.full((N,), NO_PRIM, jnp.int32), z, z
    t = _all_t(vertices, origins, directions)
    i = jnp.argmin(t, axis=1).astype(jnp.int32)  # first minimum: the lowest id wins ties
    tmin = jnp.take_along_axis(t, i[:, None], 1)[:, 0]
    prim = jnp.where(tmin < jnp.inf, i, NO_PRIM)
    b1, b2 = hit_barycentrics(vertices, origins, directions, prim)
    return tmin, prim, b1, b2


def brute_occluded(vertices: Float[Array, "T 3 3"], origins: Float[Array, "N 3"],
                   directions: Float[Array, "N 3"], tmax: Float[Array, " N"]) -> Bool[Array, " N"]:
    """Whether any triangle is hit at t in (0, tmax)."""
    if vertices.shape[0] == 0:
        return jnp.zeros(origins.shape[:1], bool)
    t = _all_t(vertices, origins, directions)
    return jnp.any(t < jnp.asarray(tmax, jnp.float32)[:, None], axis=1)


__all__ = ["brute_trace", "brute_occluded"]
