"""Public ray casting: `trace` (closest hit) and `occluded` (any hit) over a `Scene`.

Triangles go through the BVH (``scene.tracer == "jax"``, `_traverse`) or Embree
(``"embree"``, `_embree`, imported lazily); the few analytic shapes (spheres, disks) are tested
by brute force and merged: the nearer hit wins, a triangle on a tie (lower primitive id).

Precision. The BVH and Embree are float32 structures (their conservative margins are float32's,
see `_shapes`), so triangle hits are FOUND in float32: rays are rounded to float32 for the search.
Everything else follows the rays' dtype (under ``jax_enable_x64`` the scene is float64, docs/design.md §4):
the analytic shapes are tested in it, and for a ray wider than float32 the found triangle's t and
barycentrics are recomputed in that dtype by the same watertight test (`_refine`), from the scene's
own (float64) vertices. Only which primitive is hit is a float32 decision; a float32 render is
unchanged.

Alpha cut-outs. In a scene with ``scene.alpha`` (some primitive has alpha < 1), both queries keep
or ignore each hit by pbrt-v4's stochastic alpha test and cast past the ignored ones (`_alpha`),
with either backend; a scene without alpha runs exactly the program it ran before alpha existed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..model import SPHERE
from . import _alpha
from ._bvh import NO_PRIM
from ._hit import Hit
from ._shapes import disks, spheres
from ._traverse import hit_barycentrics, traverse


def _float(x):
    """x as an array of its own float dtype (float32 for ints: the BVH's dtype)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _broadcasts_to(a: tuple, shape: tuple) -> bool:
    try:
        return tuple(jnp.broadcast_shapes(a, shape)) == shape
    except ValueError:
        return False


def _flat(origins, directions, fn="trace"):
    """(batch shape, origins (N, 3), directions (N, 3)); a ValueError unless both have the same
    shape (..., 3). Shapes are static, so under jit this fails at trace time."""
    o, d = _float(origins), _float(directions)
    if o.ndim == 0 or o.shape[-1] != 3:
        raise ValueError(f"{fn}: origins has shape {o.shape}; expected (..., 3)")
    if d.shape != o.shape:
        raise ValueError(f"{fn}: directions has shape {d.shape}; expected {o.shape}, the shape of origins")
    o, d = (x.astype(jnp.result_type(o, d)) for x in (o, d))
    return o.shape[:-1], o.reshape(-1, 3), d.reshape(-1, 3)


def _shape_t(scene, o, d) -> Float[Array, "N A"]:
    s = scene.shapes

    def one(o, d):
        return jnp.where(s.kind == SPHERE, spheres(o, d, s.center, s.radius),
                         disks(o, d, s.center, s.normal, s.radius))

    return jax.vmap(one)(o, d)


def trace(scene, origins: Float[Array, "... 3"], directions: Float[Array, "... 3"], *,
          batching: str | None = None) -> Hit:
    """Closest hit with t in (0, inf) of each ray (directions need not be unit length).

    Jittable and vmappable; any batch shape ``(...)``, the same for origins and directions (else a
    ValueError naming the argument and its shape). Vmapped, the CPU traversal folds the vmapped
    axis into its one ray loop (`_traverse` module doc), so vmap costs about one call on the whole
    batch.
    ``batching`` ("loop" | "vmap", default by backend) picks the JAX traversal driver; both give
    the same hits. See `Hit` for the fields; ties in t go to the lower primitive id.
    """
    shape, o, d = _flat(origins, directions)
    if scene.alpha is None:
        hit = _trace_flat(scene, o, d, batching)
    else:  # pbrt-v4's alpha test, around the same query (_alpha)
        hit = _alpha.trace(scene, o, d, lambda o, d: _trace_flat(scene, o, d, batching))
    return jax.tree.map(lambda x: x.reshape(shape + x.shape[1:]), hit)


def _trace_flat(scene, o, d, batching) -> Hit:
    """`trace` of flat rays (N, 3), every primitive opaque."""
    N, T, A = o.shape[0], scene.num_triangles, scene.num_shapes
    dt = o.dtype
    t = jnp.full((N,), jnp.inf, dt)
    prim = jnp.full((N,), -1, jnp.int32)
    b1 = b2 = jnp.zeros((N,), dt)
    if T > 0 and N > 0:
        if scene.tracer == "embree":
            from . import _embree

            t, prim, b1, b2 = _embree.closest(scene, o, d)
            prim = jnp.where(prim >= 0, prim, -1).astype(jnp.int32)
        else:
            t, p = traverse(scene.bvh, o, d, batching=batching)
            prim = jnp.where(p != NO_PRIM, p, -1)
            if dt == jnp.float32:
                b1, b2 = hit_barycentrics(scene.vertices, o, d, p)
        if dt != jnp.float32:
            t, b1, b2 = _refine(scene.vertices, o, d, prim, t.astype(dt))
    tri = prim >= 0
    v = scene.vertices[jnp.maximum(prim, 0)] if T > 0 else jnp.zeros((N, 3, 3), dt)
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
    return Hit(t=t, primitive=prim, barycentrics=jnp.stack([b1, b2], -1), normal=normal,
               material=material.astype(jnp.int32))


def _refine(vertices, o, d, prim, t):
    """(t, b1, b2) of each ray's found triangle ``prim`` (-1: a miss) recomputed in the rays' dtype
    by the watertight test; where that test rejects the float32 hit (rounding at an edge), the
    float32 t is kept (the barycentrics are still the edge functions' ratios, on the edge)."""
    p = jnp.where(prim >= 0, prim, NO_PRIM)
    tw, b1, b2 = hit_barycentrics(vertices.astype(o.dtype), o, d, p, with_t=True)
    return jnp.where((prim >= 0) & (tw < jnp.inf), tw, t), b1, b2


def occluded(scene, origins: Float[Array, "... 3"], directions: Float[Array, "... 3"],
             tmax: Float[Array, "..."], *, batching: str | None = None) -> Bool[Array, "..."]:
    """Whether anything (triangle or shape) is hit at t in (0, tmax), for each ray.

    origins and directions as in `trace`; tmax of their batch shape, or broadcastable to it."""
    shape, o, d = _flat(origins, directions, "occluded")
    tm = jnp.asarray(tmax, o.dtype)
    if not _broadcasts_to(tm.shape, shape):
        raise ValueError(f"occluded: tmax has shape {tm.shape}; expected {shape} (the batch shape of "
                         "origins) or one that broadcasts to it")
    tm = jnp.broadcast_to(tm, shape).reshape(-1)
    if scene.alpha is None:
        occ = _occluded_flat(scene, o, d, tm, batching)
    else:  # pbrt-v4's alpha test: closest hits until one is kept (_alpha)
        occ = _alpha.occluded(scene, o, d, tm, lambda o, d: _trace_flat(scene, o, d, batching))
    return occ.reshape(shape)


def _occluded_flat(scene, o, d, tm, batching):
    """`occluded` of flat rays (N, 3), every primitive opaque."""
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
    return occ
