"""One BSDF per shading point: its parameters, and f / pdf / sample dispatched on the material kind.

Kernels are for ONE shading point; vmap them. Directions are in the local shading frame (z = the
shading normal; see `frame`, `to_local`), unit length, pointing away from the surface. The BSDF is
two-sided: when wo is below the surface (wo_z < 0) both directions are mirrored through the tangent
plane first, so the result depends only on whether wo and wi are on the same side. Every kind but
DIFFUSE_TRANSMISSION reflects only: different sides give f = 0, pdf = 0. DIELECTRIC (and any unknown kind)
is f = 0, pdf = 0, and `sample` returns pdf 0: pbrt's direct-lighting integrator gets no direct light
through a delta BSDF.

`sample(params, wo, u)` returns wi together with `pdf(params, wo, wi)` and `f(params, wo, wi)` at
that wi (evaluated, not tracked through the sampler, so the three always agree); a failed sample
(wi on or below the horizon, a delta lobe) has pdf 0 and f 0, never NaN.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..model import DIELECTRIC, DIFFUSE, Materials
from ._coated import coated_f, coated_pdf, coated_sample
from ._conductor import conductor_f, conductor_pdf, conductor_sample
from ._diffuse import diffuse_f, diffuse_pdf, diffuse_sample
from ._transmission import transmission_f, transmission_pdf, transmission_sample


class BSDFParams(eqx.Module):
    """The BSDF at one shading point (texture lookups already done by the caller).

    kind: DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC or DIFFUSE_TRANSMISSION (int32 scalar).
    reflectance (3,): the diffuse / base albedo in [0, 1]. alpha (2,): GGX (α_u, α_v) along the
    frame's (s, t). eta (3,), k (3,): the conductor's complex IOR η + iκ per RGB channel; the coat's
    IOR is eta[0]. transmittance (3,) in [0, 1]: DIFFUSE_TRANSMISSION's T; None means 0 (a scene
    without transmissive materials carries none). kinds (static): the kinds ``kind`` can take
    (`Materials.kinds`), None for any; the dispatch compiles only their branches.
    """

    kind: Int[Array, ""]
    reflectance: Float[Array, "3"]
    alpha: Float[Array, "2"]
    eta: Float[Array, "3"]
    k: Float[Array, "3"]
    transmittance: Float[Array, "3"] | None = None
    kinds: tuple[int, ...] | None = eqx.field(static=True, default=None)

    @property
    def T(self) -> Float[Array, "3"]:
        return jnp.zeros_like(self.reflectance) if self.transmittance is None else self.transmittance


def params_from_table(materials: Materials, material_id: Int[Array, ""],
                      reflectance_override: Float[Array, "3"] | None = None,
                      transmittance_override: Float[Array, "3"] | None = None) -> BSDFParams:
    """Row ``material_id`` of the material table. ``reflectance_override`` and
    ``transmittance_override`` (e.g. texture lookups) replace the table's values. An id of −1 (a
    miss) reads the last row: mask the result. The transmittance is carried only when the table has
    a transmissive material (`Materials.transmissive`)."""
    i = material_id
    R = materials.reflectance[i] if reflectance_override is None else jnp.asarray(reflectance_override)
    T = None
    if materials.transmissive:
        T = materials.transmittance[i] if transmittance_override is None else jnp.asarray(transmittance_override)
    return BSDFParams(kind=jnp.asarray(materials.kind[i], jnp.int32), reflectance=R,
                      alpha=materials.alpha[i], eta=materials.eta[i], k=materials.k[i], transmittance=T,
                      kinds=materials.kinds)


def _upper(wo: Float[Array, "3"]):
    """The two-sided mirror: multiply z by sign = −1 when wo_z < 0, else +1."""
    sign = jnp.where(wo[2] < 0, -1.0, 1.0).astype(wo.dtype)
    return jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), sign])


def _switch(params, branches, transmission, *like):
    """The branch of ``params.kind`` among ``branches`` (indexed by kind: DIFFUSE, CONDUCTOR,
    COATED_DIFFUSE, DIELECTRIC, then `transmission` for DIFFUSE_TRANSMISSION when the parameters
    carry a transmittance), with every branch's outputs in one float dtype (that of ``like``'s
    arrays and the parameters promoted): under jax_enable_x64 float32 scene parameters meet
    float64 directions, and the branches would otherwise disagree (a no-op in float32).

    Vmapped, a switch evaluates every branch it has, so only the kinds the parameters can take
    (``params.kinds``) get one, and a single kind is called without a switch. Unknown kinds take
    DIELECTRIC's branch (black) where ``kinds`` is None."""
    if params.transmittance is not None:
        branches = [*branches, transmission]
    dtype = jnp.result_type(*like)
    cast = lambda fn: (lambda: jax.tree_util.tree_map(lambda x: x.astype(dtype), fn()))  # noqa: E731
    kinds = range(len(branches)) if params.kinds is None else [k for k in params.kinds if k < len(branches)]
    kinds = list(kinds) or [DIELECTRIC]
    if len(kinds) == 1:
        return cast(branches[kinds[0]])()
    if params.kinds is None:
        known = (params.kind >= DIFFUSE) & (params.kind < len(branches))
        index = jnp.where(known, params.kind, DIELECTRIC)
    else:   # the position of kind in kinds (every kind of the table is listed: `Materials.kinds`)
        index = sum(jnp.where(params.kind == k, j, 0) for j, k in enumerate(kinds) if j)
    return jax.lax.switch(jnp.asarray(index, jnp.int32), [cast(branches[k]) for k in kinds])


def f(params: BSDFParams, wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, "3"]:
    """BSDF value f(wo, wi), sr⁻¹, RGB, without the cosine."""
    m = _upper(wo)
    wo, wi = wo * m, wi * m
    p = params
    zero = jnp.zeros_like(p.reflectance)
    branches = [
        lambda: diffuse_f(p.reflectance, wo, wi),                                  # DIFFUSE
        lambda: conductor_f(p.alpha, p.eta, p.k, wo, wi),                          # CONDUCTOR
        lambda: coated_f(p.reflectance, p.alpha, p.eta[0], wo, wi),                # COATED_DIFFUSE
        lambda: zero,                                                              # DIELECTRIC
    ]
    return _switch(p, branches, lambda: transmission_f(p.reflectance, p.T, wo, wi), wo, wi, p.reflectance)


def pdf(params: BSDFParams, wo: Float[Array, "3"], wi: Float[Array, "3"]) -> Float[Array, ""]:
    """Solid-angle density of `sample` at wi, sr⁻¹."""
    m = _upper(wo)
    wo, wi = wo * m, wi * m
    p = params
    zero = jnp.zeros_like(wo[2])
    branches = [
        lambda: diffuse_pdf(wo, wi),
        lambda: conductor_pdf(p.alpha, wo, wi),
        lambda: coated_pdf(p.reflectance, p.alpha, p.eta[0], wo, wi),
        lambda: zero,
    ]
    return _switch(p, branches, lambda: transmission_pdf(p.reflectance, p.T, wo, wi), wo, wi, p.reflectance)


def sample(params: BSDFParams, wo: Float[Array, "3"], u: Float[Array, "3"]):
    """Draw wi for wo from u ∈ [0, 1)³ → (wi (3,), pdf (), f (3,)).

    u₀ chooses the lobe (coated diffuse, diffuse transmission), u₁, u₂ the direction. Diffuse:
    cosine-weighted; conductor: GGX visible normals; coated: the p_spec mixture of the two;
    dielectric: pdf 0; diffuse transmission: a cosine-weighted direction on the side u₀ picks.
    """
    m = _upper(wo)
    wo = wo * m
    p = params
    zero3 = jnp.zeros_like(p.reflectance)

    def dielectric():
        return wo * jnp.array([-1.0, -1.0, 1.0], wo.dtype), jnp.zeros_like(wo[2]), zero3

    branches = [
        lambda: diffuse_sample(p.reflectance, wo, u[1:]),
        lambda: conductor_sample(p.alpha, p.eta, p.k, wo, u[1:]),
        lambda: coated_sample(p.reflectance, p.alpha, p.eta[0], wo, u),
        dielectric,
    ]
    wi, pdf_, f_ = _switch(p, branches, lambda: transmission_sample(p.reflectance, p.T, wo, u), wo, u,
                           p.reflectance)
    ok = pdf_ > 0
    return wi * m, jnp.where(ok, pdf_, 0.0), jnp.where(ok, f_, 0.0)
