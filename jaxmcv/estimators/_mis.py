"""Multiple importance sampling of a light sample against a BSDF sample (Veach 1997): the weights
and the two strategies' solid-angle pdfs of one direction, for MC and MCV."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import bsdf as _bsdf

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
