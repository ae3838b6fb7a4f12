"""Adaptive light-tree splitting (Conty Estevez & Kulla 2018, §5; the paper's Fig. 12 comparator).

Plain light-tree MC descends from the root with one uniform and draws ONE light per shading point
x. Where the tree's importance is unreliable at x (x near or inside a node's bounds, a node whose
emitters face x at widely different angles) that single descent is where a rare huge 1/pmf comes
from. Adaptive splitting descends into BOTH children of such a node, so x takes one light from
each of several disjoint subtrees:

    F̂(x) = Le(x) + Σ_{C ∈ cut(x)} F(x, l_C, y_C) / (p(l_C | C, x) p(y_C | l_C)),   l_C ~ p(· | C, x),

where cut(x) is the set of nodes at which the splitting stopped. Every light lies under exactly
one node of the cut (a cut is a partition of the lights), so each term is an unbiased estimate of
that node's lights' contribution and the sum is unbiased for any rule that picks the cut from x
alone.

The rule (`lights._cut.light_cut`, the cut MCV makes at its representative points, here at every
shading point): starting from the root, split the node whose error bound e(C) = I(C) (1 − ρ(C)) is
largest while it exceeds ``threshold`` · Σ_cut I and the cut has fewer than ``max_cut`` nodes. ρ(C)
is the ratio of a lower to an upper bound of the node's geometric factor (distance and both
cosines) over its bounds, so 1 − ρ is how far the node's importance can be from its lights' real
share at x: CEK18's criterion in spirit (split where the importance estimate is unreliable), with
Lightcuts' relative-error bound as its measure rather than CEK18's variance formula. threshold = 1
never splits (one descent from the root: `MC(light_sampler="tree")` sample for sample);
threshold = 0 splits while anything can be split, so with max_cut ≥ N every light takes one sample.

Cost: each shading point evaluates ``max_cut`` light samples and shadow rays (a fixed shape; slots
past the cut's size are masked), one BSDF sample with MIS, and the cut itself (max_cut − 1 splits,
two importance evaluations each). stats["light_samples"] is the mean number of lights actually
drawn per shading point (the cut's size; + 1 where the scene has point, spot, distant or infinite
lights, which take one uniformly chosen sample of their own).

Uniforms: cut slot k descends with u[LIGHT_CHOICE] and samples its light's point with u[LIGHT_POS],
each shifted modulo 1 by a fixed offset of k (a Cranley–Patterson rotation along the R2 sequence):
each slot's uniforms stay exactly uniform (and stratified, with the stratified sampler), slot 0's
are the sample's own, and the slots' samples are not the same point.

MIS (``mis`` other than "none"): one BSDF sample per shading point; a direction that reaches light
l can come from the cut node C(l) holding l (pdf p(l | C(l), x) p_ω) or from the BSDF, and the two
weights (balance or power heuristic) sum to 1 there, so the combination stays unbiased.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..integrand import (blocked_by, bsdf_contribution, extra_sample, light_sample, primary, raster_positions,
                         without)
from ..lights import _tree
from ..lights._cut import cut_slot, light_cut
from ..sampling import LIGHT_CHOICE, LIGHT_POS, SAMPLERS, one_minus_epsilon
from ._base import NONNEGATIVE, Estimator
from ._mc import pixel_moments_init, pixel_moments_update
from ._mis import MIS_MODES, bsdf_pdf_towards, light_pdf_at_hit, mis_weight, resolve_mis
from ._registry import register

# The R2 sequence's generator (the plastic number's powers): slot k's shifts of (u[LIGHT_CHOICE],
# u[LIGHT_POS]) are frac(k · ALPHA), a well spread, never repeating set of offsets.
_PLASTIC = 1.324717957244746
ALPHA = (0.6180339887498949, 1.0 / _PLASTIC, 1.0 / _PLASTIC ** 2)


def slot_offsets(K: int, dtype) -> Float[Array, "K 3"]:
    """The shifts (K, 3) of (u[LIGHT_CHOICE], u[LIGHT_POS]) for cut slots 0..K−1 (slot 0: none)."""
    k = np.arange(K, dtype=np.float64)[:, None]
    return jnp.asarray(np.mod(k * np.asarray(ALPHA)[None, :], 1.0), dtype)


def _shifted(u: Float[Array, "N"], shift: Float[Array, ""]) -> Float[Array, "N"]:
    """u + shift modulo 1, kept below 1 in the float type (a rotation maps uniforms to uniforms)."""
    v = u + shift
    return jnp.clip(v - jnp.floor(v), 0.0, one_minus_epsilon(u.dtype))


def _repeat(tree, K: int):
    """Every array of a per-sample pytree repeated K times along its leading axis (N → N·K)."""
    return jax.tree.map(lambda a: jnp.repeat(a, K, axis=0), tree)


class TreeSplit(Estimator):
    """Light-tree MC with adaptive splitting (module doc): one light from each node of the light cut
    at every shading point.

    threshold: the cut's error threshold relative to its total importance (traced; 0: split while
    possible, 1: never, i.e. plain tree MC). max_cut: the most lights a shading point draws (static,
    ≥ 1; every shading point evaluates this many light samples). sampler: "stratified" (default) or
    "independent". mis: "auto" (power on a scene with glossy materials, else "none"), "none",
    "balance" or "power".
    """

    threshold: Float[Array, ""]
    max_cut: int = eqx.field(static=True)
    sampler: str = eqx.field(static=True)
    mis: str = eqx.field(static=True)

    def __init__(self, threshold=0.02, max_cut: int = 16, sampler: str = "stratified", mis: str = "auto"):
        if isinstance(max_cut, bool) or not isinstance(max_cut, (int, np.integer)) or max_cut < 1:
            raise ValueError(f"TreeSplit: max_cut={max_cut!r}; expected an integer >= 1")
        if sampler not in SAMPLERS:
            raise ValueError(f"TreeSplit: sampler={sampler!r}; expected one of {', '.join(SAMPLERS)}")
        if mis not in MIS_MODES:
            raise ValueError(f"TreeSplit: mis={mis!r}; expected one of {', '.join(MIS_MODES)}")
        ok, what = NONNEGATIVE
        if isinstance(threshold, (bool, str)) or np.ndim(threshold) != 0:
            raise ValueError(f"TreeSplit: threshold={threshold!r}; expected {what}")
        if not isinstance(threshold, jax.core.Tracer) and not bool(ok(np.asarray(threshold, float))):
            raise ValueError(f"TreeSplit: threshold={threshold!r}; expected {what}")
        self.threshold = jnp.asarray(threshold, jnp.result_type(float))
        self.max_cut, self.sampler, self.mis = int(max_cut), sampler, mis

    @property
    def domains(self) -> dict:
        return {"threshold": NONNEGATIVE}

    @property
    def no_gradient(self) -> dict:
        return {"threshold": "it acts only through which nodes the cut splits (a discrete choice); "
                             "study it with jaxmcv.sweep"}

    def sample_values(self, scene, pixels: Int[Array, " P"], u: Float[Array, "P S DIM"]
                      ) -> tuple[Float[Array, "PS 3"], Float[Array, " PS"]]:
        """(per-sample estimates (P·S, 3) of the pixel radiance, lights drawn per sample (P·S,))."""
        P, S, D = u.shape
        K = self.max_cut
        mis = resolve_mis(self.mis, scene)
        u = u.reshape(P * S, D)
        N = P * S
        surf = primary(scene, raster_positions(jnp.repeat(pixels, S), u, scene.resolution[0]))
        value = surf.Le
        drawn = jnp.zeros((N,), u.dtype)
        off = slot_offsets(K + 1, u.dtype)          # slot K: the extra lights' sample
        bs = bsdf_contribution(scene, surf, u) if mis != "none" else None
        if scene.num_lights > 0:
            tree = scene.light_tree
            cut = jax.vmap(lambda p, n: light_cut(tree, p, n, K, self.threshold))(surf.p, surf.ns)
            active = jnp.arange(K)[None, :] < cut.size[:, None]                         # (N, K)
            uc = jax.vmap(lambda o: _shifted(u[:, LIGHT_CHOICE], o))(off[:K, 0]).T        # (N, K)
            node = jnp.maximum(cut.nodes, 0)
            light, pmf = jax.vmap(jax.vmap(lambda p, n, v, c: _tree.sample(tree, p, n, v, c),
                                           in_axes=(None, None, 0, 0)))(surf.p, surf.ns, uc, node)
            uK = jnp.repeat(u, K, axis=0)
            pos = jnp.tile(off[:K, 1:], (N, 1))
            uK = uK.at[:, LIGHT_POS].set(jax.vmap(_shifted, in_axes=(1, 1), out_axes=1)(uK[:, LIGHT_POS], pos))
            surfK = _repeat(surf, K)
            ls, ray = light_sample(scene, surfK, light.reshape(-1), uK)
            ls = without(ls, blocked_by(scene, ray))
            pmf = pmf.reshape(-1)
            take = active.reshape(-1) & (pmf > 0)
            w = jnp.where(take, 1.0 / jnp.where(take, pmf, 1.0), 0.0)
            if mis != "none":
                w = w * mis_weight(pmf * ls.pdf_w, bsdf_pdf_towards(surfK, ls.wi), mis)
                lc = jnp.maximum(bs.light, 0)
                # the light the BSDF ray hit, drawn from the cut node that holds it
                pmf_hit = jax.vmap(lambda p, n, l, cc: _tree.pmf(tree, p, n, l, cc.nodes[cut_slot(tree, cc, l)]))(
                    surf.p, surf.ns, lc, cut)
                w_bsdf = mis_weight(bs.pdf_bsdf, light_pdf_at_hit(scene, bs, pmf_hit), mis)
                value = value + bs.F * w_bsdf[:, None]
            value = value + jnp.sum((ls.F * w[:, None]).reshape(N, K, 3), axis=1)
            drawn = drawn + cut.size.astype(u.dtype)
        ex = scene.extra_lights
        if ex is not None:
            ux = u.at[:, LIGHT_POS].set(jax.vmap(_shifted, in_axes=(1, 0), out_axes=1)(u[:, LIGHT_POS], off[K, 1:]))
            k = jnp.clip(jnp.floor(_shifted(u[:, LIGHT_CHOICE], off[K, 0]) * ex.count).astype(jnp.int32),
                         0, ex.count - 1)
            xs, xray = extra_sample(scene, surf, k, ux)
            xs = without(xs, blocked_by(scene, xray))
            pmf_x = 1.0 / ex.count
            w_x = jnp.ones_like(xs.pdf_w)
            if mis != "none":   # a delta light (pdf_w 0) takes weight 1; the sky is weighed against the BSDF ray
                w_x = jnp.where(xs.pdf_w > 0, mis_weight(pmf_x * xs.pdf_w, bsdf_pdf_towards(surf, xs.wi), mis), 1.0)
                if bs.F_env is not None:
                    value = value + bs.F_env * mis_weight(bs.pdf_bsdf_env, pmf_x * bs.pdf_env, mis)[:, None]
            value = value + xs.F * (w_x / pmf_x)[:, None]
            drawn = drawn + 1.0
        return value, jnp.where(surf.valid, drawn, 0.0)

    def init(self, scene, pixels):
        """State: the `Moments` of each pixel's sample values and lights drawn (P,), 4 channels."""
        return pixel_moments_init(pixels.shape[0], 4)

    def accumulate(self, scene, state, pixels, batch):
        value, drawn = self.sample_values(scene, pixels, batch.u)
        return pixel_moments_update(state, jnp.concatenate([value, drawn[:, None]], axis=1), batch.valid)

    def finalize(self, scene, state, pixels):
        var = jax.vmap(type(state).variance_of_mean)(state)
        return state.mean[:, :3], var[:, :3], {"light_samples": state.mean[:, 3]}


def _from_args(a):
    return TreeSplit(threshold=a.threshold, max_cut=a.max_cut, sampler=a.sampler, mis=a.mis)


register("split", help="light-tree MC with adaptive splitting (Conty Estevez & Kulla 2018): one light from each "
                       "node of the light cut at every shading point (--threshold, --max-cut)",
         build=_from_args, takes=("threshold", "max_cut", "sampler", "mis"))
