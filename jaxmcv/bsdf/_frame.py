"""The local shading frame: an orthonormal basis from a normal, and vectors to / from it.

The frame is a (3, 3) matrix whose rows are (s, t, n): s and t are the tangents, n the normal. A
direction v in world space has local coordinates ``F @ v`` = (v·s, v·t, v·n); in the local frame
z is the shading normal, so cosθ = v_z. Anisotropic roughness (alpha_u, alpha_v) is measured along
s and t; `frame` picks the tangents from the normal alone, so their azimuth is arbitrary (fine for
isotropic materials; supply your own tangent rows for anisotropic ones).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def frame(n: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Right-handed orthonormal basis (s, t, n) from a unit normal n, as rows.

    Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 2017), branchless: with
    σ = sign(n_z) (σ = +1 at n_z = +0), a = −1 / (σ + n_z), b = n_x n_y a,
        s = (1 + σ n_x² a, σ b, −σ n_x),   t = (b, σ + n_y² a, −n_y).
    Stable for every unit n, including n_z → ±1 and n_z = 0. s × t = n.
    """
    x, y, z = n[0], n[1], n[2]
    sigma = jnp.where(z >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1.0 / (sigma + z)
    b = x * y * a
    s = jnp.stack([1.0 + sigma * x * x * a, sigma * b, -sigma * x])
    t = jnp.stack([b, sigma + y * y * a, -y])
    return jnp.stack([s, t, n])


def to_local(F: Float[Array, "3 3"], v: Float[Array, "3"]) -> Float[Array, "3"]:
    """World → local: (v·s, v·t, v·n)."""
    return F @ v


def to_world(F: Float[Array, "3 3"], v: Float[Array, "3"]) -> Float[Array, "3"]:
    """Local → world: v_x s + v_y t + v_z n (the transpose of `to_local`)."""
    return v @ F


def cos_theta(w: Float[Array, "3"]) -> Float[Array, ""]:
    """cosθ of a local direction: its z component."""
    return w[2]


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """sqrt(max(x, 1e-30)): finite value and gradient everywhere (the gradient of sqrt at 0 is inf,
    and inf × a zero cotangent from an unselected `where` branch is NaN)."""
    return jnp.sqrt(jnp.maximum(x, 1e-30))


def safe_normalize(v: Float[Array, "3"]) -> Float[Array, "3"]:
    """v / |v|, with |v|² floored at 1e-30 so that a zero vector gives a finite (zero) result."""
    return v / safe_sqrt(jnp.sum(v * v))


def reflect(wo: Float[Array, "3"], h: Float[Array, "3"]) -> Float[Array, "3"]:
    """Mirror wo about the unit vector h: 2 (wo·h) h − wo."""
    return 2.0 * jnp.dot(wo, h) * h - wo


def guard(ok: Bool[Array, ""], w: Float[Array, "3"]) -> Float[Array, "3"]:
    """w where ok, else the normal (0, 0, 1): feed this to a computation whose result is then masked
    by ``where(ok, ..., 0)``, so that the discarded branch is benign and its gradient stays finite
    (the "double where" idiom)."""
    return jnp.where(ok, w, jnp.array([0.0, 0.0, 1.0], w.dtype))
