"""The anisotropic GGX (Trowbridge–Reitz) microfacet distribution, Smith masking and VNDF sampling.

Local frame (z = normal), directions pointing away from the surface, alpha = (α_x, α_y) along the
frame's (s, t) tangents. Masking–shadowing is Smith's **height-correlated** G2 (Heitz 2014,
"Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", Eq. 99), not the separable
product G1·G1. Sampling draws visible normals (Heitz 2018, "Sampling the GGX Distribution of
Visible Normals", JCGT 7(4)); its solid-angle pdf is in closed form below.

Numerics. With S(w) = sqrt(w_z² + α_x² w_x² + α_y² w_y²), Smith's Λ(w) = (S/|w_z| − 1)/2, so
    G1(w) = 2|w_z| / (|w_z| + S(w)),
    G2(wo, wi) = 1 / (1 + Λo + Λi) = 2 |z_o| |z_i| / (|z_i| S_o + |z_o| S_i),
    V = G2 / (4 |z_o| |z_i|) = 1 / (2 (|z_i| S_o + |z_o| S_i)),
    pdf(wi) = D_wo(h) / (4 wo·h) = G1(wo) D(h) / (4 z_o) = D(h) / (2 (z_o + S_o)),
in which the 1/cos factors cancel, so grazing directions (cosθ → 1e-6) stay finite. α is clamped
below at ALPHA_MIN = 1e-4, where D ≤ 1/(π α_x α_y) ≈ 3e7 still fits float32 comfortably; cosines
below COS_MIN = 1e-9 are clamped. Materials treat α < ALPHA_SMOOTH as a delta lobe (see `is_smooth`).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._frame import guard, reflect, safe_normalize, safe_sqrt

ALPHA_MIN = 1e-4
# pbrt-v4's TrowbridgeReitzDistribution::EffectivelySmooth threshold: max(α_x, α_y) below this is a
# perfect mirror / smooth interface, i.e. a delta lobe that light sampling never hits.
ALPHA_SMOOTH = 1e-3
COS_MIN = 1e-9


def is_smooth(alpha: Float[Array, "2"]) -> Bool[Array, ""]:
    """True where max(α_x, α_y) < ALPHA_SMOOTH: the lobe is a delta (f = 0, pdf = 0 off the mirror)."""
    return jnp.max(alpha) < ALPHA_SMOOTH


def _alpha(alpha: Float[Array, "2"]) -> tuple[Float[Array, ""], Float[Array, ""]]:
    a = jnp.maximum(alpha, ALPHA_MIN)
    return a[0], a[1]


def _S(w: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """S(w) = sqrt(w_z² + α_x² w_x² + α_y² w_y²) (so that 1 + Λ(w) = (|w_z| + S) / (2 |w_z|))."""
    ax, ay = _alpha(alpha)
    return safe_sqrt(w[2] * w[2] + (ax * w[0]) ** 2 + (ay * w[1]) ** 2)


def _cos(w: Float[Array, "3"]) -> Float[Array, ""]:
    return jnp.maximum(jnp.abs(w[2]), COS_MIN)


def ggx_D(h: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Normal distribution, sr⁻¹ (normalised: ∫ D(h) cosθ_h dω_h = 1 over the upper hemisphere):
        D(h) = 1 / (π α_x α_y (h_x²/α_x² + h_y²/α_y² + h_z²)²),   0 for h_z ≤ 0.
    (The same as 1 / (π α_x α_y cos⁴θ (1 + tan²θ (cos²φ/α_x² + sin²φ/α_y²))²) for unit h.)"""
    ax, ay = _alpha(alpha)
    up = h[2] > 0
    h = guard(up, h)
    q = jnp.maximum((h[0] / ax) ** 2 + (h[1] / ay) ** 2 + h[2] * h[2], 1e-6)
    return jnp.where(up, 1.0 / (math.pi * ax * ay * q * q), 0.0)


def smith_lambda(w: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Λ(w) = (sqrt(1 + (α_x² w_x² + α_y² w_y²) / w_z²) − 1) / 2 (GGX)."""
    return 0.5 * (_S(w, alpha) / _cos(w) - 1.0)


def smith_G1(w: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Masking G1(w) = 1 / (1 + Λ(w)) = 2|w_z| / (|w_z| + S(w)), in [0, 1]."""
    z = _cos(w)
    return 2.0 * z / (z + _S(w, alpha))


def smith_G2(wo: Float[Array, "3"], wi: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Height-correlated masking–shadowing G2 = 1 / (1 + Λ(wo) + Λ(wi)) (Heitz 2014, Eq. 99)."""
    zo, zi = _cos(wo), _cos(wi)
    return 2.0 * zo * zi / (zi * _S(wo, alpha) + zo * _S(wi, alpha))


def ggx_visibility(wo: Float[Array, "3"], wi: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """V = G2 / (4 |cosθo| |cosθi|) = 1 / (2 (|z_i| S_o + |z_o| S_i)), so f_spec = F · D · V."""
    zo, zi = _cos(wo), _cos(wi)
    return 0.5 / (zi * _S(wo, alpha) + zo * _S(wi, alpha))


def half_vector(wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """The reflection half vector h = (wo + wi) / |wo + wi| (finite for wo = −wi)."""
    return safe_normalize(wo + wi)


def half_cos(wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, ""]:
    """wo·h = wi·h = |wo + wi| / 2 for the reflection half vector (since |wo + wi|² = 2 + 2 wo·wi):
    symmetric in (wo, wi), so the Fresnel factor is exactly reciprocal in floating point."""
    return 0.5 * safe_sqrt(jnp.sum((wo + wi) ** 2))


def ggx_sample_vndf(wo: Float[Array, "3"], alpha: Float[Array, "2"], u: Float[Array, "2"]) -> Float[Array, "3"]:
    """A microfacet normal h drawn from the visible-normal distribution D_wo(h) (Heitz 2018, Listing 1).

    Stretch wo to the unit-roughness configuration, draw a point on the projected hemisphere
    (a disk of which one half is warped by (1 + V_z)/2), lift it to the hemisphere, unstretch.
    wo must be in the upper hemisphere (z ≥ 0). u ∈ [0, 1)².
    """
    ax, ay = _alpha(alpha)
    Vh = safe_normalize(jnp.stack([ax * wo[0], ay * wo[1], jnp.maximum(wo[2], 0.0)]))
    lensq = Vh[0] * Vh[0] + Vh[1] * Vh[1]
    has_xy = lensq > 1e-14
    inv = jnp.where(has_xy, 1.0 / safe_sqrt(lensq), 0.0)
    one, zero = jnp.ones_like(Vh[0]), jnp.zeros_like(Vh[0])
    T1 = jnp.where(has_xy, jnp.stack([-Vh[1] * inv, Vh[0] * inv, zero]), jnp.stack([one, zero, zero]))
    T2 = jnp.cross(Vh, T1)
    r = jnp.sqrt(u[0])
    phi = 2.0 * math.pi * u[1]
    t1 = r * jnp.cos(phi)
    t2 = r * jnp.sin(phi)
    s = 0.5 * (1.0 + Vh[2])
    t2 = (1.0 - s) * safe_sqrt(1.0 - t1 * t1) + s * t2
    Nh = t1 * T1 + t2 * T2 + safe_sqrt(1.0 - t1 * t1 - t2 * t2) * Vh
    return safe_normalize(jnp.stack([ax * Nh[0], ay * Nh[1], jnp.maximum(Nh[2], 0.0)]))


def ggx_vndf_pdf(wo: Float[Array, "3"], h: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Density of `ggx_sample_vndf` over h, sr⁻¹: D_wo(h) = G1(wo) max(0, wo·h) D(h) / cosθo
    = 2 max(0, wo·h) D(h) / (z_o + S_o)."""
    zo = _cos(wo)
    return 2.0 * jnp.maximum(jnp.dot(wo, h), 0.0) * ggx_D(h, alpha) / (zo + _S(wo, alpha))


def ggx_reflection_sample(wo: Float[Array, "3"], alpha: Float[Array, "2"], u: Float[Array, "2"]
                          ) -> Float[Array, "3"]:
    """wi = reflect(wo, h) for h ~ D_wo. wi may fall below the horizon (a failed sample)."""
    return reflect(wo, ggx_sample_vndf(wo, alpha, u))


def ggx_reflection_pdf(wo: Float[Array, "3"], wi: Float[Array, "3"], alpha: Float[Array, "2"]) -> Float[Array, ""]:
    """Solid-angle density of `ggx_reflection_sample` at wi, sr⁻¹ (both upper hemisphere):
        pdf(wi) = D_wo(h) / (4 wo·h) = D(h) / (2 (z_o + S_o)),  h = half_vector(wo, wi);
    0 when either direction is at or below the horizon. Integrates to 1 − P(wi below the horizon)."""
    valid = (wo[2] > 0) & (wi[2] > 0)
    wo, wi = guard(valid, wo), guard(valid, wi)
    h = half_vector(wo, wi)
    return jnp.where(valid, ggx_D(h, alpha) / (2.0 * (_cos(wo) + _S(wo, alpha))), 0.0)
