"""Coated diffuse: a rough dielectric coat (IOR η, GGX α) over a Lambertian base of albedo R.

The model is the classic two-lobe approximation of Weidlich & Wilkie ("Arbitrarily Layered
Micro-Facet Surfaces", GRAPHITE 2007), in the form Mitsuba's ``roughplastic`` uses:

    f = F(wo·h) D(h) G2(wo, wi) / (4 cosθo cosθi)                                   (coat, specular)
      + (1 − F(cosθi)) (1 − F(cosθo)) · R / (π η² (1 − R F̄_int))                    (base, diffuse)

F is the smooth dielectric Fresnel of the coat. The diffuse term follows light in: (1 − F(cosθi))
of the flux enters; the base scatters it, and the part the coat reflects back down (its diffuse
internal reflectance F̄_int, `fresnel_hemispherical_internal`) bounces again, the geometric series
R Σ (R F̄_int)ⁿ = R / (1 − R F̄_int); radiance leaving the denser medium is divided by η², and
(1 − F(cosθo)) of it gets out. With a smooth coat and R = 1 the albedo is exactly 1 − F(cosθo).

What it ignores: the roughness of the coat for the light that passes through it (the transmission
uses the smooth-interface Fresnel at the macro-normal and no refraction blur); absorption and
thickness of the coat (pbrt-v4's ``albedo``/``thickness``, default no absorption); multiple
scattering between the coat's microfacets; the angular dependence of the internal reflections.
pbrt-v4 instead simulates the layer by a stochastic random walk, so its values differ from these
(by an amount not measured here). The model is reciprocal: every factor is symmetric in (wo, wi).

A smooth coat (max α < ALPHA_SMOOTH = 1e-3) keeps the diffuse term and makes the specular lobe a
delta, invisible to light sampling (pbrt-v4 semantics).

Sampling: u₀ picks the specular lobe with probability
    p_spec = F(cosθo) / (F(cosθo) + (1 − F(cosθo)) · mean_RGB(R (1 − F̄_ext) / (η² (1 − R F̄_int)))),
the ratio of the two lobes' approximate albedos (0 when the coat is smooth); u₁, u₂ give the
direction (GGX visible normals or cosine-weighted). pdf = p_spec pdf_GGX + (1 − p_spec) cosθi / π.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._diffuse import cosine_hemisphere
from ._frame import guard
from ._fresnel import ETA_MIN, fresnel_dielectric, fresnel_hemispherical, fresnel_hemispherical_internal
from ._microfacet import (ggx_D, ggx_reflection_pdf, ggx_reflection_sample, ggx_visibility, half_cos,
                          half_vector, is_smooth)


def _diffuse_norm(R: Float[Array, "3"], eta: Float[Array, ""]) -> Float[Array, "3"]:
    """R / (η² (1 − R F̄_int)): the base's radiance factor seen through the coat (before the two
    Fresnel transmissions and the 1/π)."""
    F_int = fresnel_hemispherical_internal(eta)
    return R / (eta * eta * jnp.maximum(1.0 - R * F_int, 1e-6))


def coated_spec_weight(R: Float[Array, "3"], alpha: Float[Array, "2"], eta: Float[Array, ""],
                       wo: Float[Array, "3"]) -> Float[Array, ""]:
    """p_spec, the probability that `coated_sample` samples the specular lobe (see module docstring)."""
    eta = jnp.maximum(eta, ETA_MIN)
    Fo = fresnel_dielectric(jnp.maximum(wo[2], 0.0), eta)
    w_diff = (1.0 - Fo) * jnp.mean(_diffuse_norm(R, eta) * (1.0 - fresnel_hemispherical(eta)))
    p = Fo / jnp.maximum(Fo + w_diff, 1e-12)
    return jnp.where(is_smooth(alpha), 0.0, jnp.clip(p, 0.0, 1.0))


def coated_f(R: Float[Array, "3"], alpha: Float[Array, "2"], eta: Float[Array, ""],
             wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """The two-lobe value above (sr⁻¹, RGB); 0 unless both directions are above the surface."""
    valid = (wo[2] > 0) & (wi[2] > 0)
    wo, wi = guard(valid, wo), guard(valid, wi)
    eta = jnp.maximum(eta, ETA_MIN)
    h = half_vector(wo, wi)
    spec = fresnel_dielectric(half_cos(wo, wi), eta) * ggx_D(h, alpha) * ggx_visibility(wo, wi, alpha)
    spec = jnp.where(is_smooth(alpha), 0.0, spec)
    T = (1.0 - fresnel_dielectric(wi[2], eta)) * (1.0 - fresnel_dielectric(wo[2], eta))
    diff = T / math.pi * _diffuse_norm(R, eta)
    return jnp.where(valid, spec + diff, 0.0)


def coated_pdf(R: Float[Array, "3"], alpha: Float[Array, "2"], eta: Float[Array, ""],
               wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, ""]:
    """Mixture pdf p_spec pdf_GGX(wi) + (1 − p_spec) cosθi / π (sr⁻¹); 0 unless both are above."""
    valid = (wo[2] > 0) & (wi[2] > 0)
    p = coated_spec_weight(R, alpha, eta, wo)
    pdf = p * ggx_reflection_pdf(wo, wi, alpha) + (1.0 - p) * jnp.maximum(wi[2], 0.0) / math.pi
    return jnp.where(valid, pdf, 0.0)


def coated_sample(R: Float[Array, "3"], alpha: Float[Array, "2"], eta: Float[Array, ""],
                  wo: Float[Array, "3"], u: Float[Array, "3"]):
    """(wi, pdf, f): u₀ < p_spec samples the coat's GGX lobe with u₁, u₂, else the cosine lobe;
    pdf (the mixture) and f are evaluated at wi. Below-horizon wi: pdf 0 and f 0."""
    ok = wo[2] > 0
    wo_s = guard(ok, wo)
    spec = u[0] < coated_spec_weight(R, alpha, eta, wo_s)
    wi = jnp.where(spec, ggx_reflection_sample(wo_s, alpha, u[1:]), cosine_hemisphere(u[1:]))
    pdf = jnp.where(ok, coated_pdf(R, alpha, eta, wo, wi), 0.0)
    f = jnp.where(pdf > 0, coated_f(R, alpha, eta, wo, wi), 0.0)
    return wi, pdf, f
