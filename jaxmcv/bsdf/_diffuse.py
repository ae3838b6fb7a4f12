"""Lambertian reflection: f = R / π, cosine-weighted hemisphere sampling.

Local frame, z = normal, both directions pointing away from the surface (the dispatcher in
`_dispatch` mirrors a lower-hemisphere wo to the upper one first).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float


def _same_side(wo: Float[Array, "3"], wi: Float[Array, "3"]):
    return (wo[2] > 0) & (wi[2] > 0)


def cosine_hemisphere(u: Float[Array, "2"]) -> Float[Array, "3"]:
    """Cosine-weighted direction (Malley's method through the polar disk map):
        r = sqrt(u₀), φ = 2π u₁,  w = (r cos φ, r sin φ, sqrt(1 − u₀)),  pdf = cosθ / π.
    The polar map is smooth in u (no concentric-map kinks); u₀ = 0 gives the normal, u₀ → 1 the horizon."""
    r = jnp.sqrt(u[0])
    phi = 2.0 * math.pi * u[1]
    return jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi), jnp.sqrt(jnp.maximum(1.0 - u[0], 0.0))])


def diffuse_f(R: Float[Array, "3"], wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """f = R / π (sr⁻¹) when wo and wi are both above the surface, else 0. Albedo ∫ f cosθi dωi = R."""
    return jnp.where(_same_side(wo, wi), R / math.pi, jnp.zeros_like(R))


def diffuse_pdf(wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, ""]:
    """pdf(wi) = cosθi / π (sr⁻¹) when both directions are above the surface, else 0."""
    return jnp.where(_same_side(wo, wi), wi[2] / math.pi, 0.0)


def diffuse_sample(R: Float[Array, "3"], wo: Float[Array, "3"], u: Float[Array, "2"]):
    """(wi, pdf, f) with wi = cosine_hemisphere(u); pdf and f are `diffuse_pdf` / `diffuse_f` at wi
    (0 when wo is not above the surface or wi lands on the horizon)."""
    wi = cosine_hemisphere(u)
    pdf = diffuse_pdf(wo, wi)
    f = jnp.where(pdf > 0, diffuse_f(R, wo, wi), 0.0)
    return wi, pdf, f
