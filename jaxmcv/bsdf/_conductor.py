"""Rough conductor: GGX microfacet reflection with the conductor Fresnel term (complex IOR η + iκ).

    f(wo, wi) = F_cond(wo·h; η, κ) D(h) G2(wo, wi) / (4 cosθo cosθi) = F · D · V,  h = (wo + wi)/|wo + wi|,

per RGB channel, with the height-correlated Smith G2 and visible-normal sampling of `_microfacet`.
Single scattering only: energy lost to multiple bounces between microfacets is not restored. For
a white conductor (F = 1) at normal incidence the albedo is 0.95 at α = 0.2, 0.69 at α = 0.5 and
0.31 at α = 1 (measured by quadrature in tests/test_bsdf.py).

α is used as given (the loaders remap roughness). max(α_x, α_y) < ALPHA_SMOOTH = 1e-3 is treated as
a perfect mirror, as pbrt-v4 does: a delta lobe, so f = 0 and pdf = 0 for every pair of directions
and `conductor_sample` returns the mirror direction with pdf 0 (a failed sample): light sampling
gets no direct light from it, like pbrt's direct-lighting integrator.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._frame import guard
from ._fresnel import fresnel_conductor
from ._microfacet import (ggx_D, ggx_reflection_pdf, ggx_reflection_sample, ggx_visibility, half_cos,
                          half_vector, is_smooth)


def conductor_f(alpha: Float[Array, "2"], eta: Float[Array, "3"], k: Float[Array, "3"],
                wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """F(wo·h) D(h) V(wo, wi) (sr⁻¹, RGB); 0 unless both directions are above the surface and the
    lobe is rough."""
    valid = (wo[2] > 0) & (wi[2] > 0) & ~is_smooth(alpha)
    wo, wi = guard(valid, wo), guard(valid, wi)
    h = half_vector(wo, wi)
    F = fresnel_conductor(half_cos(wo, wi), eta, k)
    return jnp.where(valid, F * (ggx_D(h, alpha) * ggx_visibility(wo, wi, alpha)), 0.0)


def conductor_pdf(alpha: Float[Array, "2"], wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, ""]:
    """Solid-angle pdf of `conductor_sample` (the GGX visible-normal reflection pdf); 0 when smooth."""
    return jnp.where(is_smooth(alpha), 0.0, ggx_reflection_pdf(wo, wi, alpha))


def conductor_sample(alpha: Float[Array, "2"], eta: Float[Array, "3"], k: Float[Array, "3"],
                     wo: Float[Array, "3"], u: Float[Array, "2"]):
    """(wi, pdf, f): wi = reflect(wo, h), h ~ D_wo (Heitz 2018); pdf, f evaluated at wi.
    Below-horizon wi, wo not above the surface, or a smooth lobe: pdf 0 and f 0."""
    ok = wo[2] > 0
    wo_s = guard(ok, wo)
    mirror = wo_s * jnp.array([-1.0, -1.0, 1.0], wo.dtype)
    wi = jnp.where(is_smooth(alpha), mirror, ggx_reflection_sample(wo_s, alpha, u))
    pdf = jnp.where(ok, conductor_pdf(alpha, wo, wi), 0.0)
    f = jnp.where(pdf > 0, conductor_f(alpha, eta, k, wo, wi), 0.0)
    return wi, pdf, f
