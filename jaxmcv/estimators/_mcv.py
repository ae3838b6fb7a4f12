"""Adaptive multiple control variates (Xu & Wang 2025, §4–5; docs/design.md §2): one polynomial CV per
light cluster of each pixel, fitted on all of the pixel's samples; lights beyond the area lights
(infinite, distant, point, spot) are a cluster each (item 10).

The estimator protocol (`_base`): `init` does the key-independent work once per render (items 1,
2: the clusters, their weights, the rep points' emission); `accumulate` draws each sample's
cluster, light and value and adds them to per-cluster sufficient statistics (`Stats`: Σφφᵀ, Σφy,
Σy², n in centred form; Σ rgb; the emission moments) and, for SGD, carries the coefficients in
sample order; `finalize` solves and combines (items 5–7). Passes of any size therefore give the
estimate of one pass over all samples (the wavefront stages run on all pixels' samples at once;
the per-pixel kernels are vmapped):

1. Regime (static, from the scene's light count N): N ≤ ``per_light_max``: one cluster per light
   with V_i = 1/N (paper §5.2 case 1; the light is the cluster, p(l | c) = 1). Otherwise the
   light-tree regime below.
2. Clusters (`_clusters`): M = ``rep_points`` sub-pixel centres, a primary hit and a `light_cut`
   (``max_cut``, ``threshold``) at each, merged into the cuts' common refinement (a partition of all
   lights), capped at ``max_clusters`` by merging upward, weighted by Eqs. 25–26 with the floor
   V ← (1 − floor) V + floor / C. A pixel whose rep points all miss (or see no importance) gets
   the root as its one cluster, i.e. plain light-tree MC for any of its samples that do hit, so
   it stays unbiased even where a sub-pixel object slips between the rep points.
3. Allocation (`_allocation`): c_s is the inverse of the weights' CDF at u_s[CLUSTER] ("random",
   the paper) or at the sample's scrambled radical inverse t_s ("stratified": cluster c gets about
   V_c n samples at every n, in passes of any size; each t_s is exactly uniform, so
   P(c_s = c) = V_c). The CDF lays the clusters out by decreasing V, so the Horvitz–Thompson
   clusters of item 5 form one interval at its end.
4. Light: l_s = tree `sample` from the cluster's node with u[LIGHT_CHOICE] at the sample's own
   shading point, pmf p(l | c); F̂ from `light_contribution`; y_s = Y(F̂_s) / p(l_s | c_s) estimates
   F_c (Eq. 22). Primary misses give y = 0 and keep their place in the cluster counts; direct
   emission Le is estimated over all S samples separately (item 8).
5. Per-cluster CV (Eqs. 13–14, G = ∫g = c[0]) over ``basis_dims``, by SGD (below; the paper) or
   by `solve_ls` on the statistics of all samples, used only for clusters with at least
   ``min_samples_factor`` · K samples in the fit (docs/design.md §2; with cross_fit each half needs that
   many), else the cluster's plain mean. The estimate and residual variance follow from the same
   statistics (`stats_cv_estimate`, `stats_residual_m2`), so no sample is kept.
   cross_fit: fit on one half, evaluate the residual on the other, swap; a sample's half is the
   parity of its rank among its cluster's samples over the whole stream.
   SGD (one pass, batch 1, in stream order, continued from pass to pass) with ``sgd_init``
   (beyond the paper): "mean" (default) holds each cluster's constant term at the running mean of
   its samples so far (`sgd_fit_centred`: the SGD step on c_0 with step 1/k) and steps the
   others; "zero" is the paper's plain SGD from zero. From zero, one pass at lr 0.01 over tens of
   samples leaves the constant far from converged (64 steps: 1 − 0.99^64 ≈ 47%), so the slope
   terms absorb the mean through the random sums Σ y φ_k and add noise of the size of the mean,
   not of the residual.
   Unbiased combination, L̂ = Σ_c ⟨F_c⟩ (Eq. 16 with v_c = V_c, since y divides by p(l | c) only):
   - random: ⟨F_c⟩ = CV_c / P(n_c ≥ 1), P(n_c ≥ 1) = 1 − (1 − V_c)^S, and 0 when n_c = 0;
   - stratified: clusters with V_c Q ≥ 2 + 8 ε Q, Q = 2^⌊log2 S⌋ (such a cluster holds a whole
     interval of the first Q samples' net, so it always gets a sample; the margin covers the CDF's
     float rounding) use CV_c; the others (0, 1 or a few samples) use the Horvitz–Thompson form
     (1/(S V_c)) Σ_{s∈c} y_s, which is unbiased for any V_c.
   Each CV_c is unbiased given n_c with cross_fit (exactly) and nearly so without (the paper's
   same-sample fit; its bias is measured in tests/test_mcv.py). "Exactly" needs the two halves
   to be independent, i.e. ``sampler="independent"``: the stratified sampler (the default)
   places the samples of a pixel jointly, so a half's fit depends a little on the other half's
   points and cross_fit is then only nearly unbiased (like the same-sample fit, not measured).
6. RGB (paper §6): rgb = (plain / Y(plain)) · L̂ + mean Le, where plain is the same HT / stratified
   combination of the RGB values without CVs; where Y(plain) ≤ the smallest normal float (no light
   reached the pixel) the plain estimate is used, so such a pixel is exactly 0 plus its Le.
7. Variance (an approximation, documented): Var(L̂) ≈ Σ_c Var_c with s²_c the sample variance of
   a cluster's residuals y − α g (ddof 1; 0 for n_c = 1) and, for stratified CV clusters,
   s²_c / (S V_c) (Eq. 10 with n_c = S V_c, so that it is differentiable in V); the HT clusters
   as one pool G (`_pool_variance`: their estimate is the mean of z = y / V_c over the pool's n_G
   samples times n_G / S, so n_G s_z² / S² plus the count's f (1 − f) (z̄ / S)², f the fractional
   part of S V_G), or with fewer than 2 samples in the pool, Σ_{s∈c} y_s² (1 − π_c)/π_c² per
   cluster (π_c = S V_c, the Poisson-sampling HT variance estimate); and for
   random allocation, where n_c ≥ 1, (⟨CV_c⟩² (1 − P_c)/P_c + s²_c / n_c) / P_c (the binomial count
   included; weighted by 1/P_c as the estimate is). RGB variance: Var(L̂) · (plain / Y(plain))²
   + Var(Le)/S (the colour ratio treated as fixed).
8. Emission seen by the camera (``emission_cv``, beyond the paper; `_emission`): the rep points'
   emission as a piecewise-constant CV over the pixel's sub-pixel cells, with its exact integral
   and α from the samples (Eq. 5); Var(Le) is the residual's sample variance / S. The per-light
   regime traces the M rep points for it too; ``emission_cv=False`` is the plain mean.

9. MIS with BSDF sampling (``mis`` "balance" or "power", beyond the paper; "none" is the paper's
   light sampling only; the default "auto" is "power" on scenes with glossy materials and "none"
   elsewhere, `_mis.resolve_mis`): each sample also casts one BSDF-sampled ray (u[BSDF_LOBE],
   u[BSDF_DIR]), as `MC` does. The light strategy's pdf of a direction toward light l is the
   pixel's selection mixture V_c p(l | c) times the area pdf (c the one cluster holding l,
   `_clusters.mixture_pmf`; V_c = 1/N per light). V_c is a fixed selection probability under either
   allocation, so the MIS weights w_light + w_bsdf = 1 are fixed functions of the direction: each
   cluster's F_c becomes the expectation of the MIS-weighted light sample, which its CV and
   HT / stratified forms estimate unbiasedly as before, and the weighted BSDF samples are added as
   a plain per-pixel mean (its variance: sample variance / S).

10. Extra lights (`Scene.extra_lights`: E infinite, distant, point, spot lights, beyond the paper):
   each is one more cluster of every pixel, in slots C_area … C_area + E − 1 (the sky last), in
   either regime, with its own CV over the same ``basis_dims`` (a delta light's value does not
   depend on them: its CV is the mean plus fitted noise). Weights as `MC`'s pbrt-v4 split
   (`ExtraLights.p_extra` = E / (E + 1)): V = p_extra / E for each, the area clusters' weights of
   items 1–2 (floored) times 1 − p_extra, so Σ V = 1, every cluster that can hold light keeps
   V > 0 and items 3 and 5 hold unchanged. A sample of extra cluster k takes `extra_sample` of
   light k (p(l | c) = 1); one shadow ray per sample, the chosen light's. MIS (item 9): the light
   strategy's pdf toward the sky is V_sky pdf_sky(ω); a delta light's sample takes weight 1; a
   BSDF ray that leaves the scene gets F_env weighed against V_sky pdf_sky. A scene with only
   extra lights (N = 0) is in the per-light regime with E clusters of 1 / E. ``max_clusters``
   caps the area clusters; the E extra clusters come on top (and `budget_clusters` gives the area
   clusters the budget of their share S (1 − p_extra)).

11. Blocks (``block`` B > 1, beyond the paper; issue 31; `_blocks`): the pixels of each B × B block
   (clipped by the image's edge) share one set of clusters, cut at M rep points spread over the
   block (one cut set per block, B² fewer than per pixel); the weights V stay each pixel's own
   (Eqs. 25–26 at its rep points; the block's weights starved clusters at a block's edge). Each
   pixel's CV coefficients for cluster c are fitted on the block's samples of c without its own
   (LS on Σ_block − Σ_pixel of the statistics; SGD: the block's other pixels' own SGD fits,
   averaged by their sample counts), so the fit sees about (B² − 1)× a pixel's samples and does
   not depend on the pixel's own: its CV estimate is unbiased, with either sampler, with no
   cross-fit (refused with blocks). A pixel pools (``pooled`` stat) only where its rep points all
   hit, their normals lie within 25° of the block's mean normal and their positions within 0.25 rad
   of the block's mean tangent plane (`POOL_COS`, `POOL_SLOPE`); a cluster uses the pooled fit
   only where the others hold ≥ min_samples of its samples and the fit lowers their residual
   variance. Both choices are independent of the pixel's own samples; elsewhere the pixel takes
   the cluster's plain mean. Renders keep each block in one tile (`pixel_layout`, `tile_group`).

Stats per pixel: ``num_clusters`` (the E extra clusters included), ``merged`` (1 where the cap had
to merge), ``mean_cut_size`` (over the rep points with a hit; 0 in the per-light regime),
``fitted_clusters`` (clusters whose CV was fitted) and ``empty_clusters`` (clusters with V > 0 that
got no sample), ``diverged`` (of the fitted clusters, those whose SGD fit diverged and fell back to
the plain mean: `_regression.sgd_guard`; 0 for LS).

Cluster cap and memory. The coefficient state is C × K per pixel (C = cluster slots). With
``max_clusters=None``, `MCV.prepare(scene)` sizes C by the cluster pre-pass (`_prepass`) to the
largest count of any pixel of the image, so no pixel merges; an unresolved estimator uses the
worst case min(M (max_cut − 1) + 1, N). ``max_clusters`` set below the need merges (a stat counts
where).

Cluster cache. The clusters do not depend on the render's key, so `prepare` keeps its pre-pass's
(`_prepass.ClusterCache`, when no pixel merges) and `init` takes a tile's clusters from it while
they are current (the same threshold, rep-point hits and light tree; else it cuts again, a
`lax.cond`): the same nodes, so the same image, without 16 light cuts per pixel per render. The
rep points are still traced (for the check, the weights and the emission CV) and the weights
computed, so ``importance_power`` and ``floor`` act as before.

Differentiable: ``lr`` (SGD) and ``alpha`` are traced leaves whose render gradients flow through the
fits and the variance estimate. ``floor``, ``importance_power`` (w ↦ w^γ in Eq. 25) and
``threshold`` are traced too (a sweep over them does not recompile), but they act through the
discrete allocation, the HT / CV form of each cluster, the cut and the merge, which carry no
pathwise derivative: a render's gradient in them is not the gradient of the expected loss (measured
with the wrong sign, issue 33), so render programs refuse it (`no_gradient`,
`Estimator.refusing_gradients`: a RenderError at trace time). `jaxmcv.tune` minimises a model of the
variance as a function of V instead (`jaxmcv.tuning`, which reads V unrefused). Each traced
parameter is checked against its domain (`domains`) on the host and, traced, by `eqx.error_if` when
the program runs, also after `eqx.tree_at`.
"""

from __future__ import annotations

import argparse
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..colour import luminance
from ..errors import RenderError, SceneError
from ..geometry import choose
from ..integrand import (blocked_by, bsdf_contribution, extra_sample, light_contribution, light_sample, primary,
                         raster_positions, without)
from ..lights._cut import light_cut
from ..lights._tree import sample as tree_sample
from ..sampling import CLUSTER, JITTER, LIGHT_CHOICE, SAMPLERS
from ._allocation import ALLOCATIONS, _pool_variance, _prob_any, allocate, allocation_layout
from ._base import FINITE, NONNEGATIVE, POSITIVE, UNIT_INTERVAL, Estimator
from ._blocks import block_layout, block_rep_raster, block_total, leave_out, slot_valid
from ._basis import Basis, features
from ._clusters import cluster_weights, max_clusters_bound, mixture_pmf, pixel_clusters, rep_offsets
from ._emission import emission_cv, emission_estimate
from ._mc import pixel_moments_init, pixel_moments_update
from ._mis import MIS_MODES, bsdf_pdf_towards, light_pdf_at_hit, mis_weight, resolve_mis
from ._moments import moments_init, moments_merge, moments_update
from ._prepass import ClusterCache, _identity, mean_cut_size, prepare_clusters
from ._registry import option, positive, register, value
from ._regression import (DEFAULT_RIDGE, _safe_div, sgd_fit, sgd_fit_centred, sgd_guard, solve_ls,
                          stats_cv_estimate, stats_init, stats_residual_m2, stats_update)
from ._rmc import BASIS_DIMS, SOLVERS

# The traced parameters' domains, checked by the constructor and by `Estimator.guarded`.
DOMAINS = {"lr": POSITIVE, "threshold": NONNEGATIVE, "floor": UNIT_INTERVAL, "alpha": FINITE,
           "importance_power": NONNEGATIVE}
SGD_INITS = ("mean", "zero")
# Which pixels of a block pool their fit with it (module doc, 11): every rep-point normal within 25°
# of the block's mean normal, every rep point within 0.25 rad (about 14°) of the block's mean
# tangent plane, seen from the block's mean hit point.
POOL_COS, POOL_SLOPE = float(np.cos(np.radians(25.0))), 0.25


CLUSTER_FIELDS = frozenset({"rep_points", "max_cut", "max_clusters", "per_light_max", "block"})
"""The constructor arguments that can change the clusters' shape (cap and cache), besides the
scene and the traced threshold (`MCV.replace`, `jaxmcv.sweep`)."""


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _concrete(v) -> float | None:
    """A Python float for a concrete scalar, None for a tracer (no validation under a transform)."""
    try:
        return float(v)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def _traced(v):
    return jnp.asarray(v, jnp.result_type(float))


class MCV(Estimator):
    """Adaptive multiple control variates (module docstring).

    order: total degree of each cluster's polynomial (static, 0..6). solver: "sgd" (one pass,
    batch 1, learning rate ``lr``, the paper) or "ls" (ridge ``ridge``). rep_points: M, a perfect
    square. max_cut, threshold: the `light_cut` knobs (threshold relative to the cut's total
    importance; 0.02 stops splitting once every node's error bound is within 2% of it).
    max_clusters: None (resolve with `prepare`) or the cluster cap. allocation: "stratified" or
    "random". cross_fit: fit on one half, evaluate on the other. per_light_max: scenes with at most
    this many lights use one cluster per light. min_samples_factor: fit a cluster only with
    ≥ factor · K samples in the fit. floor: share of V spread uniformly over the pixel's clusters
    (0.02: each of C clusters keeps ≥ 2%/C). basis_dims: as for `RMC` ("light": u[LIGHT_CHOICE],
    u[LIGHT_POS]). sampler: "stratified" (default) or "independent". alpha: CV coefficient (1, fixed).
    importance_power: γ in w^γ (Eq. 25 has γ = 1; a differentiable hook for tuning V). sgd_init:
    "mean" or "zero" (the paper), the SGD's starting coefficients (module doc). emission_cv: the
    rep points' emission as a control variate for the emission the camera sees (module doc, 8). mis:
    "auto" (default: "power" where the scene has glossy materials, else "none"), "none", "balance"
    or "power", MIS with one BSDF sample per sample (module doc, 9). floor,
    importance_power, rep_points, max_cut, threshold and max_clusters only act in the light-tree
    regime (N > per_light_max). block: B, the side of the blocks of pixels that share clusters and
    pool their fits (module doc, 11); 1 (default) is per pixel, the paper's form.
    """

    lr: Float[Array, ""]
    threshold: Float[Array, ""]
    floor: Float[Array, ""]
    alpha: Float[Array, ""]
    importance_power: Float[Array, ""]
    order: int = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    rep_points: int = eqx.field(static=True)
    max_cut: int = eqx.field(static=True)
    max_clusters: int | None = eqx.field(static=True)
    allocation: str = eqx.field(static=True)
    cross_fit: bool = eqx.field(static=True)
    per_light_max: int = eqx.field(static=True)
    min_samples_factor: float = eqx.field(static=True)
    basis_dims: str = eqx.field(static=True)
    sampler: str = eqx.field(static=True)
    ridge: float = eqx.field(static=True)
    sgd_init: str = eqx.field(static=True)
    emission_cv: bool = eqx.field(static=True)
    mis: str = eqx.field(static=True)
    block: int = eqx.field(static=True)
    prepared_for: tuple | None = eqx.field(static=True)  # (resolution, lights, source) of `prepare`
    cache: ClusterCache | None = None   # the pre-pass's clusters, kept by `prepare` (module doc, "Cluster cache")

    def __init__(self, order: int = 1, solver: str = "sgd", lr=0.01, rep_points: int = 16, max_cut: int = 16,
                 threshold=0.02, max_clusters: int | None = None, allocation: str = "stratified",
                 cross_fit: bool = False, per_light_max: int = 8, min_samples_factor: float = 3,
                 floor=0.02, basis_dims: str = "light", sampler: str = "stratified", alpha=1.0,
                 importance_power=1.0, ridge: float = DEFAULT_RIDGE, sgd_init: str = "mean",
                 emission_cv: bool = True, mis: str = "auto", block: int = 1):
        if not _is_int(order) or not 0 <= order <= 6:
            raise ValueError(f"MCV: order={order!r}; expected an integer 0..6")
        if solver not in SOLVERS:
            raise ValueError(f"MCV: solver={solver!r}; expected one of {', '.join(SOLVERS)}")
        if not _is_int(rep_points) or rep_points < 1:
            raise ValueError(f"MCV: rep_points={rep_points!r}; expected a positive perfect square")
        rep_offsets(int(rep_points))  # perfect square
        if not _is_int(max_cut) or max_cut < 1:
            raise ValueError(f"MCV: max_cut={max_cut!r}; expected an integer >= 1")
        if max_clusters is not None and (not _is_int(max_clusters) or max_clusters < 1):
            raise ValueError(f"MCV: max_clusters={max_clusters!r}; expected None or an integer >= 1")
        if allocation not in ALLOCATIONS:
            raise ValueError(f"MCV: allocation={allocation!r}; expected one of {', '.join(ALLOCATIONS)}")
        if not isinstance(cross_fit, (bool, np.bool_)):
            raise ValueError(f"MCV: cross_fit={cross_fit!r}; expected True or False")
        if not _is_int(per_light_max) or per_light_max < 0:
            raise ValueError(f"MCV: per_light_max={per_light_max!r}; expected an integer >= 0")
        if isinstance(min_samples_factor, bool) or not isinstance(min_samples_factor, (int, float, np.number)) \
                or not 0 <= min_samples_factor < float("inf"):
            raise ValueError(f"MCV: min_samples_factor={min_samples_factor!r}; expected a finite number >= 0")
        if basis_dims not in BASIS_DIMS:
            raise ValueError(f"MCV: basis_dims={basis_dims!r}; expected one of {', '.join(BASIS_DIMS)}")
        if sampler not in SAMPLERS:
            raise ValueError(f"MCV: sampler={sampler!r}; expected one of {', '.join(SAMPLERS)}")
        if not isinstance(emission_cv, (bool, np.bool_)):
            raise ValueError(f"MCV: emission_cv={emission_cv!r}; expected True or False")
        if mis not in MIS_MODES:
            raise ValueError(f"MCV: mis={mis!r}; expected one of {', '.join(MIS_MODES)}")
        if sgd_init not in SGD_INITS:
            raise ValueError(f"MCV: sgd_init={sgd_init!r}; expected one of {', '.join(SGD_INITS)}")
        if not _is_int(block) or block < 1:
            raise ValueError(f"MCV: block={block!r}; expected an integer >= 1 (the side of a block of pixels "
                             "that shares its clusters and fits; 1: per pixel, the paper's form)")
        if block > 1 and cross_fit:
            raise ValueError(f"MCV: cross_fit=True with block={block}: a pooled fit leaves each pixel's own "
                             "samples out, so its estimate is unbiased already; use one or the other")
        values = dict(lr=lr, threshold=threshold, floor=floor, alpha=alpha, importance_power=importance_power)
        for name, (ok, what) in DOMAINS.items():
            v = values[name]
            if isinstance(v, (bool, str)) or (np.ndim(v) != 0 if not isinstance(v, jax.core.Tracer) else v.ndim != 0):
                raise ValueError(f"MCV: {name}={v!r}; expected {what}")
            c = _concrete(v)
            if c is not None and not ok(c):
                raise ValueError(f"MCV: {name}={v!r}; expected {what}")
        if not ridge > 0:
            raise ValueError(f"MCV: ridge={ridge!r}; expected > 0")
        self.lr, self.threshold, self.floor = _traced(lr), _traced(threshold), _traced(floor)
        self.alpha, self.importance_power = _traced(alpha), _traced(importance_power)
        self.order, self.solver, self.rep_points, self.max_cut = int(order), solver, int(rep_points), int(max_cut)
        self.max_clusters = None if max_clusters is None else int(max_clusters)
        self.allocation, self.cross_fit, self.per_light_max = allocation, bool(cross_fit), int(per_light_max)
        self.min_samples_factor, self.basis_dims, self.sampler = float(min_samples_factor), basis_dims, sampler
        self.ridge = float(ridge)
        self.sgd_init = sgd_init
        self.emission_cv = bool(emission_cv)
        self.mis = mis
        self.block = int(block)
        self.prepared_for = None
        self.cache = None

    # -------------------------------------------------------------------------------- config
    @property
    def domains(self) -> dict:
        return DOMAINS

    @property
    def basis(self) -> Basis:
        return Basis(len(BASIS_DIMS[self.basis_dims]), self.order)

    @property
    def min_samples(self) -> float:
        return self.min_samples_factor * self.basis.num_coeffs

    def per_light(self, scene) -> bool:
        """Whether `scene` is in the one-cluster-per-light regime (static)."""
        return scene.num_lights <= self.per_light_max

    @staticmethod
    def num_extra(scene) -> int:
        """E (static): the lights outside the area-light table (`Scene.extra_lights`), one cluster
        each (module doc, 10)."""
        return 0 if scene.extra_lights is None else scene.extra_lights.count

    def num_area_slots(self, scene) -> int:
        """The area lights' cluster slots per pixel (static): N per light; else the cap
        ``max_clusters`` or the worst-case bound."""
        N = scene.num_lights
        if self.per_light(scene):
            return N
        bound = max_clusters_bound(N, self.rep_points, self.max_cut)
        return bound if self.max_clusters is None else min(self.max_clusters, bound)

    def num_slots(self, scene) -> int:
        """Cluster slots C per pixel (static): the area lights' (`num_area_slots`), then one per
        extra light (`num_extra`)."""
        return self.num_area_slots(scene) + self.num_extra(scene)

    def replace(self, *, prepared_for=..., **changes) -> "MCV":
        """`Estimator.replace`; the copy keeps ``prepared_for`` (which scene `prepare` sized the
        cluster cap for; not a constructor argument) unless given, and the cluster cache unless a
        change can alter the clusters' shape (``rep_points``, ``max_cut``, ``max_clusters``,
        ``per_light_max``) or ``prepared_for`` is given (a changed threshold is caught when the
        render runs, `ClusterCache.holds`)."""
        new = super().replace(**changes)
        object.__setattr__(new, "prepared_for", self.prepared_for if prepared_for is ... else prepared_for)
        keep = prepared_for is ... and not set(changes) & CLUSTER_FIELDS
        object.__setattr__(new, "cache", self.cache if keep else None)
        return new

    def with_max_clusters(self, max_clusters: int | None) -> "MCV":
        """A copy with another cluster cap (None: unresolved)."""
        return self.replace(max_clusters=max_clusters)

    def budget_clusters(self, spp: int, scene=None) -> int | None:
        """The most clusters whose CVs can all be fitted from `spp` samples per pixel at equal
        shares: ⌊spp / (min_samples · halves)⌋, at least 1 (None: min_samples_factor 0, no limit).
        With `scene`'s extra lights, the area clusters share only 1 − p_extra of the samples (module
        doc, 10), so this is the area clusters' budget at spp (1 − p_extra); the E extra lights'
        clusters come on top."""
        need = self.min_samples * self.num_halves()
        if need <= 0:
            return None
        if scene is not None and scene.extra_lights is not None:
            spp = spp * (1.0 - float(scene.extra_lights.p_extra))
        return max(1, int(spp // need))

    def prepare(self, scene, spp: int | None = None) -> "MCV":
        """This estimator with ``max_clusters`` resolved for `scene` by `resolve_max_clusters`
        (unchanged if already set), and the pre-pass's clusters kept for the render when no pixel
        merges (`_prepass.ClusterCache`: a render then skips its own light cuts). Call it before
        `render`; an unresolved estimator still works, with the worst-case number of cluster slots.

        spp: size the model to the budget too. The cap becomes at most `budget_clusters(spp, scene)`
        (the cap's merge makes coarser clusters, each expecting the samples its fit needs), and a
        scene of the per-light regime whose N lights exceed it moves to the light-tree regime
        (``per_light_max`` = 0) with that cap. The cap is the area lights' (module doc, 10)."""
        budget = None if spp is None else self.budget_clusters(int(spp), scene)
        est = self
        if budget is not None and self.per_light(scene) and scene.num_lights > budget and self.max_clusters is None:
            est = self.replace(per_light_max=0)
        if est.max_clusters is not None or est.per_light(scene):
            return est
        cap, cache = prepare_clusters(scene, est)
        est = est.replace(max_clusters=cap if budget is None else min(cap, budget), prepared_for=_identity(scene))
        if est.max_clusters == cap:   # no pixel merges: the render can take its clusters from the pre-pass
            object.__setattr__(est, "cache", cache)
        return est

    @property
    def no_gradient(self) -> dict:
        """floor, importance_power and threshold act on a render through discrete choices (issue 33):
        its gradient in them is not the gradient of the expected loss, so render programs refuse it."""
        weights = ("it acts on a render through discrete choices (each cluster's sample count under the allocation, "
                   "its CV or Horvitz-Thompson form, the cut and the merge), so the render's gradient in it is not "
                   "the gradient of the expected loss (it can have the wrong sign); tune the cluster weights with "
                   "jaxmcv.tune (a model of the variance, differentiable in floor and importance_power) or compare "
                   "values with jaxmcv.sweep; lr and alpha are differentiable through render")
        return {"floor": weights, "importance_power": weights,
                "threshold": "it only moves the light cut (a discrete choice), so the render's gradient in it "
                             "would be 0, not the gradient of the expected loss; compare values with jaxmcv.sweep"}

    def fit_warnings(self, scene, spp: int, stats: dict | None = None) -> list[str]:
        """Before a render: a warning when no cluster can be fitted at `spp` (a half's fit needs
        min_samples = min_samples_factor · K samples). After one (concrete `stats`): when fewer
        than half of the clusters in use were fitted. Either way the unfitted clusters are
        estimated by their plain (cluster-stratified MC) mean."""
        need, H = self.min_samples, self.num_halves()
        what = (f"MCV order {self.order} needs {need:g} samples per cluster{' and cross-fit half' * (H > 1)} "
                f"to fit a CV ({self.min_samples_factor:g} x {self.basis.num_coeffs} coefficients)")
        fix = ("more spp, a lower order or a lower min_samples_factor fit more; so do fits pooled over blocks of "
               "pixels (MCV(block=4), --block 4) and fewer clusters (prepare(scene, spp=...), jaxmcv render "
               "--size-to-budget), though on the scenes measured neither lowered the error (benchmarks/RESULTS.md: "
               "blocks.py, budget.py)")
        if stats is None:
            if need > 0 and spp < need * H:
                return [f"{what}, but spp={spp} gives at most {spp // H}: no CV is fitted, every cluster is "
                        f"estimated by its plain mean; {fix}"]
            return []
        if "fitted_clusters" not in stats or self.fit_warnings(scene, spp):  # said before the render
            return []
        fitted = float(np.sum(np.asarray(stats["fitted_clusters"])))
        used = float(np.sum(np.minimum(np.asarray(stats["num_clusters"]), self.num_slots(scene))))
        if used > 0 and fitted < 0.5 * used:
            return [f"{what}: at spp={spp} only {fitted / used:.1%} of the {used / max(stats['num_clusters'].size, 1):.1f} "
                    f"clusters per pixel were fitted, the rest are estimated by their plain mean; {fix}"]
        return []

    def check(self, scene) -> None:
        """Refuse a render of another scene or resolution than the one `prepare` sized the cluster
        cap for: its pixels could need more clusters and would merge them."""
        if self.prepared_for is not None and self.prepared_for != _identity(scene):
            (W0, H0), N0, src0 = self.prepared_for
            W, H = scene.resolution
            raise RenderError(f"MCV was prepared (max_clusters={self.max_clusters}) for {src0} at {W0}x{H0} with {N0} "
                              f"lights, but the scene is {scene.info.source} at {W}x{H} with {scene.num_lights}: call "
                              "prepare(scene) on an unprepared MCV for this scene, or set max_clusters yourself")

    # -------------------------------------------------------------------------------- stages
    def rep_raster(self, scene, pixels: Int[Array, " P"]) -> Float[Array, "PM 2"]:
        """Raster positions of the P pixels' M rep points (sub-pixel centres), (P * M, 2)."""
        W = scene.resolution[0]
        off = jnp.asarray(rep_offsets(self.rep_points), jnp.result_type(float))
        ij = jnp.stack([pixels % W, pixels // W], axis=-1).astype(off.dtype)
        return (ij[:, None, :] + off[None]).reshape(-1, 2)

    def block_rep_raster(self, scene, pixels: Int[Array, " P"]) -> Float[Array, "GM 2"]:
        """Raster positions of the M rep points of each block of a tile in the block layout (P a
        multiple of B²; G = P / B² blocks), spread over the block's part of the image, (G * M, 2)."""
        W, H = scene.resolution
        off = jnp.asarray(rep_offsets(self.rep_points), jnp.result_type(float))
        return block_rep_raster(pixels, W, H, self.block, off)

    def _pools(self, scene, pixels, rs, rb) -> Bool[Array, " P"]:
        """Which slots of a tile pool their samples with their block's (module doc, 11): a real pixel
        (`_blocks.slot_valid`) whose M rep points all hit, with normals within `POOL_COS` of the
        block's mean normal and positions within `POOL_SLOPE` of the block's mean tangent plane (the
        block's rep points ``rb``; the pixel's ``rs``). Key-independent, so the choice keeps every
        estimate unbiased."""
        W, H = scene.resolution
        B2, M = self.block ** 2, self.rep_points
        p, n, hit = (a.reshape((-1, M) + a.shape[1:]) for a in (rs.p, rs.ns, rs.valid))    # (P, M, ...)
        bp, bn, bh = (a.reshape((-1, 1, M) + a.shape[1:]) for a in (rb.p, rb.ns, rb.valid))  # (G, 1, M, ...)
        h = bh[..., None]
        nb = jnp.sum(jnp.where(h, bn, 0), axis=2)                                         # (G, 1, 3)
        nb = nb / jnp.maximum(jnp.linalg.norm(nb, axis=-1, keepdims=True), 1e-12)
        pb = _safe_div(jnp.sum(jnp.where(h, bp, 0), axis=2), jnp.sum(bh, axis=2)[..., None].astype(bp.dtype))
        p, n, hit = (a.reshape((-1, B2) + a.shape[1:]) for a in (p, n, hit))              # (G, B2, M, ...)
        d = p - pb[:, :, None]
        out = jnp.abs(jnp.sum(d * nb[:, :, None], -1))
        ok = (jnp.all(hit, -1) & jnp.any(bh, -1)
              & jnp.all(jnp.sum(n * nb[:, :, None], -1) >= POOL_COS, -1)
              & jnp.all(out <= POOL_SLOPE * jnp.linalg.norm(d, axis=-1), -1))
        return ok.reshape(-1) & slot_valid(pixels, W, H, self.block)

    def cut_points(self, scene, pixels: Int[Array, " P"]):
        """The hits whose light cuts make the clusters (a Surface): the P pixels' M rep points
        (P * M), or with blocks the M rep points of each block of a tile in the block layout
        (P / B² * M)."""
        raster = self.rep_raster(scene, pixels) if self.block == 1 else self.block_rep_raster(scene, pixels)
        return primary(scene, raster.astype(jnp.result_type(float)))

    def rep_cuts(self, scene, rs):
        """Cuts at the rep points' hits ``rs`` (a Surface of P * M points): (cut nodes (P, M, max_cut),
        split nodes (P, M, max_cut − 1), hit (P, M), p, n, cut size)."""
        M = self.rep_points
        th = jax.lax.stop_gradient(self.threshold)
        cut = jax.vmap(lambda p, n: light_cut(scene.light_tree, p, n, self.max_cut, th))(rs.p, rs.ns)
        shp = lambda a: a.reshape((-1, M) + a.shape[1:])  # noqa: E731
        return shp(cut.nodes), shp(cut.opened), shp(rs.valid), shp(rs.p), shp(rs.ns), shp(cut.size)

    def clusters(self, scene, rs):
        """The Clusters of P pixels (many-light regime) from their rep points' hits ``rs`` (a
        Surface of P * M points), and their mean cut size (P,)."""
        nodes, opened, hit, p, n, size = self.rep_cuts(scene, rs)
        cl = pixel_clusters(scene.light_tree, nodes, hit, p, n, self.num_slots(scene),
                            self.importance_power, self.floor, opened=opened)
        return cl, mean_cut_size(hit, size, p.dtype)

    def _area_clusters(self, scene, pixels, rs, p, n, hit):
        """The area clusters of P pixels from their rep points' hits ``rs`` (a Surface of P * M
        points; p, n (P, M, 3) and hit (P, M) the same, per pixel): (nodes (P, C), count (P,),
        merged (P,), mean cut size (P,)), from the cache where it holds all of them
        (`ClusterCache.holds`), else by the cuts (`clusters`); the same nodes either way."""
        def cut(_):
            cl, size = self.clusters(scene, rs)
            return cl.nodes, cl.count, cl.merged, size

        cache = self.cache
        if cache is None or cache.nodes.shape[1] != self.num_area_slots(scene):
            return cut(None)
        P = pixels.shape[0]
        th = jax.lax.stop_gradient(self.threshold)

        def cached(_):
            nodes = cache.nodes[pixels]
            return (nodes, jnp.sum(nodes >= 0, axis=1, dtype=jnp.int32), jnp.zeros((P,), bool),
                    cache.mean_cut_size[pixels].astype(rs.p.dtype))

        ok = cache.holds(scene.light_tree, pixels, p, n, hit, th)
        return jax.lax.cond(ok, cached, cut, None)

    # -------------------------------------------------------------------------------- protocol
    def pixel_layout(self, resolution):
        """Block by block (`_blocks.block_layout`) with blocks; row-major (None) per pixel."""
        return None if self.block == 1 else block_layout(resolution[0], resolution[1], self.block)

    @property
    def tile_group(self) -> int:
        return self.block ** 2

    def num_halves(self) -> int:
        return 2 if self.cross_fit else 1

    def init(self, scene, pixels):
        """Per pixel: the clusters (key-independent: rep-point cuts and merge, or the cache's, and
        the weights, once per render; with blocks, the block's), their selection CDF, the rep
        points' emission, and empty statistics (module doc)."""
        P, C = pixels.shape[0], self.num_area_slots(scene)
        dtype = jnp.result_type(float)
        rep = self.rep_raster(scene, pixels).astype(dtype)
        state = {}
        blocks = self.block > 1
        if blocks:   # module doc, 11: the blocks' rep points, and which pixels pool with their block
            rb = self.cut_points(scene, pixels)
            rs = primary(scene, rep)
            state["pool"] = self._pools(scene, pixels, rs, rb)
        if self.per_light(scene):   # paper §5.2 case 1: V_i = 1/N, the light is the cluster
            V = jnp.full((P, C), 1.0 / max(C, 1), dtype)
            state.update(num_clusters=jnp.full((P,), C, jnp.int32), merged=jnp.zeros((P,), jnp.int32),
                         mean_cut_size=jnp.zeros((P,), dtype))
            if self.emission_cv:    # the rep points only for the emission CV
                state["Le_rep"] = (rs if blocks else primary(scene, rep)).Le.reshape(P, self.rep_points, 3)
        elif blocks:   # one cut and one partition per block, from the block's rep points
            cl, cut_size = self.clusters(scene, rb)
            each = lambda a: jnp.repeat(a, self.block ** 2, axis=0)  # noqa: E731
            nodes = each(cl.nodes)
            # the weights per pixel, at its own rep points: the block's (one set for B² pixels) starved
            # clusters that light a pixel at the block's edge (a receiver touching an emitter panel)
            p, n, hit = (a.reshape((P, self.rep_points) + a.shape[1:]) for a in (rs.p, rs.ns, rs.valid))
            V = jax.vmap(lambda nd, pm, nm, h: cluster_weights(scene.light_tree, nd, pm, nm, h, self.importance_power,
                                                               self.floor))(nodes, p, n, hit)
            V = jnp.where(nodes >= 0, V, 0)
            state.update(nodes=nodes, num_clusters=each(cl.count), merged=each(cl.merged).astype(jnp.int32),
                         mean_cut_size=each(cut_size))
            if self.emission_cv:
                state["Le_rep"] = rs.Le.reshape(P, self.rep_points, 3)
        else:
            rs = primary(scene, rep)
            p, n, hit = (a.reshape((P, self.rep_points) + a.shape[1:]) for a in (rs.p, rs.ns, rs.valid))
            nodes, count, merged, cut_size = self._area_clusters(scene, pixels, rs, p, n, hit)
            V = jax.vmap(lambda nd, pm, nm, h: cluster_weights(scene.light_tree, nd, pm, nm, h, self.importance_power,
                                                               self.floor))(nodes, p, n, hit)
            V = jnp.where(nodes >= 0, V, 0)   # padding exactly 0 (its rounding residue is not)
            state.update(nodes=nodes, num_clusters=count, merged=merged.astype(jnp.int32), mean_cut_size=cut_size)
            if self.emission_cv:
                state["Le_rep"] = rs.Le.reshape(P, self.rep_points, 3)
        ex = scene.extra_lights
        if ex is not None:   # module doc, 10: E more clusters of p_extra / E each, the area's scaled by 1 − p_extra
            pe = ex.p_extra.astype(dtype)
            V = jnp.concatenate([V * (1 - pe), jnp.broadcast_to(pe / ex.count, (P, ex.count))], axis=1)
            state["num_clusters"] = state["num_clusters"] + ex.count
        state.update(jax.vmap(self._empty_pixel)(V))
        if resolve_mis(self.mis, scene) != "none":
            state["bsdf"] = pixel_moments_init(P)
        return state

    def _empty_pixel(self, V: Float[Array, " C"]) -> dict:
        """One pixel's empty statistics for clusters of weights V (C,), and their selection CDF."""
        C, K, H = V.shape[0], self.basis.num_coeffs, self.num_halves()
        dtype = V.dtype
        halves = lambda f: jax.vmap(lambda _: f())(jnp.arange(H))  # noqa: E731
        order, cdf, V_eff = allocation_layout(V)
        st = dict(cdf=cdf, order=order, V_eff=V_eff, stats=halves(lambda: stats_init(C, K, dtype)),
                  rgb_sum=jnp.zeros((C, 3), dtype),
                  emission=halves(lambda: moments_init(6 if self.emission_cv else 3, dtype)))
        if self.solver == "sgd":
            st.update(coeffs=jnp.zeros((H, C, K), dtype), sgd_n=jnp.zeros((H, C), dtype),
                      sgd_sum=jnp.zeros((H, C), dtype))
        return st

    def pixel(self, V, c, y, rgb, phi, Le=None, index=None):
        """One pixel's estimate from given samples, through the same kernels as a render (for
        synthetic tests): V (C,) cluster weights, c (S,) each sample's cluster, y (S,) luminance,
        rgb (S, 3), phi (S, K) features, Le (S, 3) camera-seen emission (default 0; its plain mean,
        no emission CV), index (S,) the samples' global indices (default 0..S−1). Returns
        (rgb (3,), variance (3,), [fitted, empty, diverged] (3,))."""
        S = y.shape[0]
        Le = jnp.zeros((S, 3), y.dtype) if Le is None else Le
        index = jnp.arange(S, dtype=jnp.int32) if index is None else index
        st = self._empty_pixel(jnp.asarray(V, y.dtype))
        em = Le
        if self.emission_cv:   # g = 0: α = 0, the plain mean
            em = jnp.concatenate([Le, jnp.zeros_like(Le)], axis=-1)
            st["Le_rep"] = jnp.zeros((self.rep_points, 3), y.dtype)
        st.update(self._accumulate_pixel({k: st[k] for k in self._accumulated_keys()}, c, y, rgb, phi, em, index, jnp.ones((S,), bool)))
        return self._finalize_pixel(st)

    def accumulate(self, scene, state, pixels, batch):
        """Add a batch: its samples' clusters, lights, values and features, then each pixel's
        statistics (`_accumulate_pixel`)."""
        u = batch.u
        P, S, D = u.shape
        uf = u.reshape(P * S, D)
        surf = primary(scene, raster_positions(jnp.repeat(pixels, S), uf, scene.resolution[0]))
        t = batch.t if self.allocation == "stratified" else u[:, :, CLUSTER]
        c = jnp.take_along_axis(state["order"], jax.vmap(allocate)(state["cdf"], t), axis=1)   # (P, S)
        V_eff = state["V_eff"]
        state = dict(state)
        if scene.extra_lights is not None:   # module doc, 10
            rgb = self._extra_values(scene, state, surf, c, uf, batch.valid)
        else:
            light, pmf = self._area_choice(scene, state, surf, c, uf)
            ls = light_contribution(scene, surf, light, uf)
            inv = _safe_div(jnp.ones_like(pmf), pmf)
            mis = resolve_mis(self.mis, scene)
            if mis != "none":   # module doc, 9
                V_s = jnp.take_along_axis(V_eff, c, axis=1).reshape(-1)
                inv = inv * mis_weight(V_s * pmf * ls.pdf_w, bsdf_pdf_towards(surf, ls.wi), mis)
                bs = bsdf_contribution(scene, surf, uf)
                state["bsdf"] = pixel_moments_update(state["bsdf"], self._bsdf_area(scene, state, V_eff, surf, bs),
                                                     batch.valid)
            rgb = ls.F * inv[:, None]
        y = luminance(rgb)
        x = uf[:, jnp.asarray(BASIS_DIMS[self.basis_dims])]
        phi = jax.vmap(features, in_axes=(None, 0))(self.basis, x)
        shp = lambda a: a.reshape((P, S) + a.shape[1:])  # noqa: E731
        if self.emission_cv:
            Le_g, _ = jax.vmap(emission_cv)(state["Le_rep"], u[:, :, JITTER])
            em = jnp.concatenate([shp(surf.Le), Le_g], axis=-1)                   # (P, S, 6)
        else:
            em = shp(surf.Le)
        sub = {k: state[k] for k in self._accumulated_keys()}
        sub = jax.vmap(self._accumulate_pixel, in_axes=(0, 0, 0, 0, 0, 0, None, None))(
            sub, c, shp(y), shp(rgb), shp(phi), em, batch.index, batch.valid)
        state.update(sub)
        return state

    def _area_choice(self, scene, state, surf, c, uf):
        """Each sample's area light and its pmf p(l | c) in its area cluster c (P, S) (module doc, 4):
        (P*S,) each."""
        P, S = c.shape
        if self.per_light(scene):
            return c.reshape(-1), jnp.ones((P * S,), uf.dtype)
        node = jnp.take_along_axis(state["nodes"], c, axis=1).reshape(-1)
        return jax.vmap(lambda p, n, ul, k: tree_sample(scene.light_tree, p, n, ul, k))(
            surf.p, surf.ns, uf[:, LIGHT_CHOICE], jnp.maximum(node, 0))

    def _bsdf_area(self, scene, state, V_area, surf, bs):
        """The BSDF samples' area-light emission (P*S, 3), MIS-weighted against the light strategy:
        the pixel's cluster mixture V_c p(l | c) over its area clusters ``V_area`` (P, C) (module doc, 9)."""
        P = V_area.shape[0]
        S = bs.light.shape[0] // P
        lb, pix = jnp.maximum(bs.light, 0), jnp.repeat(jnp.arange(P), S)
        if self.per_light(scene):
            p_hit = V_area[pix, lb]
        else:
            p_hit = jax.vmap(functools.partial(mixture_pmf, scene.light_tree))(
                state["nodes"][pix], V_area[pix], surf.p, surf.ns, lb)
        w_bsdf = mis_weight(bs.pdf_bsdf, light_pdf_at_hit(scene, bs, p_hit), resolve_mis(self.mis, scene))
        return bs.F * w_bsdf[:, None]

    def _extra_values(self, scene, state, surf, c, uf, valid):
        """The samples' values F̂ / p(l | c) (P*S, 3), MIS-weighted, in a scene with extra lights
        (module doc, 10): a sample of cluster c ≥ C_area takes extra light c − C_area (p(l | c) = 1),
        the others an area light as before; one shadow ray each, the chosen light's, as in `MC`.
        With MIS, adds the weighted BSDF samples to ``state["bsdf"]``."""
        ex, CA = scene.extra_lights, self.num_area_slots(scene)
        P, S = c.shape
        V_eff = state["V_eff"]
        cf = c.reshape(-1)
        is_x = cf >= CA
        xs, ray = extra_sample(scene, surf, jnp.clip(cf - CA, 0, ex.count - 1), uf)
        pmf, wi, pdf_l = jnp.ones((P * S,), uf.dtype), xs.wi, xs.pdf_w
        if CA > 0:
            light, pmf_a = self._area_choice(scene, state, surf, jnp.minimum(c, CA - 1), uf)
            ls, a_ray = light_sample(scene, surf, light, uf)
            ray = choose(is_x, ray, a_ray)
        blocked = blocked_by(scene, ray)
        F = without(xs, blocked).F
        if CA > 0:
            F = jnp.where(is_x[:, None], F, without(ls, blocked).F)
            pmf = jnp.where(is_x, 1.0, pmf_a)
            wi = jnp.where(is_x[:, None], xs.wi, ls.wi)
            pdf_l = jnp.where(is_x, xs.pdf_w, pmf_a * ls.pdf_w)
        inv = _safe_div(jnp.ones_like(pmf), pmf)
        mis = resolve_mis(self.mis, scene)
        if mis != "none":
            # the light strategy's pdf of wi: V_c p(l | c) pdf_w (V_env pdf_env for the sky); a delta
            # light (pdf_w 0, no BSDF sample reaches it) takes weight 1
            V_s = jnp.take_along_axis(V_eff, c, axis=1).reshape(-1)
            w = mis_weight(V_s * pdf_l, bsdf_pdf_towards(surf, wi), mis)
            inv = inv * jnp.where(is_x & (xs.pdf_w <= 0), 1.0, w)
            bs = bsdf_contribution(scene, surf, uf)
            value = self._bsdf_area(scene, state, V_eff[:, :CA], surf, bs) if CA > 0 else jnp.zeros_like(bs.F)
            if bs.F_env is not None:   # the sky is the last extra light, slot C − 1
                V_env = jnp.repeat(V_eff[:, -1], S)
                value = value + bs.F_env * mis_weight(bs.pdf_bsdf_env, V_env * bs.pdf_env, mis)[:, None]
            state["bsdf"] = pixel_moments_update(state["bsdf"], value, valid)
        return F * inv[:, None]

    def _accumulated_keys(self) -> tuple[str, ...]:
        """The state entries `_accumulate_pixel` updates."""
        return ("stats", "rgb_sum", "emission") + (("coeffs", "sgd_n", "sgd_sum") if self.solver == "sgd" else ())

    def _accumulate_pixel(self, st, c, y, rgb, phi, em, index, valid):
        """One pixel's statistics with its S samples added. Cross-fit halves: a sample's rank
        among its cluster's samples over the whole stream, by parity (clusters' fits); its global
        index, by parity (the emission CV)."""
        C, H = st["rgb_sum"].shape[0], self.num_halves()
        if H == 2:
            n_before = jnp.sum(st["stats"].n, axis=0)                                    # (C,)
            onehot = (c[:, None] == jnp.arange(C)) & valid[:, None]
            rank = jnp.take_along_axis(jnp.cumsum(onehot, axis=0), c[:, None], axis=1)[:, 0] - 1
            half = (n_before.astype(jnp.int32)[c] + rank) % 2
            masks = jnp.stack([valid & (half == 0), valid & (half == 1)])
            em_masks = jnp.stack([valid & (index % 2 == 0), valid & (index % 2 == 1)])
        else:
            masks = em_masks = valid[None]
        out = dict(st)
        out["stats"] = jax.vmap(lambda s, m: stats_update(s, phi, y, c, None, m))(st["stats"], masks)
        out["rgb_sum"] = st["rgb_sum"] + jax.ops.segment_sum(jnp.where(valid[:, None], rgb, 0), c, num_segments=C)
        out["emission"] = jax.vmap(lambda m, mk: moments_update(m, em, mk))(st["emission"], em_masks)
        if self.solver == "sgd":
            if self.sgd_init == "mean":
                fit = lambda c0, n0, s0, m: sgd_fit_centred(phi, y, c, C, self.lr, m, c0, n0, s0)  # noqa: E731
            else:   # the paper: plain SGD from zero, carried
                fit = lambda c0, n0, s0, m: (sgd_fit(phi, y, c, C, lr=self.lr, mask=m, coeffs0=c0), n0, s0)  # noqa: E731
            out["coeffs"], out["sgd_n"], out["sgd_sum"] = jax.vmap(fit)(st["coeffs"], st["sgd_n"], st["sgd_sum"], masks)
        return out

    def finalize(self, scene, state, pixels):
        keys = ("stats", "rgb_sum", "emission", "V_eff") + (("coeffs",) if self.solver == "sgd" else ()) \
            + (("Le_rep",) if self.emission_cv else ())
        per_pixel = {k: state[k] for k in keys}
        if self.block > 1:   # module doc, 11
            per_pixel["pooled"], per_pixel["use"] = self._pooled_fits(state)
        out, var, counts = jax.vmap(self._finalize_pixel)(per_pixel)
        if resolve_mis(self.mis, scene) != "none":   # the MIS-weighted BSDF samples: a plain mean
            out = out + state["bsdf"].mean
            var = var + jax.vmap(type(state["bsdf"]).variance_of_mean)(state["bsdf"])
        stats = dict(num_clusters=state["num_clusters"], merged=state["merged"],
                     mean_cut_size=state["mean_cut_size"], fitted_clusters=counts[:, 0],
                     empty_clusters=counts[:, 1], diverged=counts[:, 2])
        if self.block > 1:
            stats["pooled"] = state["pool"].astype(jnp.int32)
        return out, var, stats

    def _pooled_fits(self, state) -> tuple[Float[Array, "P C K"], Bool[Array, "P C"]]:
        """Each pixel's CV coefficients from its block's statistics with its own samples left out,
        and where they are used (module doc, 11): (coefficients (P, C, K), use (P, C))."""
        B2 = self.block ** 2
        own = jax.tree_util.tree_map(lambda a: a[:, 0], state["stats"])                 # (P, C, ...)
        pool = state["pool"]
        grouped = lambda a: a.reshape((-1, B2) + a.shape[1:])  # noqa: E731
        total = jax.vmap(block_total)(jax.tree_util.tree_map(grouped, own), grouped(pool))
        total = jax.tree_util.tree_map(lambda a: jnp.repeat(a, B2, axis=0), total)       # (P, C, ...)
        rest = jax.vmap(leave_out)(total, own)
        rest = jax.tree_util.tree_map(lambda r, t: jnp.where(pool.reshape((-1,) + (1,) * (r.ndim - 1)), r, t),
                                      rest, total)
        alpha = self.alpha.astype(own.mean_y.dtype)
        if self.solver == "ls":
            coeffs = jax.vmap(lambda r: solve_ls(r, self.ridge))(rest)
        else:   # the pixels' own SGD fits (each on its own samples), averaged over the block but the pixel
            c, bad = jax.vmap(lambda s, cf: sgd_guard(s, cf, alpha))(own, state["coeffs"][:, 0])
            w = jnp.where(pool[:, None] & ~bad, own.n, 0.0)                               # (P, C)
            wc = w[..., None] * c
            sum_w = jnp.repeat(jnp.sum(grouped(w), axis=1), B2, axis=0)
            sum_wc = jnp.repeat(jnp.sum(grouped(wc), axis=1), B2, axis=0)
            coeffs = _safe_div(sum_wc - wc, (sum_w - w)[..., None])
        enough = rest.n >= max(self.min_samples, 1)
        # on the neighbours' samples the CV must lower the variance (their own fit: in sample for
        # them, but independent of this pixel's samples, so the choice keeps it unbiased)
        helps = jax.vmap(lambda r, cf: stats_residual_m2(r, cf, alpha))(rest, coeffs) <= rest.M_yy
        use = pool[:, None] & enough & helps
        return jnp.where(use[..., None], coeffs, 0.0), use

    def _coefficients(self, stats, st):
        """The fitted coefficients (H, C, K): LS from each half's statistics, or SGD's carried ones;
        0 (the plain mean) where the half has fewer than ``min_samples`` samples or its SGD fit
        diverged (`_regression.sgd_guard`, on the half's own samples); and diverged (H, C)."""
        if "pooled" in st:   # the block's fit, without this pixel's samples (`_pooled_fits`)
            return st["pooled"][None], jnp.zeros((1,) + st["pooled"].shape[:1], bool)
        c = jax.vmap(lambda s: solve_ls(s, self.ridge))(stats) if self.solver == "ls" else st["coeffs"]
        c = jnp.where((stats.n >= self.min_samples)[..., None], c, 0)
        if self.solver == "sgd":
            return jax.vmap(lambda s, cf: sgd_guard(s, cf, self.alpha.astype(cf.dtype)))(stats, c)
        return c, jnp.zeros(c.shape[:2], bool)

    def _finalize_pixel(self, st):
        """One pixel: (rgb (3,), variance (3,), [fitted, empty, diverged] cluster counts (3,)) (module doc)."""
        stats, V_eff = st["stats"], st["V_eff"]
        dt = V_eff.dtype
        em_all = st["emission"]
        N = jnp.sum(em_all.n)                                             # the pixel's samples
        n_h = stats.n                                                     # (H, C)
        n = jnp.sum(n_h, axis=0)
        alpha, (coeffs, diverged) = self.alpha.astype(dt), self._coefficients(stats, st)
        if self.allocation == "stratified":
            # Q = 2^⌊log2 N⌋ (a full net), exactly, from N's binary exponent: XLA's float64 log2 and
            # exp2 are inexact at powers of 2 (log2(8) = 2.9999999999999996 gave Q = 4 at N = 8).
            Q = jnp.ldexp(jnp.ones_like(N), jnp.frexp(jnp.maximum(N, 1))[1] - 1)
            cv_form = V_eff * Q >= 2 + 8 * jnp.finfo(dt).eps * Q
        else:
            cv_form = V_eff > 0
        if self.cross_fit:   # half h evaluated with the other half's fit
            other = coeffs[::-1]
            est_h = jax.vmap(lambda s, cf: stats_cv_estimate(s, cf, alpha))(stats, other)         # (H, C)
            est = _safe_div(jnp.sum(n_h * est_h, axis=0), n)
            m2_h = jax.vmap(lambda s, cf: stats_residual_m2(s, cf, alpha))(stats, other)
            r_h = stats.mean_y - alpha * jnp.sum(other * stats.mean_phi, -1)                      # (H, C)
            m2 = jnp.sum(m2_h, 0) + _safe_div(n_h[0] * n_h[1], n) * (r_h[1] - r_h[0]) ** 2
            fitted = cv_form & jnp.any((n_h[::-1] >= max(self.min_samples, 1)) & (n_h > 0), axis=0)
        else:
            s0 = jax.tree_util.tree_map(lambda a: a[0], stats)
            est = stats_cv_estimate(s0, coeffs[0], alpha)
            m2 = stats_residual_m2(s0, coeffs[0], alpha)
            fitted = cv_form & ((st["use"] & (n >= 1)) if "use" in st else (n >= max(self.min_samples, 1)))
        s2 = _safe_div(m2, n - 1)                                          # residual variance, ddof 1
        sum_y, sum_y2 = jnp.sum(stats.sum_y, 0), jnp.sum(stats.sum_y2, 0)
        sum_rgb = st["rgb_sum"]
        mean_rgb = _safe_div(sum_rgb, n[:, None])
        if self.allocation == "stratified":
            pi = V_eff * N
            # Divide only where the cluster has samples. Without any, every numerator below is a sum
            # over no sample, 0 for every π, so the value is the same and the derivative in π is 0;
            # dividing by a tiny positive π (V ≈ 1e-20 with floor = 0 and a large importance_power)
            # gave that derivative as 0 · ∞ = NaN (x / π² overflows in the quotient rule).
            pi_s = jnp.where(n > 0, pi, 0.0)
            F = jnp.where(cv_form, est, _safe_div(sum_y, pi_s))
            plain = jnp.where(cv_form[:, None], mean_rgb, _safe_div(sum_rgb, pi_s[:, None]))
            var = jnp.where(cv_form, _safe_div(s2, pi_s),                         # Eq. 10, n_c = N V_c
                            _safe_div(sum_y2 * jnp.maximum(1 - pi, 0.0), pi_s * pi_s))
            pooled, pool_var = _pool_variance(~cv_form & (n > 0), V_eff, n, sum_y, sum_y2, N)
            var = jnp.where(pooled & ~cv_form, 0.0, var)
        else:
            pool_var = 0.0
            P = _prob_any(V_eff, N)
            got = n >= 1
            P_s = jnp.where(got, P, 0.0)   # as above: the unused quotients of an empty cluster, NaN-free
            F = jnp.where(got, _safe_div(est, P_s), 0.0)
            plain = jnp.where(got[:, None], _safe_div(mean_rgb, P_s[:, None]), 0.0)
            var = jnp.where(got, _safe_div(_safe_div(est * est * (1 - P), P_s) + _safe_div(s2, n), P_s), 0.0)
        Y_est, plain = jnp.sum(F), jnp.sum(plain, axis=0)
        var_Y = jnp.sum(var) + pool_var
        Yp = luminance(plain)
        ok = Yp > jnp.finfo(dt).tiny
        ratio = jnp.where(ok, plain / jnp.where(ok, Yp, 1.0), 0.0)
        light = jnp.where(ok, ratio * Y_est, plain)
        if self.emission_cv:
            Le_mean, var_Le = emission_estimate(em_all, jnp.mean(st["Le_rep"], axis=0))
        else:
            m = moments_merge(*[jax.tree_util.tree_map(lambda a: a[h], em_all) for h in range(self.num_halves())]) \
                if self.cross_fit else jax.tree_util.tree_map(lambda a: a[0], em_all)
            Le_mean, var_Le = m.mean, m.variance_of_mean()
        counts = jnp.stack([jnp.sum(fitted), jnp.sum((V_eff > 0) & (n == 0)),
                            jnp.sum(fitted & jnp.any(diverged, axis=0))]).astype(jnp.int32)
        return light + Le_mean, var_Y * ratio ** 2 + var_Le, counts




def _from_args(a) -> MCV:
    if a.alpha == "optimal":
        raise SceneError("--alpha", "mcv takes a numeric --alpha (its CVs use a fixed weight), not 'optimal'")
    return MCV(order=1 if a.order == "auto" else a.order, solver=value(a, "solver"), lr=a.lr,
               rep_points=a.rep_points, max_cut=a.max_cut, threshold=a.threshold, max_clusters=a.max_clusters,
               allocation=a.allocation, cross_fit=bool(value(a, "cross_fit")), sampler=a.sampler, alpha=float(a.alpha),
               sgd_init=a.sgd_init, emission_cv=a.emission_cv, mis=a.mis, block=a.block)


option("rep_points", type=positive(int), default=16, help="representative points per pixel, a perfect square (default 16)")
option("max_cut", type=positive(int), default=16, help="light-cut size cap (default 16)")
option("threshold", type=float, default=0.02, help="light-cut error threshold, relative to the cut's importance (default 0.02)")
option("max_clusters", type=positive(int), default=None,
       help="cluster slots per pixel (default: the largest the image needs, found by a pre-pass)")
option("size_to_budget", action="store_true",
       help="with --spp: at most spp / (3 K) clusters per pixel, so that each expects the samples its fit needs "
            "(MCV.prepare(scene, spp=...); benchmarks/RESULTS.md: whether it helps)")
option("allocation", choices=ALLOCATIONS, default="stratified",
       help="samples per cluster: floor(V n) plus a random remainder (stratified, default), or each drawn by V")
option("sgd_init", only_with=("solver", "sgd"), choices=SGD_INITS, default="mean",
       help="--solver sgd: start each cluster's fit at its mean (default) or at 0 (the paper)")
option("emission_cv", action=argparse.BooleanOptionalAction, default=True,
       help="the rep points' emission as a control variate for the emission the camera sees (default on; "
            "--no-emission-cv: the plain mean)")
option("block", type=positive(int), default=1,
       help="side B of the blocks of B x B pixels that share one set of clusters and pool their fits, each pixel's "
            "CVs fitted on its block's samples without its own (default 1: per pixel, the paper's form)")
register("mcv", help="adaptive multiple control variates (Xu & Wang 2025)", build=_from_args,
         defaults={"solver": "sgd", "cross_fit": False},
         takes=("order", "solver", "lr", "alpha", "rep_points", "max_cut", "threshold", "max_clusters",
                "size_to_budget", "allocation", "sgd_init", "cross_fit", "emission_cv", "sampler", "mis", "block"),
         why_not={"light_sampler": "MCV picks a cluster by its weight and descends the light tree inside it"})
