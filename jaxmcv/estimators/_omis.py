"""Optimal multiple importance sampling (Kondapaneni et al. 2019) in its control-variate form: the
paper's Fig. 10 and 11 comparator (issue 32).

Each primary sample draws one light sample X_L (a light chosen by ``light_sampler``, a point on it)
and one BSDF sample X_B at the same shading point x: equal samples per technique, c_L = c_B = ½.
With the one-sample mixture p_mix = ½ p_L + ½ p_B V (V: the light point is the BSDF ray's first
hit), the balance heuristic is the plain mean of z = ½ (y(X_L) + y(X_B)), y = f / p_mix. Optimal
MIS adds the techniques' densities as control variates, whose integrals are known:

    g_t(X) = p_t(X) / p_mix(X),   E[½ (g_t(X_L) + g_t(X_B))] = ∫ p_t = 1,

and takes ⟨F⟩ = mean(z) − βᵀ mean(ψ), ψ = ½ (g(X_L) + g(X_B)) − 1, with β the variance-optimal
coefficients Cov(ψ)⁻¹ Cov(ψ, z) of each pixel and colour channel (KVG19's optimal weights solve
the same normal equations; their direct estimator is this one). Σ_t c_t g_t = 1, so one technique
is left out: ``techniques="light+bsdf"`` keeps g_L, the light strategy as a whole (T = 1 feature);
``"per-light"`` splits it into one technique per light l (choose l, then a point on it; c_l =
½ p_sel(l | x)), g_l = p_l / p_mix, one feature per light (Fig. 10's per-light form; scenes with
at most `MAX_PER_LIGHT` lights). β = 0 is the balance heuristic exactly.

The known means need each technique's density wherever it can produce a sample, not only where f
> 0: the light sample's `LightSample.pdf_sampled` (kept on an emitter's back, below the horizon,
when occluded) and, for a BSDF ray that reaches a light first, `pdf_from` of that light (the light
technique's density of that point); a BSDF ray that reaches no light is a null sample (z, g = 0),
and a light sample that fails (no density, e.g. a shading point in its emitter's plane) counts as a
null sample of the light technique with g_t = 1 / c_t, so that E[ψ] = 0 still holds exactly.

Which fits are made (``min_hits``, default `MIN_HITS` = 16). g_t's known mean rests on the rare
BSDF samples that reach technique t's lights: on the light samples alone g_L ≈ 2 p_L / (p_L + p_B),
and for a diffuse receiver under a constant emitter z is then exactly proportional to ψ (f ∝ p_B),
so a fit that saw no such BSDF sample explains the whole pixel away (seen: estimate 0 where the
truth is 7e-4). A feature is therefore fitted only from a half in which at least ``min_hits`` BSDF
samples reached its lights; the others keep β_t = 0 (the choice reads the fitting half only, so
cross-fitting stays unbiased). Small lights seen from diffuse or rough surfaces rarely pass: there
the estimate is the balance heuristic (benchmarks/RESULTS.md, "Issue 32: reading of the splitting
and optimal-MIS runs").

Bias: ``cross_fit=True`` (default) splits a pixel's samples into two halves by the parity of their
stream index and corrects each half with the other half's β: unbiased, as the halves are
independent (with the stratified sampler, the default, two independently scrambled streams:
``replicates`` 2, as `RMC`'s).
``cross_fit=False`` fits and evaluates on the same samples (KVG19's form; O(1/n) bias). The variance
estimate is each half's residual variance z − βᵀψ at the β it was corrected with; a half with fewer
than T + 2 samples uses β = 0. stats: ``fits_used`` (H, W), how many of the pixel's two halves (0–2)
were corrected with nonzero coefficients (the same-sample form: 2 or 0). Area lights only: a point, spot, distant or infinite light is refused
(`check`), and so is a scene with no area light.

Two light-selection techniques (Fig. 11): ``techniques="A+B"``, A before B in `SELECTORS` order
("uniform+power", "uniform+tree", "power+tree"; `SELECTOR_PAIRS`). Each primary sample takes one
light sample by each: selector A from u[LIGHT_CHOICE] with its point from u[LIGHT_POS], selector B
from u[BSDF_LOBE] with its point from u[BSDF_DIR]. No new dimension: these two are the BSDF
sample's, free here because this technique set takes no BSDF sample (light sampling only, as in
Fig. 11 (c) and ``MC(mis="none")``; both samplers stratify them as they do the first pair). Any
two of the three selectors make a pair, rather than the one "uniform+tree" pairing: the code is
the same, and "uniform+power" is the non-spatial analogue of the paper's Uniform + Trained. The
tree stands in for pbrt's grid-trained selection, which jaxmcv does not have: it too is spatial,
good where its importance follows the unoccluded contribution and blind to shadows. Both share
the point sampler, so the point density p(y | l, x) is common to both techniques and cancels
from every ratio: with m(l) = ½ (p_A(l | x) + p_B(l | x)), y = F̂(x, l, y) / m(l), the balance
heuristic is mean(z), z = ½ (y(X_A) + y(X_B)), and the one feature is g_A(l) = p_A(l | x) / m(l)
(T = 1; g_B = 2 − g_A; E[½ (g_A(X_A) + g_A(X_B))] = Σ_l (p_A + p_B) p_A / (2m) = 1), a function of
the two light choices only. A selection that draws no light (pmf 0) is a null sample with g_A =
1 / c_A = 2 for A's and 0 for B's, as above. β = 0 is the balance heuristic of the two selectors;
where A is exact (F̂ / p_A ≡ F) z = F (1 + ψ) and β = F leaves F itself. Every sample draws a light
by each selector, so every sample informs g_A's known mean and the light+bsdf fits' rare-sample
problem is absent here; ``min_hits`` guards the other small-sample risk: a half's β is fitted only
where at least that many of its samples had a light sample that contributed (an unoccluded F̂ >
0), so that a pixel lit by a handful of samples keeps the balance heuristic rather than a β fitted
to them. Two light samples and two shadow rays per primary sample; ``light_sampler`` does not
apply (refused unless left at its default).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import RenderError
from ..integrand import blocked_by, bsdf_contribution, light_sample, primary, raster_positions, without
from ..lights._select import SELECTORS, select, selection_pmf
from ..sampling import BSDF_DIR, BSDF_LOBE, LIGHT_CHOICE, LIGHT_POS, SAMPLERS
from ._base import Estimator
from ._mis import bsdf_pdf_towards, light_pdf_at_hit
from ._moments import moments_init, moments_merge, moments_update
from ._registry import option, register, value
from ._regression import _cho_solve, _cholesky, _safe_div

SELECTOR_PAIRS = tuple(f"{a}+{b}" for i, a in enumerate(SELECTORS) for b in SELECTORS[i + 1:])
"""The two-selector technique sets (module doc): "uniform+power", "uniform+tree", "power+tree"."""
TECHNIQUES = ("light+bsdf", "per-light") + SELECTOR_PAIRS
MAX_PER_LIGHT = 16
"""The most lights ``techniques="per-light"`` takes (one feature, and one row of each pixel's
normal equations, per light)."""
MIN_HITS = 16
"""A half's β is used only where at least this many of its BSDF samples reached a light (module doc)."""
_RIDGE = 1e-6   # relative to the mean diagonal of Cov(ψ): keeps a pixel's tiny system positive definite


def _features(T: int, light, g):
    """(N, T): g (N,) in column `light` (per light, T > 1) or in the one column (T = 1)."""
    if T == 1:
        return g[:, None]
    return jax.nn.one_hot(light, T, dtype=g.dtype) * g[:, None]


def _beta(m, T: int, min_hits: int):
    """β (T, 3): Cov(ψ)⁻¹ Cov(ψ, z) from a half's `Moments` m of (z rgb, ψ (T), hits (T)), over the
    features whose technique's points at least ``min_hits`` of the half's BSDF samples reached (module
    doc; the others get 0); all 0 where the half has fewer than T + 2 samples or the system is not
    finite."""
    S = m.M2
    A, b = S[3:3 + T, 3:3 + T], S[3:3 + T, :3]
    use = m.n * m.mean[3 + T:] >= min_hits - 0.5                            # (T,)
    if T == 1:
        beta = _safe_div(b, A[0, 0])
    else:
        pair = use[:, None] & use[None, :]
        A = jnp.where(pair, A, 0.0)
        s = jnp.trace(A) / jnp.maximum(jnp.sum(use), 1)
        s = jnp.where((s > 0) & jnp.isfinite(s), s, 1.0)
        A = A + jnp.diag(jnp.where(use, _RIDGE * s, 1.0))                   # a left-out feature: β 0
        L = _cholesky(A)
        beta = jax.vmap(lambda bc: _cho_solve(L, bc), in_axes=1, out_axes=1)(jnp.where(use[:, None], b, 0.0))
    beta = jnp.where(use[:, None], beta, 0.0)
    ok = (m.n >= T + 2) & jnp.all(jnp.isfinite(beta))
    return jnp.where(ok, beta, 0.0)


def _corrected(m, beta):
    """(estimate (3,), its variance (3,)) of one half (`Moments` m) corrected with β (T, 3): the mean
    of z − βᵀψ and that residual's variance of the mean, from m's moments."""
    T = beta.shape[0]
    S, mean = m.M2[:3 + T, :3 + T], m.mean[:3 + T]
    est = mean[:3] - beta.T @ mean[3:]
    r2 = jnp.diagonal(S[:3, :3]) - 2 * jnp.sum(beta * S[3:, :3], axis=0) + jnp.einsum("tc,ts,sc->c", beta, S[3:, 3:], beta)
    var = _safe_div(jnp.maximum(r2, 0.0), (m.n - 1) * m.n) * (m.n > 1)
    return est, var


class OptimalMIS(Estimator):
    """Light sampling and BSDF sampling combined with per-pixel optimal MIS weights (module doc).

    techniques: "light+bsdf" (the light strategy against the BSDF, default), "per-light" (one
    technique per light; at most `MAX_PER_LIGHT` lights) or two light selectors "A+B" (one of
    `SELECTOR_PAIRS`, e.g. "uniform+tree": one light sample by each, no BSDF sample; module doc).
    light_sampler: how the light sample picks its light ("uniform", "power" (default) or "tree";
    not with "A+B", which names its selectors). sampler: "stratified" (default) or "independent".
    cross_fit: each half of a pixel's samples corrected by the other half's coefficients (default;
    unbiased) or by its own (KVG19). min_hits: the BSDF samples reaching a technique's lights
    (with "A+B": the samples with a contributing light sample) a half needs before its coefficient
    is fitted (module doc).
    """

    techniques: str = eqx.field(static=True, default="light+bsdf")
    light_sampler: str = eqx.field(static=True, default="power")
    sampler: str = eqx.field(static=True, default="stratified")
    cross_fit: bool = eqx.field(static=True, default=True)
    min_hits: int = eqx.field(static=True, default=MIN_HITS)

    def __check_init__(self):
        if self.techniques not in TECHNIQUES:
            raise ValueError(f"OptimalMIS: techniques={self.techniques!r}; expected one of {', '.join(TECHNIQUES)}"
                             + _technique_hint(self.techniques))
        if self.light_sampler not in SELECTORS:
            raise ValueError(f"OptimalMIS: light_sampler={self.light_sampler!r}; expected one of {', '.join(SELECTORS)}")
        if self.pair is not None and self.light_sampler != "power":
            raise ValueError(f"OptimalMIS: light_sampler={self.light_sampler!r} does not apply to "
                             f"techniques={self.techniques!r}, which names the two selectors it combines")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"OptimalMIS: sampler={self.sampler!r}; expected one of {', '.join(SAMPLERS)}")
        if not isinstance(self.cross_fit, (bool, np.bool_)):
            raise ValueError(f"OptimalMIS: cross_fit={self.cross_fit!r}; expected True or False")
        if isinstance(self.min_hits, bool) or not isinstance(self.min_hits, (int, np.integer)) or self.min_hits < 0:
            raise ValueError(f"OptimalMIS: min_hits={self.min_hits!r}; expected an integer >= 0")

    @property
    def pair(self) -> tuple[str, str] | None:
        """The two selectors (A, B) of a technique set "A+B"; None for "light+bsdf" and "per-light"."""
        return tuple(self.techniques.split("+")) if self.techniques in SELECTOR_PAIRS else None

    @property
    def replicates(self) -> int:
        """The cross-fit's halves as two independent streams with the stratified sampler (module doc)."""
        return 2 if self.cross_fit and self.sampler == "stratified" else 1

    def check(self, scene) -> None:
        source = scene.info.source
        what, mis = ("two light selections", "none") if self.pair else ("light and BSDF sampling", "balance")
        if scene.extra_lights is not None:
            raise RenderError(f"{source}: OptimalMIS combines {what} of area lights only; this scene has point, spot, "
                              f"distant or infinite lights (render it with MC(mis={mis!r}))")
        if scene.num_lights == 0:
            raise RenderError(f"{source}: OptimalMIS combines {what} of area lights; this scene has none")
        if self.techniques == "per-light" and scene.num_lights > MAX_PER_LIGHT:
            raise RenderError(f"{source}: OptimalMIS(techniques='per-light') takes at most {MAX_PER_LIGHT} lights "
                              f"(one feature per light); this scene has {scene.num_lights}: use techniques='light+bsdf'")

    def num_features(self, scene) -> int:
        return scene.num_lights if self.techniques == "per-light" else 1

    def sample_values(self, scene, pixels, u):
        """(z (P·S, 3), ψ (P·S, T), hits (P·S, T)): each primary sample's balance-heuristic value, its
        centred features, and which technique's points its BSDF sample reached (with "A+B": whether
        a light sample contributed; module doc)."""
        P, S, D = u.shape
        T = self.num_features(scene)
        u = u.reshape(P * S, D)
        surf = primary(scene, raster_positions(jnp.repeat(pixels, S), u, scene.resolution[0]))
        if self.pair is not None:
            return self._pair_values(scene, surf, u)
        light, pmf = jax.vmap(lambda p, n, uc: select(scene, self.light_sampler, p, n, uc))(
            surf.p, surf.ns, u[:, LIGHT_CHOICE])
        ls, ray = light_sample(scene, surf, light, u)
        blocked = blocked_by(scene, ray)
        ls = without(ls, blocked)
        bs = bsdf_contribution(scene, surf, u)
        # the light sample: p_L = p_sel p_l(ω), p_B V (0 where its shadow ray is blocked)
        per_light = T > 1
        c_L = 0.5 * pmf if per_light else 0.5                    # the share of its technique
        drawn = surf.valid & (ls.pdf_sampled > 0) & (pmf > 0)
        p_own = ls.pdf_sampled if per_light else pmf * ls.pdf_sampled   # its technique's density
        pB = jnp.where(blocked, 0.0, bsdf_pdf_towards(surf, ls.wi))
        mix = 0.5 * (pmf * ls.pdf_sampled + pB)
        inv = jnp.where(drawn, 1.0 / jnp.where(drawn, mix, 1.0), 0.0)
        y_L = ls.F * (ls.pdf_sampled * inv)[:, None]
        g_L = jnp.where(drawn, p_own * inv, jnp.where(surf.valid, 1.0 / c_L, 0.0))   # failed: 1 / c_t
        # the BSDF sample: a light reached first (V = 1) has the light technique's density there
        lc = jnp.maximum(bs.light, 0)
        pmf_hit = jax.vmap(lambda p, n, l: selection_pmf(scene, self.light_sampler, p, n, l))(surf.p, surf.ns, lc)
        hit = (bs.light >= 0) & (bs.pdf_bsdf > 0)
        pL_B = light_pdf_at_hit(scene, bs, pmf_hit)              # 0 where no light was hit
        mix_B = 0.5 * (pL_B + bs.pdf_bsdf)
        inv_B = jnp.where(hit, 1.0 / jnp.where(hit, mix_B, 1.0), 0.0)
        y_B = bs.F * (bs.pdf_bsdf * inv_B)[:, None]
        g_B = (bs.pdf_light if per_light else pL_B) * inv_B
        z = surf.Le + 0.5 * (y_L + y_B)
        psi = 0.5 * (_features(T, light, g_L) + _features(T, lc, g_B)) - 1.0
        return z, jnp.where(surf.valid[:, None], psi, 0.0), _features(T, lc, hit.astype(z.dtype))

    def _pair_values(self, scene, surf, u):
        """`sample_values` of a selector pair "A+B" (module doc): (z, ψ (N, 1), hits (N, 1))."""
        a, b = self.pair
        # B's light sample reads the BSDF sample's dimensions, which this technique set leaves free
        u_b = u.at[:, LIGHT_CHOICE].set(u[:, BSDF_LOBE]).at[:, LIGHT_POS].set(u[:, BSDF_DIR])

        def pmfs(uc, own, other):
            light, p_own = jax.vmap(lambda p, n, c: select(scene, own, p, n, c))(surf.p, surf.ns, uc)
            p_other = jax.vmap(lambda p, n, l: selection_pmf(scene, other, p, n, l))(surf.p, surf.ns, light)
            return light, p_own, p_other

        l_a, pa_a, pb_a = pmfs(u[:, LIGHT_CHOICE], a, b)
        l_b, pb_b, pa_b = pmfs(u_b[:, LIGHT_CHOICE], b, a)
        (ls_a, ray_a), (ls_b, ray_b) = light_sample(scene, surf, l_a, u), light_sample(scene, surf, l_b, u_b)
        blocked = blocked_by(scene, jax.tree.map(lambda x, y: jnp.concatenate([x, y]), ray_a, ray_b))
        N = u.shape[0]
        F_a, F_b = without(ls_a, blocked[:N]).F, without(ls_b, blocked[N:]).F
        drawn_a, drawn_b = surf.valid & (pa_a > 0), surf.valid & (pb_b > 0)
        m_a, m_b = 0.5 * (pa_a + pb_a), 0.5 * (pa_b + pb_b)
        inv_a = jnp.where(drawn_a, 1.0 / jnp.where(drawn_a, m_a, 1.0), 0.0)
        inv_b = jnp.where(drawn_b, 1.0 / jnp.where(drawn_b, m_b, 1.0), 0.0)
        z = surf.Le + 0.5 * (F_a * inv_a[:, None] + F_b * inv_b[:, None])
        g_a = jnp.where(drawn_a, pa_a * inv_a, 2.0) + pa_b * inv_b    # A's null sample: 1 / c_A; B's: 0
        psi = jnp.where(surf.valid, 0.5 * g_a - 1.0, 0.0)
        hit = jnp.any(F_a > 0, axis=-1) | jnp.any(F_b > 0, axis=-1)
        return z, psi[:, None], hit.astype(z.dtype)[:, None]

    def init(self, scene, pixels):
        """State: two `Moments` per pixel (P, 2), one per half (parity of the stream index), of the
        3 + 2T channels (z rgb, ψ, hits)."""
        T = self.num_features(scene)
        one = lambda _: moments_init(3 + 2 * T)  # noqa: E731
        return jax.vmap(lambda _: jax.vmap(one)(jnp.arange(2)))(pixels)

    def accumulate(self, scene, state, pixels, batch):
        z, psi, hit = self.sample_values(scene, pixels, batch.u)
        P, S = pixels.shape[0], batch.valid.shape[0]
        x = jnp.concatenate([z, psi, hit], axis=1).reshape(P, S, -1)
        half = batch.index % 2
        masks = jnp.stack([batch.valid & (half == 0), batch.valid & (half == 1)])     # (2, S)
        return jax.vmap(lambda m, xs: jax.vmap(moments_update, in_axes=(0, None, 0))(m, xs, masks))(state, x)

    def finalize(self, scene, state, pixels):
        T = self.num_features(scene)

        def pixel(m):
            h0, h1 = jax.tree.map(lambda a: a[0], m), jax.tree.map(lambda a: a[1], m)
            def used(beta):
                return jnp.any(beta != 0).astype(jnp.int32)

            if not self.cross_fit:
                both = moments_merge(h0, h1)
                beta = _beta(both, T, self.min_hits)
                est, var = _corrected(both, beta)
                # the same-sample fit spends T degrees of freedom of the residual
                n = both.n
                return est, var * _safe_div(n - 1, jnp.maximum(n - 1 - T, 1.0)), 2 * used(beta)
            b0, b1 = _beta(h1, T, self.min_hits), _beta(h0, T, self.min_hits)
            e0, v0 = _corrected(h0, b0)
            e1, v1 = _corrected(h1, b1)
            n = h0.n + h1.n
            w0, w1 = _safe_div(h0.n, n), _safe_div(h1.n, n)
            return w0 * e0 + w1 * e1, w0 * w0 * v0 + w1 * w1 * v1, used(b0) + used(b1)

        rgb, var, fits = jax.vmap(pixel)(state)
        return rgb, var, {"fits_used": fits}


def _technique_hint(t: str) -> str:
    """A hint for a technique set that is not one of `TECHNIQUES` but names selectors or the BSDF."""
    parts = t.split("+") if isinstance(t, str) else []
    if len(parts) == 2 and all(x in SELECTORS for x in parts):
        if parts[0] == parts[1]:
            return f" (one selector twice is one technique: MC(light_sampler={parts[0]!r}, mis='none'))"
        return f" (write the pair in this order: {'+'.join(sorted(parts, key=SELECTORS.index))!r})"
    if "bsdf" in parts and len(parts) == 2 and any(x in SELECTORS for x in parts):
        sel = next(x for x in parts if x in SELECTORS)
        return f" (BSDF sampling against one selector is techniques='light+bsdf', light_sampler={sel!r})"
    if "bsdf" in parts:
        return " (BSDF sampling combines with one light strategy only: techniques='light+bsdf' or 'per-light')"
    return ""


def _from_args(a):
    return OptimalMIS(techniques=a.techniques, light_sampler=a.light_sampler, sampler=a.sampler,
                      cross_fit=bool(value(a, "cross_fit")))


option("techniques", choices=TECHNIQUES, default="light+bsdf",
       help="the techniques whose weights are optimised: the light strategy against the BSDF (default), one "
            f"technique per light (at most {MAX_PER_LIGHT} lights), or two light selectors, one light sample by "
            "each and no BSDF sample (uniform+power, uniform+tree, power+tree; not with --light-sampler)")
register("omis", help="optimal MIS of light and BSDF sampling, or of two light selectors (Kondapaneni et al. 2019)",
         build=_from_args, defaults={"cross_fit": True}, takes=("techniques", "light_sampler", "sampler", "cross_fit"))
