"""Plain Monte Carlo (Eq. 23): pick a light with pmf p(l | x), a point on it, average F̂ / p.

Optionally combined with BSDF sampling by multiple importance sampling (Veach 1997): the balance
heuristic w_a = p_a / (p_a + p_b) or the power heuristic w_a = p_a² / (p_a² + p_b²), with both
pdfs in solid angle at the same direction. One light sample and, with MIS, one BSDF sample per
primary sample; the two are weighted so that the estimate stays unbiased (weights sum to 1 for
every direction both strategies can produce).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import bsdf as _bsdf
from ..integrand import bsdf_contribution, light_contribution, primary, raster_positions
from ..lights._select import SELECTORS, select, selection_pmf
from ..sampling import LIGHT_CHOICE, SAMPLERS

MIS_MODES = ("none", "balance", "power")


def mis_weight(p_a, p_b, mode: str):
    """Weight of strategy a against b (both pdfs w.r.t. solid angle); 1 where p_b = 0."""
    if mode == "balance":
        a, b = p_a, p_b
    else:
        a, b = p_a * p_a, p_b * p_b
    return jnp.where(a + b > 0, a / jnp.where(a + b > 0, a + b, 1.0), 0.0)


def bsdf_pdf_towards(surf, wi):
    """The BSDF sampling pdf (solid angle) of direction wi (N, 3) at each primary hit (N,)."""

    def one(params, ns, wo, w):
        fr = _bsdf.frame(ns)
        return _bsdf.pdf(params, _bsdf.to_local(fr, wo), _bsdf.to_local(fr, w))

    return jax.vmap(one)(surf.params, surf.ns, surf.wo, wi)


def light_pdf_at_hit(scene, bs, pmf_hit):
    """The light strategy's pdf (solid angle) of a BSDF sample's direction (N,): the selection pmf
    of the light it hit (N,) times the area pdf, converted; 0 where it hit no light."""
    lc = jnp.maximum(bs.light, 0)
    p = pmf_hit / scene.lights.area[lc] * bs.dist2 / jnp.maximum(bs.cos_y, 1e-30)
    return jnp.where(bs.light >= 0, p, 0.0)


def pixel_mean_and_variance(values, P: int, S: int):
    """values (P*S, 3) -> the per-pixel mean (P, 3) and the variance of that mean (P, 3)."""
    v = values.reshape(P, S, 3)
    mean = v.mean(axis=1)
    var = jnp.sum((v - mean[:, None]) ** 2, axis=1) / max(S - 1, 1) / S
    return mean, var


class MC(eqx.Module):
    """Plain MC with light selection `light_sampler` ("uniform", "power" or "tree").

    sampler: "independent" (default) or "stratified" (jaxmcv.sampling). mis: "none" (light
    sampling only, as in Salaün et al. and the paper), "balance" or "power".
    """

    light_sampler: str = eqx.field(static=True, default="power")
    sampler: str = eqx.field(static=True, default="independent")
    mis: str = eqx.field(static=True, default="none")

    def __check_init__(self):
        if self.light_sampler not in SELECTORS:
            raise ValueError(f"light_sampler={self.light_sampler!r}; expected one of {', '.join(SELECTORS)}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler={self.sampler!r}; expected one of {', '.join(SAMPLERS)}")
        if self.mis not in MIS_MODES:
            raise ValueError(f"mis={self.mis!r}; expected one of {', '.join(MIS_MODES)}")

    def sample_values(self, scene, pixels, u):
        """Per-sample estimates (P*S, 3) of the pixel radiance, pixels (P,), u (P, S, DIM)."""
        P, S, D = u.shape
        u = u.reshape(P * S, D)
        pix = jnp.repeat(pixels, S)
        surf = primary(scene, raster_positions(pix, u, scene.resolution[0]))
        sel = jax.vmap(lambda p, n, uc: select(scene, self.light_sampler, p, n, uc))
        light, pmf = sel(surf.p, surf.ns, u[:, LIGHT_CHOICE])
        ls = light_contribution(scene, surf, light, u)
        inv_pmf = jnp.where(pmf > 0, 1.0 / jnp.where(pmf > 0, pmf, 1.0), 0.0)
        value = surf.Le + ls.F * inv_pmf[:, None]
        if self.mis == "none":
            return value
        w_light = mis_weight(pmf * ls.pdf_w, bsdf_pdf_towards(surf, ls.wi), self.mis)
        bs = bsdf_contribution(scene, surf, u)
        lc = jnp.maximum(bs.light, 0)
        pmf_hit = jax.vmap(lambda p, n, l: selection_pmf(scene, self.light_sampler, p, n, l))(surf.p, surf.ns, lc)
        w_bsdf = mis_weight(bs.pdf_bsdf, light_pdf_at_hit(scene, bs, pmf_hit), self.mis)
        return surf.Le + ls.F * (inv_pmf * w_light)[:, None] + bs.F * w_bsdf[:, None]

    def estimate(self, scene, pixels, u):
        P, S, _ = u.shape
        mean, var = pixel_mean_and_variance(self.sample_values(scene, pixels, u), P, S)
        return mean, var, {}
