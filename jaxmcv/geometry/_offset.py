"""Self-intersection control: offset ray origins off the surface they leave (pbrt-v4 style).

A hit point computed in float32 lies off its surface by a few ulps of its coordinates (of the
triangle's vertices for an interpolated point). A ray leaving it must start on the side it goes
to, farther away than that error, or it may re-hit its own surface at a tiny t.

- ``OFFSET_REL = 2^-18``: the offset along the geometric normal, relative to the magnitude
  ``max(|p|_inf, scale)``. One ulp of that magnitude is at most 2^-23 of it, and pbrt's bound on
  the error of a barycentric point is γ₇ ≈ 2^-21.2 of it per coordinate, so 2^-18 is 32 ulps and
  ~5x the error bound even summed over three coordinates. It is still tiny in scene terms
  (4 mm at 1 km from the origin).
- ``OFFSET_ABS = 2^-32``: a floor for points at the world origin, where the relative offset
  vanishes; about the float32 resolution of coordinates of magnitude 2^-9.
- ``SHADOW_EPS = 1e-4`` (pbrt-v4's ShadowEpsilon): shadow rays to a point stop at
  tmax = 1 - SHADOW_EPS of the (offset) segment, so the surface at the far end does not block them.

``scale`` lets the caller pass a larger magnitude than |p|: for a point on a huge triangle near
the origin (a ground plane), the error follows the vertices, not p; `surface_point` returns it.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model import SPHERE

OFFSET_REL = 2.0 ** -18
OFFSET_ABS = 2.0 ** -32
SHADOW_EPS = 1e-4


def offset_origin(p: Float[Array, "... 3"], ng: Float[Array, "... 3"], w: Float[Array, "... 3"],
                  scale=None) -> Float[Array, "... 3"]:
    """p moved along the (not necessarily unit) normal ng, to the side w points to, by
    OFFSET_REL · max(|p|_inf, scale) + OFFSET_ABS."""
    mag = jnp.max(jnp.abs(p), axis=-1, keepdims=True)
    if scale is not None:
        mag = jnp.maximum(mag, jnp.asarray(scale)[..., None])
    n = ng / jnp.maximum(jnp.linalg.norm(ng, axis=-1, keepdims=True), 1e-30)
    side = jnp.where(jnp.sum(n * w, -1, keepdims=True) < 0, -1.0, 1.0)
    return p + side * (OFFSET_REL * mag + OFFSET_ABS) * n


def spawn_ray(p, ng, w, scale=None):
    """(origin, direction) of a ray leaving surface point p (geometric normal ng) along w."""
    return offset_origin(p, ng, w, scale), w


def spawn_ray_to(p, ng, q, nq=None, scale=None, scale_q=None):
    """Shadow ray from surface point p (normal ng) to point q (on a surface of normal nq, if given).

    Both ends are offset towards each other; returns (origin, direction = q' - origin,
    tmax = 1 - SHADOW_EPS), so `occluded(scene, origin, direction, tmax)` ignores both surfaces.
    """
    o = offset_origin(p, ng, q - p, scale)
    if nq is not None:
        q = offset_origin(q, nq, p - q, scale_q)
    d = q - o
    return o, d, jnp.full(d.shape[:-1], 1.0 - SHADOW_EPS, d.dtype)


def surface_point(scene, hit, origins, directions):
    """(p (..., 3), scale (...)) of each hit: the point and the magnitude its error follows.

    Triangles: p interpolated from the barycentrics (more accurate than o + t d far from the
    origin), scale = the largest |vertex coordinate|. Shapes: o + t d moved onto the sphere (pbrt
    reprojects the same way) or the disk's plane, scale = |centre|_inf + radius. Misses: p = o + t d
    (inf), scale = 0.
    """
    T = scene.num_triangles
    prim = hit.primitive
    o = jnp.broadcast_to(origins, prim.shape + (3,))
    d = jnp.broadcast_to(directions, prim.shape + (3,))
    p = o + hit.t[..., None] * d
    scale = jnp.zeros(prim.shape, p.dtype)
    if T > 0:
        v = scene.vertices[jnp.clip(prim, 0, T - 1)]
        b1, b2 = hit.barycentrics[..., 0:1], hit.barycentrics[..., 1:2]
        pt = (1 - b1 - b2) * v[..., 0, :] + b1 * v[..., 1, :] + b2 * v[..., 2, :]
        tri = (prim >= 0) & (prim < T)
        p = jnp.where(tri[..., None], pt, p)
        scale = jnp.where(tri, jnp.max(jnp.abs(v), axis=(-1, -2)), scale)
    if scene.num_shapes > 0:
        s = scene.shapes
        j = jnp.clip(prim - T, 0, scene.num_shapes - 1)
        c, r, n = s.center[j], s.radius[j][..., None], s.normal[j]
        sph = p - c
        on_sphere = c + sph * (r / jnp.maximum(jnp.linalg.norm(sph, axis=-1, keepdims=True), 1e-30))
        on_disk = p - jnp.sum((p - c) * n, -1, keepdims=True) * n
        ps = jnp.where((s.kind[j] == SPHERE)[..., None], on_sphere, on_disk)
        shp = prim >= T
        p = jnp.where(shp[..., None], ps, p)
        scale = jnp.where(shp, jnp.max(jnp.abs(c), -1) + r[..., 0], scale)
    return p, scale
