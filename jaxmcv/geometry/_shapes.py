"""Ray–primitive tests for one ray: watertight triangles, spheres and disks.

The triangle test is written once, against a ``load(row)`` accessor, so the BVH leaves, the
brute-force oracle and the barycentric recomputation all run exactly the same arithmetic (the
results agree bitwise, which the tests check).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, Int

# Conservative box tests: a box must never lose a hit that the brute-force oracle finds, ties
# included.
# - pbrt-v4 enlarges a slab's far distance by 1 + 2γ₃, which covers the slab test's own rounding;
#   we use 1 + 2^-18 (~64 ulps) for the far distance and for the culling distance (best t so far,
#   or tmax).
# - The watertight test decides in a translated, sheared frame: it is exact for vertices moved by
#   a few ulps of |p - o|, and its t is off by a few ulps of max |p_i - o| / |d|_inf. Neither is
#   small relative to the box or to t when the triangle is large or the origin far away (both
#   seen in randomised tests). So every box is also enlarged, per ray, by
#   BOX_MARGIN · (|o|_inf + R), R the scene's largest |coordinate|, which bounds |p - o|_inf:
#   2^-19 is 32 ulps, several times the test's error, and it also moves every entry distance
#   down by at least that much over |d|_inf, which covers the t error. It costs nothing per node:
#   the ray's origin is shifted, outward, separately for the near and the far planes.
# - Far from the origin a nearly degenerate triangle can pass the edge tests on rounding noise
#   alone and report a t nowhere near it (seen: a sliver "hit" 2000 units away). `triangles`
#   therefore also requires the hit point to lie in the triangle's box enlarged by half the margin,
#   so every hit it reports lies inside the boxes the traversal tests.
FAR_SCALE = 1.0 + 2.0 ** -18
CULL_SCALE = 1.0 + 2.0 ** -18
BOX_MARGIN = 2.0 ** -19
RAY_ROW = 27  # floats per prepared ray (see `prepare_ray`)


class Ray(NamedTuple):
    """Per-ray constants of the slab and watertight tests.

    o_near, o_far: the origin shifted (by the box margin) for the slab test's near and far planes.
    k: the permutation (kx, ky, kz) that puts the largest |d| component last; S: Woop's shear
    (Sx, Sy, Sz); op, dp: the origin and direction permuted by k; neg: 1 where the direction is
    negative (the slab test's near plane is then the box's hi side); tmax: end of the ray interval;
    one: 1.0, computed from the ray so that the compiler cannot see it (see `triangles`); margin:
    the hit-point tolerance of `triangles` (half the box margin).
    """

    o_near: Float[Array, "3"]
    o_far: Float[Array, "3"]
    inv: Float[Array, "3"]
    k: Int[Array, "3"]
    S: Float[Array, "3"]
    op: Float[Array, "3"]
    neg: Int[Array, "3"]
    tmax: Float[Array, ""]
    one: Float[Array, ""]
    dp: Float[Array, "3"]
    margin: Float[Array, ""]


def prepare_ray(o: Float[Array, "3"], d: Float[Array, "3"], tmax=jnp.inf, scale=0.0) -> Ray:
    """Per-ray constants (pbrt-v4's watertight-test set-up); ``1/0 = inf`` is intended.

    ``scale``: the scene's largest |coordinate| (for the box margin; 0 when there are no boxes).
    """
    ad = jnp.abs(d)
    kz = jnp.where(ad[0] > ad[1], jnp.where(ad[0] > ad[2], 0, 2), jnp.where(ad[1] > ad[2], 1, 2))
    kx = jnp.where(kz == 2, 0, kz + 1)
    ky = jnp.where(kx == 2, 0, kx + 1)
    k = jnp.stack([kx, ky, kz]).astype(jnp.int32)
    dp = d[k]
    inv = 1.0 / d
    S = jnp.stack([-dp[0] / dp[2], -dp[1] / dp[2], 1.0 / dp[2]])
    neg = jnp.signbit(inv).astype(jnp.int32)
    one = 1.0 + 0.0 * jnp.abs(dp[2])  # 0·x is not folded for floats (x may be inf/NaN)
    margin = BOX_MARGIN * (jnp.max(jnp.abs(o)) + scale)
    shift = jnp.where(neg == 1, -margin, margin)  # near plane: lo if d >= 0, so start beyond it
    return Ray(o + shift, o - shift, inv, k, S, o[k], neg, jnp.asarray(tmax, o.dtype), one, dp,
               0.5 * margin)


def pack_ray(ray: Ray) -> Float[Array, "27"]:
    """The Ray as one float32 row (ints bit-cast), for a traversal that reads rays from a table."""
    bits = lambda x: lax.bitcast_convert_type(x, jnp.float32)  # noqa: E731
    return jnp.concatenate([ray.o_near, ray.o_far, ray.inv, bits(ray.k), ray.S, ray.op, bits(ray.neg),
                            ray.tmax[None], ray.one[None], ray.dp, ray.margin[None]])


def unpack_ray(get) -> Ray:
    """Ray from ``get(a, b)`` returning floats a..b of a packed row (only the fields used are read)."""
    ints = lambda x: lax.bitcast_convert_type(x, jnp.int32)  # noqa: E731
    return _LazyRay(get, ints)


class _LazyRay:
    def __init__(self, get, ints):
        self._get, self._ints = get, ints

    o_near = property(lambda s: s._get(0, 3))
    o_far = property(lambda s: s._get(3, 6))
    inv = property(lambda s: s._get(6, 9))
    k = property(lambda s: s._ints(s._get(9, 12)))
    S = property(lambda s: s._get(12, 15))
    op = property(lambda s: s._get(15, 18))
    neg = property(lambda s: s._ints(s._get(18, 21)))
    tmax = property(lambda s: s._get(21, 22)[0])
    one = property(lambda s: s._get(22, 23)[0])
    dp = property(lambda s: s._get(23, 26))
    margin = property(lambda s: s._get(26, 27)[0])


def triangles(ray: Ray, load, valid=None, *, barycentrics: bool = False):
    """Watertight ray–triangle test (Woop, Benthin & Wald 2013, as in pbrt-v4) for L triangles.

    ``load(r)`` returns row r (0..8, a traced index) of the triangles' coordinate-major vertex
    rows (x0, y0, z0, x1, ..., z2), each of shape (L,); the permutation k is applied by loading
    rows 3i + k. Returns t (L,): the hit distance in (0, inf), +inf for a miss (NaN vertices and
    lanes where ``valid`` is False never hit); with ``barycentrics`` also (b1, b2) of
    p = b0 p0 + b1 p1 + b2 p2. The caller compares t with tmax.

    Exactness under FMA contraction. XLA (CPU and GPU) always lets LLVM fuse a multiply into the
    add that consumes it, and whether it does depends on the surrounding code: measured, the same
    expression gave different bits in the brute-force and the BVH programs (and a·b − a·b ≠ 0,
    which turns point triangles into hits). Every product that feeds an addition is therefore
    multiplied by ``ray.one`` (1.0, opaque to the compiler): a fused (x·y)·1 + z rounds exactly like
    the unfused form, so the result no longer depends on contraction. This also makes the edge
    functions exactly antisymmetric, e(a,b) = −e(b,a), which is what makes the test watertight.
    """
    k, S, op, one = ray.k, ray.S, ray.op, ray.one
    m = lambda a, b: (a * b) * one  # noqa: E731
    pts, rel = [], []
    for i in range(3):
        X = load(3 * i + k[0]) - op[0]
        Y = load(3 * i + k[1]) - op[1]
        Z = load(3 * i + k[2]) - op[2]
        rel.append((X, Y, Z))
        pts.append((X + m(S[0], Z), Y + m(S[1], Z), Z))
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = pts
    e0 = m(x1, y2) - m(y1, x2)
    e1 = m(x2, y0) - m(y2, x0)
    e2 = m(x0, y1) - m(y0, x1)
    inside = ~(((e0 < 0) | (e1 < 0) | (e2 < 0)) & ((e0 > 0) | (e1 > 0) | (e2 > 0)))
    det = e0 + e1 + e2
    t_scaled = (m(e0, S[2] * z0) + m(e1, S[2] * z1)) + m(e2, S[2] * z2)
    ok = inside & (det != 0)
    if valid is not None:
        ok = ok & valid
    # The hit point t·d (relative to the origin) must lie in the triangle's box + margin. Tested
    # as t_scaled·d vs (box ± margin)·det, on either side by the sign of det, so that the division
    # stays last: XLA then keeps the whole test in one fused loop instead of re-reading the
    # vertices in a second one (bytes, see _traverse.py).
    for a in range(3):
        c = [r[a] for r in rel]
        q = t_scaled * ray.dp[a]
        b0 = (jnp.minimum(jnp.minimum(c[0], c[1]), c[2]) - ray.margin) * det
        b1 = (jnp.maximum(jnp.maximum(c[0], c[1]), c[2]) + ray.margin) * det
        ok &= (q >= jnp.minimum(b0, b1)) & (q <= jnp.maximum(b0, b1))
    t = jnp.where(ok, t_scaled, jnp.inf) / jnp.where(ok, det, 1.0)
    t = jnp.where(t > 0, t, jnp.inf)
    if barycentrics:
        return t, e1 / det, e2 / det
    return t


def spheres(o, d, center: Float[Array, "A 3"], radius: Float[Array, " A"]):
    """Nearest t in (0, inf) of each sphere (+inf for none); pbrt-v4's accurate discriminant."""
    oc = o - center
    a = jnp.sum(d * d)
    b_half = oc @ d
    c = jnp.sum(oc * oc, -1) - radius * radius
    v = oc - (b_half / a)[:, None] * d
    disc = a * (radius * radius - jnp.sum(v * v, -1))
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -(b_half + jnp.where(b_half < 0, -root, root))
    t0, t1 = q / a, c / q
    t0, t1 = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
    t = jnp.where(t0 > 0, t0, jnp.where(t1 > 0, t1, jnp.inf))
    return jnp.where((disc >= 0) & (q != 0), t, jnp.inf)


def disks(o, d, center: Float[Array, "A 3"], normal: Float[Array, "A 3"], radius: Float[Array, " A"]):
    """t in (0, inf) of each (two-sided) disk, +inf for a miss."""
    denom = normal @ d
    t = jnp.sum(normal * (center - o), -1) / denom
    p = o + t[:, None] * d
    inside = jnp.sum((p - center) ** 2, -1) <= radius * radius
    return jnp.where((denom != 0) & (t > 0) & inside, t, jnp.inf)
