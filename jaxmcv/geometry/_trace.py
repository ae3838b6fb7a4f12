"""Public ray casting: `trace` (closest hit) and `occluded` (any hit) over a `Scene`.

Triangles go through the BVH (``scene.tracer == "jax"``, `_traverse`) or Embree
(``"embree"``, `_embree`, imported lazily); the few analytic shapes (spheres, disks) are tested
by brute force and merged: the nearer hit wins, a triangle on a tie (lower primitive id).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..scene._model import SPHERE
from ._bvh import NO_PRIM
from ._hit import Hit
from ._shapes import disks, spheres
from ._traverse import hit_barycentrics, traverse


def _flat(origins, directions):
    o = jnp.asarray(origins, jnp.float32)
    d = jnp.asarray(directions, jnp.float32)
    shape = jnp.broadcast_shapes(o.shape, d.shape)[:-1]
    return shape, jnp.broadcast_to(o, shape + (3,)).reshape(-1, 3), jnp.broadcast_to(d, shape + (3,)).reshape(-1, 3)


def _shape_t(scene, o, d) -> Float[Array, "N A"]:
    s = scene.shapes

    def one(o, d):
        return jnp.where(s.kind == SPHERE, spheres(o, d, s.center, s.radius),
                         disks(o, d, s.center, s.normal, s.radius))

    return jax.vmap(one)(o, d)


def trace(scene, origins: Float[Array, "... 3"], directions: Float[Array, "... 3"], *,
          batching: str | None = None) -> Hit:
    """Closest hit with t in (0, inf) of each ray (directions need not be unit length).

    Jittable and vmappable; any batch shape ``(...)``: prefer one call on the whole batch to
    vmapping, which on CPU turns the traversal loop into a masked one (same hits, much slower).
    ``batching`` ("loop" | "vmap", default by backend) picks the JAX traversal driver; both give
    the same hits. See `Hit` for the fields; ties in t go to the lower primitive id.
    """
    shape, o, d = _flat(origins, directions)
    N, T, A = o.shape[0], scene.num_triangles, scene.num_shapes
    t = jnp.full((N,), jnp.inf, jnp.float32)
    prim = jnp.full((N,), -1, jnp.int32)
    b1 = b2 = jnp.zeros((N,), jnp.float32)
    if T > 0 and N > 0:
        if scene.tracer == "embree":
            from . import _embree

            t, prim, b1, b2 = _embree.closest(scene, o, d)
            prim = jnp.where(prim >= 0, prim, -1).astype(jnp.int32)
        else:
            t, p = traverse(scene.bvh, o, d, batching=batching)
            b1, b2 = hit_barycentrics(scene.vertices, o, d, p)
            prim = jnp.where(p != NO_PRIM, p, -1)
    tri = prim >= 0
    v = scene.vertices[jnp.maximum(prim, 0)] if T > 0 else jnp.zeros((N, 3, 3), jnp.float32)
    n = jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    ln = jnp.linalg.norm(n, axis=-1, keepdims=True)
    normal = jnp.where(tri[:, None] & (ln > 0), n / jnp.where(ln > 0, ln, 1.0), 0.0)
    material = jnp.where(tri, scene.material[jnp.maximum(prim, 0)] if T > 0 else -1, -1)
    if A > 0 and N > 0:
        s = scene.shapes
        ts = _shape_t(scene, o, d)
        j = jnp.argmin(ts, axis=1)
        tj = jnp.take_along_axis(ts, j[:, None], 1)[:, 0]
        take = tj < t  # a tie keeps the triangle (the lower primitive id)
        p = o + tj[:, None] * d
        ns = jnp.where((s.kind[j] == SPHERE)[:, None],
                       (p - s.center[j]) / s.radius[j][:, None] * s.normal[j, 0][:, None], s.normal[j])
        t = jnp.where(take, tj, t)
        prim = jnp.where(take, T + j, prim).astype(jnp.int32)
        b1, b2 = jnp.where(take, 0.0, b1), jnp.where(take, 0.0, b2)
        normal = jnp.where(take[:, None], ns / jnp.linalg.norm(ns, axis=-1, keepdims=True), normal)
        material = jnp.where(take, s.material[j], material)
    hit = Hit(t=t, primitive=prim, barycentrics=jnp.stack([b1, b2], -1), normal=normal,
              material=material.astype(jnp.int32))
    return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), hit)


def occluded(scene, origins: Float[Array, "... 3"], directions: Float[Array, "... 3"],
             tmax: Float[Array, "..."], *, batching: str | None = None) -> Bool[Array, "..."]:
    """Whether anything (triangle or shape) is hit at t in (0, tmax), for each ray."""
    shape, o, d = _flat(origins, directions)
    tm = jnp.broadcast_to(jnp.asarray(tmax, jnp.float32), shape).reshape(-1)
    N, T, A = o.shape[0], scene.num_triangles, scene.num_shapes
    occ = jnp.zeros((N,), bool)
    if T > 0 and N > 0:
        if scene.tracer == "embree":
            from . import _embree

            occ = _embree.any_hit(scene, o, d, tm)
        else:
            occ = traverse(scene.bvh, o, d, tm, any_hit=True, batching=batching)
    if A > 0 and N > 0:
        occ = occ | jnp.any(_shape_t(scene, o, d) < tm[:, None], axis=1)
    return occ.reshape(shape)
