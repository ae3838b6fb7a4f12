"""Points on a light: uniform by area (`sample_point`), or by solid angle from a shading point
(`sample_from`, with its density `pdf_from`), for triangles, spheres and disks (docs/design.md §1).

`Lights.emitter_sampling` (static) chooses: "area" samples every light by area (`sample_point`);
"solid_angle" (the default) samples as pbrt-v4 does, from the shading point x with normal n:

- a triangle whose solid angle Ω from x lies in [3e-4, 6.22] sr (pbrt-v4's MinSphericalSampleArea,
  MaxSphericalSampleArea) by its spherical triangle (Arvo 1995), u first warped bilinearly by the
  receiver's |cos| at the vertices (floored at 0.01; no warp where n = 0): density
  bilinear_pdf(u′) / Ω per steradian. Outside the thresholds (far away, edge-on, x in its plane or
  on it, a sliver), by area as before;
- a sphere seen from outside uniformly in the cone it subtends (density 1 / (2π (1 − cos θmax)),
  1 − cos θmax from sin²θmax / (1 + cos θmax), exact where pbrt-v4 needs a small-angle series);
  from inside (|x − c| ≤ r), by area;
- a disk by area (as pbrt-v4).

The area fallback's density in solid angle is d² / (A |cos θ_y|). Every result is finite: a sample
with no density (degenerate emitter, x on it, a grazing area sample whose density overflows) has
pdf_w = 0 and weight 0.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..model import DISK, SPHERE, TRIANGLE, Lights
from ._spherical import (MAX_SPHERICAL_AREA, MIN_SPHERICAL_AREA, _safe_div, bilinear_pdf,
                         invert_spherical_triangle, sample_bilinear, sample_spherical_triangle, spherical_triangle_area, triangle_hit,
                         warp_weights)

EMITTER_SAMPLING = ("solid_angle", "area")
# a density above this (per sr) counts as none: 1/it is far below any contribution float32 keeps
_PDF_MAX = 1e30


def _frame(n: Float[Array, "3"]):
    """Branchless orthonormal basis around unit n (Duff et al. 2017)."""
    s = jnp.where(n[2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    t = jnp.stack([1.0 + s * n[0] * n[0] * a, s * b, -s * n[0]])
    bt = jnp.stack([b, s + n[1] * n[1] * a, -n[1]])
    return t, bt


def sample_point(lights: Lights, l: Int[Array, ""], u: Float[Array, "2"]):
    """Uniform point on light l from u in [0, 1)^2.

    Returns (y (3,), n (3,), pdf_area ()), where n is the unit normal on the emitting side and
    pdf_area = 1 / area (m⁻²). The triangle uses the square-root warp (b0 = 1 − √u0, b1 = u1 √u0);
    the sphere z = 1 − 2 u0, φ = 2π u1; the disk the concentric map (Shirley & Chiu 1997).
    """
    kind, p, r = lights.kind[l], lights.p[l], lights.radius[l]

    def triangle():   # the square-root warp
        su = jnp.sqrt(u[0])
        b0, b1 = 1.0 - su, u[1] * su
        return b0 * p[0] + b1 * p[1] + (1.0 - b0 - b1) * p[2], lights.axis[l]

    def sphere():     # p[1, 0] = +1 outward, -1 for a reversed orientation
        z = 1.0 - 2.0 * u[0]
        rho = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * jnp.pi * u[1]
        w = jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z])
        return p[0] + r * w, w * p[1, 0]

    def disk():       # the concentric square-to-disk map
        a, b = 2.0 * u[0] - 1.0, 2.0 * u[1] - 1.0
        use_a = jnp.abs(a) > jnp.abs(b)
        rad = jnp.where(use_a, a, b)
        theta = jnp.where(use_a, (jnp.pi / 4) * b / jnp.where(a == 0, 1.0, a),
                          jnp.pi / 2 - (jnp.pi / 4) * a / jnp.where(b == 0, 1.0, b))
        t, bt = _frame(p[1])
        return p[0] + r * rad * (jnp.cos(theta) * t + jnp.sin(theta) * bt), p[1]

    # Only the kinds the table holds (`Lights.kinds`): vmapped, each is computed for every sample.
    present = (TRIANGLE, SPHERE, DISK) if lights.kinds is None else lights.kinds
    y, n = triangle() if TRIANGLE in present or len(present) == 0 else (None, None)
    for k, fn in ((SPHERE, sphere), (DISK, disk)):
        if k in present:
            yk, nk = fn()
            y, n = (yk, nk) if y is None else (jnp.where(kind == k, yk, y), jnp.where(kind == k, nk, n))
    return y, n, 1.0 / lights.area[l]


def emitted(lights: Lights, l: Int[Array, ""], n: Float[Array, "3"], w: Float[Array, "3"]) -> Float[Array, "3"]:
    """Radiance leaving light l along unit direction w from a point with normal n.

    One-sided emitters emit only where dot(n, w) > 0 (pbrt's DiffuseAreaLight); two-sided both ways.
    """
    front = (jnp.dot(n, w) > 0) | lights.two_sided[l]
    return jnp.where(front, lights.L[l], 0.0)


def _present(lights: Lights):
    return (TRIANGLE, SPHERE, DISK) if lights.kinds is None else lights.kinds


def _area_pdf_w(lights, l, x, y, ny):
    """The area strategy's density per steradian at y (normal ny) seen from x: d² / (A |cos θ_y|),
    with 1 / pdf_w (the weight); both 0 where it is undefined or overflows."""
    v = y - x
    d2 = jnp.sum(v * v)
    cos_y = jnp.abs(jnp.dot(ny, v)) * _safe_div(1.0, jnp.sqrt(d2))
    area = lights.area[l]
    den = area * cos_y
    pdf = _safe_div(d2, den)
    ok = (pdf > 0) & (pdf < _PDF_MAX) & (d2 > 0)
    return jnp.where(ok, pdf, 0.0), jnp.where(ok, _safe_div(den, d2), 0.0)


def _triangle_dirs(p, x):
    a, b, c = (q - x for q in p)
    unit = lambda v: v * _safe_div(1.0, jnp.sqrt(jnp.sum(v * v)))  # noqa: E731
    a, b, c = unit(a), unit(b), unit(c)
    omega = spherical_triangle_area(a, b, c)
    spherical = (omega >= MIN_SPHERICAL_AREA) & (omega <= MAX_SPHERICAL_AREA)
    return a, b, c, omega, spherical


def _cone(lights, l, x):
    """(outside, sin²θmax, 1 − cos θmax) of sphere l seen from x."""
    c, r = lights.p[l, 0], lights.radius[l]
    d2 = jnp.sum((c - x) ** 2)
    outside = d2 > r * r
    sin2 = jnp.clip(_safe_div(r * r, d2), 0.0, 1.0)
    # 1 − cos θmax = sin²θmax / (1 + cos θmax): no cancellation, so pbrt-v4's small-angle series
    # (below sin²θmax = 6.85e-4, which it needs for float32) is not needed
    one_minus = sin2 / (1.0 + jnp.sqrt(1.0 - sin2))
    return outside, sin2, one_minus


def sample_from(lights: Lights, l: Int[Array, ""], x: Float[Array, "3"], n: Float[Array, "3"],
                u: Float[Array, "2"]):
    """A point on light l sampled from shading point x (normal n, zero for none) as
    `Lights.emitter_sampling` says (module doc), from u in [0, 1)².

    Returns (y (3,), ny (3,), pdf_w (), weight ()): the point, its unit normal on the emitting side,
    the density of the direction x → y per steradian and weight = 1 / pdf_w (the factor of
    f Le in F̂); pdf_w = weight = 0 for a sample of no density.
    """
    y, ny, _ = sample_point(lights, l, u)
    if lights.emitter_sampling == "area":
        pdf, wgt = _area_pdf_w(lights, l, x, y, ny)
        return y, ny, pdf, wgt
    kind, p = lights.kind[l], lights.p[l]
    present = _present(lights)
    pdf, wgt = _area_pdf_w(lights, l, x, y, ny)
    if TRIANGLE in present:
        a, b, c, omega, spherical = _triangle_dirs(p, x)
        wts = warp_weights(n, a, b, c)
        uw = sample_bilinear(u, wts)
        w, ok = sample_spherical_triangle(a, b, c, omega, uw)
        bary = triangle_hit(x, w, p[0], p[1], p[2])
        y_s = bary @ p
        pdf_s = _safe_div(bilinear_pdf(uw, wts), omega)
        ok = ok & (pdf_s > 0) & (pdf_s < _PDF_MAX) & jnp.any(y_s != x)
        use = (kind == TRIANGLE) & spherical
        y = jnp.where(use, y_s, y)
        pdf = jnp.where(use, jnp.where(ok, pdf_s, 0.0), pdf)
        wgt = jnp.where(use, jnp.where(ok, _safe_div(1.0, pdf_s), 0.0), wgt)
    if SPHERE in present:
        ctr, r = p[0], lights.radius[l]
        outside, sin2, one_minus = _cone(lights, l, x)
        # the cone around x → centre: cos θ uniform in [cos θmax, 1] (or sin²θ uniform for a small cone)
        h = u[0] * one_minus                                 # 1 − cos θ
        sin2_t = h * (2.0 - h)
        cos_t = jnp.sqrt(jnp.maximum(0.0, 1.0 - sin2_t))
        sin_max = jnp.sqrt(sin2)
        # the angle at the centre between the axis and the sampled point
        cos_al = _safe_div(sin2_t, sin_max) + cos_t * jnp.sqrt(jnp.maximum(0.0, 1.0 - _safe_div(sin2_t, sin2)))
        cos_al = jnp.clip(cos_al, -1.0, 1.0)
        sin_al = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_al * cos_al))
        phi = 2.0 * jnp.pi * u[1]
        axis = (ctr - x) * _safe_div(1.0, jnp.sqrt(jnp.sum((ctr - x) ** 2)))
        t, bt = _frame(jnp.where(outside, axis, jnp.array([0.0, 0.0, 1.0], axis.dtype)))
        m = -(sin_al * jnp.cos(phi) * t + sin_al * jnp.sin(phi) * bt + cos_al * axis)   # outward normal
        y_c = ctr + r * m
        pdf_c = _safe_div(1.0, 2.0 * jnp.pi * one_minus)
        ok = (pdf_c > 0) & (pdf_c < _PDF_MAX)
        use = (kind == SPHERE) & outside
        y = jnp.where(use, y_c, y)
        ny = jnp.where(use, m * p[1, 0], ny)
        pdf = jnp.where(use, jnp.where(ok, pdf_c, 0.0), pdf)
        wgt = jnp.where(use, jnp.where(ok, _safe_div(1.0, pdf_c), 0.0), wgt)
    return y, ny, pdf, wgt


def pdf_from(lights: Lights, l: Int[Array, ""], x: Float[Array, "3"], n: Float[Array, "3"],
             y: Float[Array, "3"]) -> Float[Array, ""]:
    """The density per steradian with which `sample_from` (same x, n) picks the direction x → y,
    y a point on light l (where a ray from x first meets it): the same strategy, the bilinear
    warp's density at the u that maps to y included. 0 where the strategy gives y no density."""
    kind, p = lights.kind[l], lights.p[l]
    present = _present(lights)
    # the normal at y, for the area strategy
    ny = lights.axis[l]
    if SPHERE in present:
        ns = (y - p[0]) * _safe_div(1.0, lights.radius[l])
        ny = jnp.where(kind == SPHERE, ns, ny)
    if DISK in present:
        ny = jnp.where(kind == DISK, p[1], ny)
    pdf, _ = _area_pdf_w(lights, l, x, y, ny)
    if lights.emitter_sampling == "area":
        return pdf
    if TRIANGLE in present:
        a, b, c, omega, spherical = _triangle_dirs(p, x)
        v = y - x
        w = v * _safe_div(1.0, jnp.sqrt(jnp.sum(v * v)))
        uw = invert_spherical_triangle(a, b, c, omega, w)
        pdf_s = _safe_div(bilinear_pdf(uw, warp_weights(n, a, b, c)), omega)
        pdf_s = jnp.where((pdf_s < _PDF_MAX) & jnp.any(w != 0), pdf_s, 0.0)
        pdf = jnp.where((kind == TRIANGLE) & spherical, pdf_s, pdf)
    if SPHERE in present:
        outside, _, one_minus = _cone(lights, l, x)
        pdf_c = _safe_div(1.0, 2.0 * jnp.pi * one_minus)
        pdf_c = jnp.where(pdf_c < _PDF_MAX, pdf_c, 0.0)
        pdf = jnp.where((kind == SPHERE) & outside, pdf_c, pdf)
    return pdf
