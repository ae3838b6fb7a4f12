"""Points on a light, uniform by area: triangles, spheres and disks (docs/design.md §1)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..model import DISK, SPHERE, TRIANGLE, Lights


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
