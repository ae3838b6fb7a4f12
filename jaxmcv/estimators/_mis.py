"""Multiple importance sampling of a light sample against a BSDF sample (Veach 1997): the weights
and the two strategies' solid-angle pdfs of one direction, for MC and MCV."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import bsdf as _bsdf

MIS_MODES = ("none", "balance", "power")


def mis_weight(p_a, p_b, mode: str):
    """Weight of strategy a against b (both pdfs w.r.t. solid angle); 1 where p_b = 0 < p_a, 0
    where p_a = 0. Written as 1 / (1 + r^k), r = p_b / p_a, so that no pdf's square overflows
    (the power heuristic of two densities above 1.8e19 was inf / inf in float32)."""
    pos = p_a > 0
    r = jnp.where(pos, p_b / jnp.where(pos, p_a, 1.0), 0.0)
    if mode != "balance":
        r = r * r
    return jnp.where(pos, 1.0 / (1.0 + r), 0.0)


def bsdf_pdf_towards(surf, wi):
    """The BSDF sampling pdf (solid angle) of direction wi (N, 3) at each primary hit (N,)."""

    def one(params, ns, wo, w):
        fr = _bsdf.frame(ns)
        return _bsdf.pdf(params, _bsdf.to_local(fr, wo), _bsdf.to_local(fr, w))

    return jax.vmap(one)(surf.params, surf.ns, surf.wo, wi)


def light_pdf_at_hit(scene, bs, pmf_hit):
    """The light strategy's pdf (solid angle) of a BSDF sample's direction (N,): the selection pmf
    of the light it hit (N,) times the density with which the point sampler picks that direction
    (`BSDFSample.pdf_light`: by solid angle or by area, as the light sample was drawn); 0 where it
    hit no light."""
    return jnp.where(bs.light >= 0, pmf_hit * bs.pdf_light, 0.0)
