"""Solid-angle sampling kernels (one shading point; vmap outside): spherical triangles after Arvo
(1995) with pbrt-v4's bilinear warp for the receiver's cosine, and the linear / bilinear warps.

Semantics follow pbrt-v4 (`SampleSphericalTriangle`, `SampleBilinear`, `BilinearPDF`,
`SampleLinear`); the code is ours. Everything is branch-free and float32-safe: each division is
guarded, the solid angle comes from the Van Oosterom–Strackee atan2 formula, angles between unit
vectors from the half-chord formula (2 asin(|a − b| / 2)), and 1 − cos of small arcs from chords
(1 − a·b = |a − b|² / 2), so no input gives NaN or Inf; degenerate input gives ``ok = False``.

The spherical triangle (a, b, c) (unit vectors from the shading point to the vertices p0, p1, p2)
is mapped from u ∈ [0, 1)² so that u0 is the share of its area in the sub-triangle (a, b, c′),
c′ on the arc a–c, and u1 the share of 1 − cos θ along the arc from b to c′: u = (·, 0) is b (p1),
(0, 1) is a (p0), (1, 1) is c (p2). The map preserves area (its density is 1 / Ω), so the bilinear
warp's density on the unit square, with the corner weights of the cosine at p1, p1, p0, p2
(pbrt-v4's order), is the warp's whole contribution.
"""

from __future__ import annotations

import jax.numpy as jnp

# pbrt-v4's thresholds on a triangle's solid angle (sr) for spherical sampling; outside, by area.
MIN_SPHERICAL_AREA = 3e-4
MAX_SPHERICAL_AREA = 6.22
# pbrt-v4's floor on the bilinear warp's corner weights (|cos| at the vertices).
MIN_WARP_WEIGHT = 0.01


def _safe_div(a, b):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def _norm(v):
    return jnp.sqrt(jnp.sum(v * v, axis=-1))


def _unit(v):
    """(v / |v|, |v| > 0); the zero vector where v has no length (or overflowed)."""
    n = _norm(v)
    ok = (n > 0) & jnp.isfinite(n)
    return jnp.where(ok, v / jnp.where(ok, n, 1.0), 0.0), ok


def angle_between(a, b):
    """The angle between unit vectors a and b, accurate near 0 and π."""
    d = jnp.dot(a, b)
    near = 2.0 * jnp.arcsin(jnp.clip(_norm(a - b) / 2, 0.0, 1.0))
    far = jnp.pi - 2.0 * jnp.arcsin(jnp.clip(_norm(a + b) / 2, 0.0, 1.0))
    return jnp.where(d < 0, far, near)


def spherical_triangle_area(a, b, c):
    """Solid angle (sr) of the spherical triangle of unit vectors a, b, c (Van Oosterom & Strackee)."""
    num = jnp.abs(jnp.dot(a, jnp.cross(b, c)))
    den = 1.0 + jnp.dot(a, b) + jnp.dot(a, c) + jnp.dot(b, c)
    return jnp.clip(2.0 * jnp.arctan2(num, den), 0.0, 2.0 * jnp.pi)


def sample_linear(u, a, b):
    """x ∈ [0, 1) with density ∝ lerp(x, a, b) (a, b ≥ 0), from u ∈ [0, 1)."""
    den = a + jnp.sqrt(jnp.maximum((1 - u) * a * a + u * b * b, 0.0))
    x = _safe_div(u * (a + b), den)
    return jnp.clip(x, 0.0, 1.0 - jnp.finfo(jnp.result_type(x)).epsneg)


def bilerp(u, w):
    return ((1 - u[0]) * (1 - u[1]) * w[0] + u[0] * (1 - u[1]) * w[1]
            + (1 - u[0]) * u[1] * w[2] + u[0] * u[1] * w[3])


def sample_bilinear(u, w):
    """A point of [0, 1)² with density `bilinear_pdf` (corner weights w: (0,0), (1,0), (0,1), (1,1))."""
    y = sample_linear(u[1], w[0] + w[1], w[2] + w[3])
    x = sample_linear(u[0], (1 - y) * w[0] + y * w[2], (1 - y) * w[1] + y * w[3])
    return jnp.stack([x, y])


def bilinear_pdf(u, w):
    """Density of `sample_bilinear` at u: 4 bilerp(u, w) / Σw (1 where Σw = 0, 0 outside [0, 1]²)."""
    inside = jnp.all((u >= 0) & (u <= 1))
    s = jnp.sum(w)
    return jnp.where(inside, jnp.where(s > 0, _safe_div(4.0 * bilerp(u, w), s), 1.0), 0.0)


def warp_weights(n, a, b, c):
    """The bilinear warp's corner weights for receiver normal n and unit directions a, b, c to p0,
    p1, p2: max(0.01, |n·ω|) at p1, p1, p0, p2; all ones where n is zero (no warp)."""
    cb, ca, cc = (jnp.maximum(MIN_WARP_WEIGHT, jnp.abs(jnp.dot(n, v))) for v in (b, a, c))
    w = jnp.stack([cb, cb, ca, cc])
    return jnp.where(jnp.any(n != 0), w, jnp.ones_like(w))


def _frame_dirs(a, b, c):
    """Unit directions and the triangle's angles (α at a, β at b) and ok, from unit a, b, c."""
    n_ab, ok1 = _unit(jnp.cross(a, b))
    n_bc, ok2 = _unit(jnp.cross(b, c))
    n_ca, ok3 = _unit(jnp.cross(c, a))
    alpha = angle_between(n_ab, -n_ca)
    return alpha, ok1 & ok2 & ok3


def sample_spherical_triangle(a, b, c, area, u):
    """Unit direction inside the spherical triangle (a, b, c) of solid angle ``area``, uniform
    (density 1 / area), from u ∈ [0, 1)² (Arvo 1995; module doc for the map). Returns (w, ok)."""
    alpha, ok = _frame_dirs(a, b, c)
    ok = ok & (area > 0)
    sin_a, cos_a = jnp.sin(alpha), jnp.cos(alpha)
    phi = u[0] * area - alpha                    # Â − α, Â the sub-triangle's area
    s, t = jnp.sin(phi), jnp.cos(phi)
    k1 = t - cos_a
    k2 = s + sin_a * jnp.dot(a, b)               # cos c, c the side a–b
    q = _safe_div((k2 * t - k1 * s) * cos_a - k2, (k2 * s + k1 * t) * sin_a)
    q = jnp.clip(q, -1.0, 1.0)                   # cos of the arc a–c′
    e, ok_e = _unit(c - jnp.dot(c, a) * a)
    cp, _ = _unit(q * a + jnp.sqrt(jnp.maximum(0.0, 1.0 - q * q)) * e)
    h = 0.5 * jnp.sum((cp - b) ** 2)             # 1 − c′·b, from the chord
    one_minus_z = u[1] * h
    z = 1.0 - one_minus_z
    sin_z = jnp.sqrt(jnp.maximum(0.0, one_minus_z * (2.0 - one_minus_z)))
    f, ok_f = _unit(cp - jnp.dot(cp, b) * b)
    w, ok_w = _unit(z * b + sin_z * f)
    # ok_f fails only when c′ = b (a degenerate triangle), where u1 can still be 0
    return w, ok & ok_e & ok_w & (ok_f | (u[1] == 0))


def invert_spherical_triangle(a, b, c, area, w):
    """The u ∈ [0, 1]² that `sample_spherical_triangle` maps to unit direction w (inside the
    triangle): c′ where the great circle through b and w meets the arc a–c, u0 = area(a, b, c′) /
    area, u1 = (1 − w·b) / (1 − c′·b)."""
    cp, ok = _unit(jnp.cross(jnp.cross(b, w), jnp.cross(c, a)))
    cp = jnp.where(jnp.dot(cp, a + c) < 0, -cp, cp)
    u0 = jnp.where(ok, _safe_div(spherical_triangle_area(a, b, cp), area), 0.0)
    u1 = _safe_div(jnp.sum((w - b) ** 2), jnp.sum((cp - b) ** 2))
    return jnp.clip(jnp.stack([u0, jnp.where(ok, u1, 0.0)]), 0.0, 1.0)


def triangle_hit(x, w, p0, p1, p2):
    """Barycentrics (b0, b1, b2) of where the ray x + t w meets the triangle's plane (Möller–
    Trumbore), clamped onto the triangle; (1/3, 1/3, 1/3) where the ray is parallel to it."""
    e1, e2 = p1 - p0, p2 - p0
    s1 = jnp.cross(w, e2)
    inv = _safe_div(1.0, jnp.dot(s1, e1))
    s = x - p0
    b1 = jnp.dot(s, s1) * inv
    b2 = jnp.dot(w, jnp.cross(s, e1)) * inv
    b1, b2 = jnp.clip(b1, 0.0, 1.0), jnp.clip(b2, 0.0, 1.0)
    tot = b1 + b2
    scale = jnp.where(tot > 1, _safe_div(1.0, tot), 1.0)
    b1, b2 = b1 * scale, b2 * scale
    third = jnp.asarray(1.0 / 3.0, b1.dtype)
    par = inv == 0
    b1, b2 = jnp.where(par, third, b1), jnp.where(par, third, b2)
    return jnp.stack([1.0 - b1 - b2, b1, b2])
