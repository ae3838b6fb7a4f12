"""Diffuse transmission (pbrt-v4's DiffuseTransmissionBxDF): a Lambertian lobe on each side.

    f(wo, wi) = R / π  when wo and wi are on the same side of the surface,
                T / π  when they are on opposite sides,

with reflectance R and transmittance T in [0, 1] (R + T ≤ 1 conserves energy). Sampling picks the
reflection lobe with probability p_R = max(R) / (max(R) + max(T)) (pbrt-v4's choice) and draws a
cosine-weighted direction on that side, so pdf(wi) = p_side · |cos θi| / π. Local frame, z = the
shading normal; unlike the reflection-only BSDFs, wi below the surface is not zero.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._diffuse import cosine_hemisphere


def _p_reflect(R: Float[Array, "3"], T: Float[Array, "3"]) -> Float[Array, ""]:
    r, t = jnp.max(R), jnp.max(T)
    return jnp.where(r + t > 0, r / jnp.where(r + t > 0, r + t, 1.0), 0.0)


def transmission_f(R: Float[Array, "3"], T: Float[Array, "3"], wo: Float[Array, "3"],
                   wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """f(wo, wi), sr⁻¹: R / π on wo's side, T / π on the other, 0 on the horizon."""
    s = wo[2] * wi[2]
    return jnp.where(s > 0, R / math.pi, jnp.where(s < 0, T / math.pi, jnp.zeros_like(R)))


def transmission_pdf(R: Float[Array, "3"], T: Float[Array, "3"], wo: Float[Array, "3"],
                     wi: Float[Array, "3"]) -> Float[Array, ""]:
    """Solid-angle density of `transmission_sample`, sr⁻¹."""
    s = wo[2] * wi[2]
    pr = _p_reflect(R, T)
    side = jnp.where(s > 0, pr, jnp.where(s < 0, 1.0 - pr, 0.0))
    side = jnp.where(jnp.max(R) + jnp.max(T) > 0, side, 0.0)
    return side * jnp.abs(wi[2]) / math.pi


def transmission_sample(R: Float[Array, "3"], T: Float[Array, "3"], wo: Float[Array, "3"],
                        u: Float[Array, "3"]):
    """(wi, pdf, f): u₀ < p_R reflects (wi on wo's side), else transmits; u₁, u₂ give the
    cosine-weighted direction. A black surface (R = T = 0) fails: pdf 0, f 0."""
    w = cosine_hemisphere(u[1:])
    up = jnp.where(wo[2] < 0, -1.0, 1.0).astype(w.dtype)
    side = jnp.where(u[0] < _p_reflect(R, T), up, -up)
    wi = w * jnp.stack([jnp.ones_like(side), jnp.ones_like(side), side])
    pdf = transmission_pdf(R, T, wo, wi)
    f = jnp.where(pdf > 0, transmission_f(R, T, wo, wi), 0.0)
    return wi, pdf, f
