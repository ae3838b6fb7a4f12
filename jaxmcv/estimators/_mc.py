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

from ..geometry import choose
from ..integrand import (blocked_by, bsdf_contribution, extra_sample, light_contribution, light_sample, primary,
                         raster_positions, without)
from ..lights._select import SELECTORS, select, selection_pmf
from ..sampling import LIGHT_CHOICE, SAMPLERS, one_minus_epsilon
from ._base import Estimator
from ._mis import MIS_MODES, bsdf_pdf_towards, light_pdf_at_hit, mis_weight, resolve_mis
from ._moments import moments_init, moments_update
from ._registry import register

def pixel_moments_init(P: int, D: int = 3, dtype=None):
    """Empty `Moments` of D-vectors for P pixels (leading axis P)."""
    return jax.vmap(lambda _: moments_init(D, dtype))(jnp.arange(P))


def pixel_moments_update(m, values, valid):
    """m (P,) with values (P*S, D) added, valid (S,) marking the samples that count."""
    P, S = m.n.shape[0], valid.shape[0]
    return jax.vmap(moments_update, in_axes=(0, 0, None))(m, values.reshape(P, S, -1), valid)


class MC(Estimator):
    """Plain MC with light selection `light_sampler` ("uniform", "power" or "tree").

    sampler: "stratified" (default) or "independent" (jaxmcv.sampling); with "stratified" the
    variance estimate is conservative (`jaxmcv.Replicates` gives an unbiased one). mis: "auto" (default:
    "power" on a scene with glossy materials, else "none"; `_mis.resolve_mis`), "none" (light
    sampling only, as in Salaün et al. and the paper), "balance" or "power".
    """

    light_sampler: str = eqx.field(static=True, default="power")
    sampler: str = eqx.field(static=True, default="stratified")
    mis: str = eqx.field(static=True, default="auto")

    def __check_init__(self):
        if self.light_sampler not in SELECTORS:
            raise ValueError(f"light_sampler={self.light_sampler!r}; expected one of {', '.join(SELECTORS)}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler={self.sampler!r}; expected one of {', '.join(SAMPLERS)}")
        if self.mis not in MIS_MODES:
            raise ValueError(f"mis={self.mis!r}; expected one of {', '.join(MIS_MODES)}")

    def sample_values(self, scene, pixels, u):
        """Per-sample estimates (P*S, 3) of the pixel radiance, pixels (P,), u (P, S, DIM).

        With `scene.extra_lights`, u[LIGHT_CHOICE] < p_extra picks one of them uniformly, and the
        rest of its range (rescaled to [0, 1)) the area light, as before."""
        P, S, D = u.shape
        mis = resolve_mis(self.mis, scene)
        u = u.reshape(P * S, D)
        pix = jnp.repeat(pixels, S)
        surf = primary(scene, raster_positions(pix, u, scene.resolution[0]))
        ex = scene.extra_lights
        uc = u[:, LIGHT_CHOICE]
        p_area = jnp.ones_like(uc)
        if ex is not None:
            pe = ex.p_extra
            extra = uc < pe
            k = jnp.clip(jnp.floor(uc / pe * ex.count).astype(jnp.int32), 0, ex.count - 1)
            xs, ray = extra_sample(scene, surf, k, u)
            pmf_x = pe / ex.count
            uc = jnp.clip((uc - pe) / jnp.where(pe < 1, 1 - pe, 1.0), 0.0, one_minus_epsilon(uc.dtype))
            p_area = p_area * (1 - pe)
        value = surf.Le
        if scene.num_lights > 0:
            sel = jax.vmap(lambda p, n, uc: select(scene, self.light_sampler, p, n, uc))
            light, pmf = sel(surf.p, surf.ns, uc)
            pmf = pmf * p_area
            inv_pmf = jnp.where(pmf > 0, 1.0 / jnp.where(pmf > 0, pmf, 1.0), 0.0)
            if ex is None:
                ls = light_contribution(scene, surf, light, u)
            else:  # one shadow ray per sample: the chosen light's
                ls, a_ray = light_sample(scene, surf, light, u)
                inv_pmf = jnp.where(extra, 0.0, inv_pmf)
                ray = choose(extra, ray, a_ray)
        if ex is not None:
            blocked = blocked_by(scene, ray)
            xs = without(xs, blocked)
            if scene.num_lights > 0:
                ls = without(ls, blocked)
        if mis == "none":
            if scene.num_lights > 0:
                value = value + ls.F * inv_pmf[:, None]
            if ex is not None:
                value = value + jnp.where(extra[:, None], xs.F / pmf_x, 0.0)
            return value
        bs = bsdf_contribution(scene, surf, u)
        if scene.num_lights > 0:
            w_light = mis_weight(pmf * ls.pdf_w, bsdf_pdf_towards(surf, ls.wi), mis)
            lc = jnp.maximum(bs.light, 0)
            pmf_hit = jax.vmap(lambda p, n, l: selection_pmf(scene, self.light_sampler, p, n, l))(surf.p, surf.ns, lc)
            w_bsdf = mis_weight(bs.pdf_bsdf, light_pdf_at_hit(scene, bs, pmf_hit * p_area), mis)
            value = value + ls.F * (inv_pmf * w_light)[:, None] + bs.F * w_bsdf[:, None]
        if ex is not None:
            # a delta light (pdf_w 0) takes weight 1; the infinite light is weighed against BSDF sampling
            w_x = jnp.where(xs.pdf_w > 0, mis_weight(pmf_x * xs.pdf_w, bsdf_pdf_towards(surf, xs.wi), mis), 1.0)
            value = value + jnp.where(extra[:, None], xs.F * (w_x / pmf_x)[:, None], 0.0)
            if bs.F_env is not None:
                value = value + bs.F_env * mis_weight(bs.pdf_bsdf_env, pmf_x * bs.pdf_env, mis)[:, None]
        return value

    def init(self, scene, pixels):
        """State: the `Moments` of each pixel's sample values (P,)."""
        return pixel_moments_init(pixels.shape[0])

    def accumulate(self, scene, state, pixels, batch):
        return pixel_moments_update(state, self.sample_values(scene, pixels, batch.u), batch.valid)

    def finalize(self, scene, state, pixels):
        return state.mean, jax.vmap(type(state).variance_of_mean)(state), {}


register("mc", help="plain Monte Carlo (default)", takes=("light_sampler", "sampler", "mis"),
         build=lambda a: MC(light_sampler=a.light_sampler, sampler=a.sampler, mis=a.mis))
