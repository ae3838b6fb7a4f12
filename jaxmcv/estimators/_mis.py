"""Multiple importance sampling of a light sample against a BSDF sample (Veach 1997): the weights
and the two strategies' solid-angle pdfs of one direction, for MC and MCV, and which mode a scene
needs (``mis="auto"``, every estimator's default).

"auto" is "power" on a scene with a glossy material (a conductor or a coated diffuse; any scene
whose material kinds are not known statically) and "none" where every material is diffuse (or
dielectric, which takes no direct light): light sampling alone gives a glossy lobe's rare in-lobe
sample a huge weight, and BSDF sampling is what bounds it (issue 30; benchmarks/RESULTS.md, "Issue
30: reading of the later 2026-12-25 runs"), while on a diffuse scene the BSDF ray only costs. The
choice reads the static kinds of `scene.materials`, so it is made when a program is traced, never
per sample."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import bsdf as _bsdf
from ..model import COATED_DIFFUSE, CONDUCTOR

MIS_MODES = ("auto", "none", "balance", "power")
GLOSSY_KINDS = (CONDUCTOR, COATED_DIFFUSE)


def resolve_mis(mode: str, scene) -> str:
    """The MIS mode a render of `scene` uses: `mode` itself, or for "auto" "power" where the scene
    has a glossy material kind (`GLOSSY_KINDS`, or unknown kinds) and "none" otherwise (module doc)."""
    if mode != "auto":
        return mode
    kinds = scene.materials.kinds
    return "power" if kinds is None or any(k in GLOSSY_KINDS for k in kinds) else "none"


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
