"""Fresnel reflectance: a dielectric interface (real IOR) and a conductor (complex IOR η + iκ).

All formulas are for unpolarised light, the average of the s and p reflectances (Born & Wolf,
"Principles of Optics", §1.5 and §13.2). The IOR is relative: inside over outside (the outside is
vacuum / air, IOR 1). Everything is finite, with finite gradients, for every input.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._frame import safe_sqrt

ETA_MIN = 1e-3  # real IORs are floored here, so that a nonsense 0 stays finite

# Gauss–Legendre nodes and weights on [0, 1] for the hemispherical average (32 nodes: error < 1e-6
# for η in [1.01, 3], where the integrand 2 μ F(μ) is smooth).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W


def fresnel_dielectric(cos_i: Float[Array, ""], eta: Float[Array, ""]) -> Float[Array, ""]:
    """Unpolarised reflectance of a smooth dielectric interface of relative IOR η.

    cos_i = cosθ_i > 0 is light arriving from the outside; cos_i < 0 from the inside (then η → 1/η).
    Snell: sin²θ_t = (1 − cos²θ_i) / η²; sin²θ_t ≥ 1 is total internal reflection (F = 1). Else
        r_s = (cosθ_i − η cosθ_t) / (cosθ_i + η cosθ_t),  r_p = (η cosθ_i − cosθ_t) / (η cosθ_i + cosθ_t),
        F = (r_s² + r_p²) / 2.
    Normal incidence: ((η − 1)/(η + 1))²; grazing (cosθ_i → 0 from outside): 1.
    """
    eta = jnp.maximum(eta, ETA_MIN)
    c = jnp.clip(cos_i, -1.0, 1.0)
    eta = jnp.where(c < 0, 1.0 / eta, eta)
    c = jnp.abs(c)
    sin2_t = (1.0 - c * c) / (eta * eta)
    tir = sin2_t >= 1.0
    cos_t = safe_sqrt(1.0 - sin2_t)
    r_s = (c - eta * cos_t) / (c + eta * cos_t)
    r_p = (eta * c - cos_t) / (eta * c + cos_t)
    return jnp.where(tir, 1.0, 0.5 * (r_s * r_s + r_p * r_p))


def fresnel_conductor(cos_i: Float[Array, ""], eta: Float[Array, "3"], k: Float[Array, "3"]
                      ) -> Float[Array, "3"]:
    """Unpolarised reflectance of a conductor of complex IOR η + iκ, per RGB channel.

    With c = cosθ_i (clamped to [0, 1]), s² = 1 − c²,
        t₀ = η² − κ² − s²,   a² + b² = sqrt(t₀² + 4 η² κ²),   a = sqrt((a² + b² + t₀) / 2),
        R_s = (a² + b² − 2 a c + c²) / (a² + b² + 2 a c + c²),
        R_p = R_s · (c² (a² + b²) − 2 a c s² + s⁴) / (c² (a² + b²) + 2 a c s² + s⁴),
        F = (R_s + R_p) / 2.
    Normal incidence: ((η − 1)² + κ²) / ((η + 1)² + κ²); grazing: 1. κ = 0 reduces to the
    dielectric formula for η ≥ 1.
    """
    c = jnp.clip(cos_i, 0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    eta2, k2 = eta * eta, k * k
    t0 = eta2 - k2 - s2
    a2b2 = safe_sqrt(t0 * t0 + 4.0 * eta2 * k2)
    # a² = (a²+b² + t0)/2, written as 2η²κ² / (a²+b² − t0) when t0 < 0 to avoid cancellation (κ ≫ η).
    a = safe_sqrt(jnp.where(t0 >= 0, 0.5 * (a2b2 + t0),
                            2.0 * eta2 * k2 / jnp.maximum(a2b2 - t0, 1e-12)))
    t1 = a2b2 + c2
    t2 = 2.0 * a * c
    R_s = (t1 - t2) / (t1 + t2 + 1e-30)
    t3 = c2 * a2b2 + s2 * s2
    t4 = t2 * s2
    R_p = R_s * (t3 - t4) / (t3 + t4 + 1e-30)
    return jnp.clip(0.5 * (R_s + R_p), 0.0, 1.0)


def fresnel_hemispherical(eta: Float[Array, ""]) -> Float[Array, ""]:
    """F̄_ext(η) = ∫_hemisphere F(cosθ) cosθ dω / π = ∫₀¹ 2 μ F(μ, η) dμ: the interface's reflectance
    for diffuse (cosine-distributed) light arriving from the outside. 32-node Gauss–Legendre."""
    eta = jnp.asarray(eta)
    x = jnp.asarray(_GL_X, dtype=eta.dtype)
    w = jnp.asarray(_GL_W, dtype=eta.dtype)
    return jnp.sum(w * 2.0 * x * fresnel_dielectric(x, eta))


def fresnel_hemispherical_internal(eta: Float[Array, ""]) -> Float[Array, ""]:
    """F̄_int(η): the same average for diffuse light arriving from the inside (so including total
    internal reflection). By reciprocity of the transmitted flux, 1 − F̄_int = (1 − F̄_ext) / η²."""
    eta = jnp.maximum(eta, ETA_MIN)
    return 1.0 - (1.0 - fresnel_hemispherical(eta)) / (eta * eta)
