"""Regression-based MC (Salaün et al. 2022): one polynomial control variate per pixel.

Per pixel, the primary samples u_i (jaxmcv.sampling) and the luminance Y_i of the MC sample values
f̂(u_i) (Eq. 23, the same integrand and light selection as `MC`) are regressed by a polynomial
g(u) = c·φ(u) in a shifted-Legendre basis over the chosen dimensions (Eqs. 6–8), by a direct
least-squares solve or by SGD. The estimate is Eq. 4,

    ⟨F⟩* = α G + mean_i (Y_i − α g(u_i)),     G = ∫ g = c_0,

and RGB follows the paper's §6: rgb = (mean rgb / Y(mean rgb)) · ⟨F⟩*, with the plain mean where
Y(mean rgb) ≈ 0. Order 0 reduces to MC (g is the sample mean).

Cross-fitting and the fit test (issue 30; both on by default). A pixel's samples are split into two
halves by the parity of their rank in its stream (over every pass; with the stratified sampler the
parity of the sample index, which is the stream it came from), and each half is corrected by
the CV fitted on the other: ⟨F⟩* = Σ_h (n_h / n) [α G_h̄ + mean_{i∈h}(Y_i − α g_h̄(u_i))], which is
unbiased for any fit when the two halves are independent: with ``sampler="independent"`` they
are, and with the stratified sampler (the default) they are two independently scrambled streams
(``replicates`` 2, `jaxmcv.sampling`: sample i is sample i div 2 of stream i mod 2), so each half is
stratified on its own and neither depends on the other's points. Cross-fitting alone does
not stop a firefly from growing: a spike H among the n_h samples of the fitting half pulls c' by
about (H / n_h) A⁻¹ φ'(u*) (A = XᵀX / n_h ≈ I), which adds about (H / n_h) ‖φ'(u*)‖ / √n_h̄ to the
other half's estimate, as large as the spike's own H / n at a corner of the cube. So a half's fit
is used only where it explains more of its own samples' variance than one sample can:

    n_h R²_h > T L,    R²_h = 1 − Σ_h (r − r̄)² / Σ_h (Y − Ȳ)²,
    L = max_u ‖φ'(u)‖² = Σ_{α≠0} Π_d (2α_d + 1),

since a lone spike moves its leverage, φ'(u*)ᵀ(XᵀX)⁻¹φ'(u*) ≈ ‖φ'(u*)‖² / n_h ≤ L / n_h, of the
half's sum of squares onto the fit (L = 6 for order 1 over 2 dims, 69 for order 3). T = 2
(``fit_test``, default) leaves a factor 2 for XᵀX / n_h ≠ I at small n_h; elsewhere the half's
coefficients are 0 and the other half gets its plain mean. The test reads only the fitting half,
so the estimate stays unbiased. At n_h ≤ T L it cannot pass (order 1: spp ≤ 24; order 3: spp ≤
276) and RMC is MC with its light sampler: `fit_warnings` says so. stats: ``cv_used`` (H, W), the
halves (0–2) whose CV was used. ``robust=True`` (LS only) makes each half's fit without that
half's largest Y, held out of the streamed statistics as it arrives (`_hold_largest`: a larger one
displaces it back in, so nothing is subtracted), and the test's bound is then T (K − 1), n R²'s
expectation for a fit of noise; the estimates and variances still use every sample.
``cross_fit=False`` (with fit_test 0) is Salaün et al.'s
same-sample fit, biased by O(1/n) and measured to amplify fireflies (benchmarks/RESULTS.md,
"Regression MC that does not amplify a firefly").
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..colour import luminance, rgb_from_luminance
from ..errors import SceneError
from ..sampling import JITTER, LIGHT_CHOICE, LIGHT_POS
from ._base import FINITE, POSITIVE, Estimator
from ._basis import Basis, features
from ._mc import MC
from .._argtypes import non_negative
from ._registry import option, positive, register, value
from ._regression import (DEFAULT_RIDGE, _safe_div, sgd_fit, sgd_guard, solve_ls, stats_cv_estimate, stats_init,
                          stats_optimal_alpha, stats_residual_m2, stats_update)

# Named groups of primary-sample dimensions a basis may span.
BASIS_DIMS = {
    "salaun": (LIGHT_CHOICE, LIGHT_POS.start),  # Salaün et al.: light-choice u and light u (2-D)
    "light": (LIGHT_CHOICE, LIGHT_POS.start, LIGHT_POS.start + 1),  # plus the second light coordinate
    "full": (JITTER.start, JITTER.start + 1, LIGHT_CHOICE, LIGHT_POS.start, LIGHT_POS.start + 1),
}
SOLVERS = ("ls", "sgd")
FIT_TEST = 2.0   # the default T of the fit test n_h R² > T L (module doc)


class RMC(Estimator):
    """One polynomial CV per pixel (Salaün et al. 2022), cross-fitted over two halves of its samples.

    order: polynomial total degree (static). basis_dims: "salaun" (2-D, default), "light" (3-D)
    or "full" (5-D, with the sub-pixel jitter). solver: "ls" (direct, ridge `ridge`, from the
    streamed statistics of every sample) or "sgd" (optax SGD in stream order, learning rate `lr`,
    batches of `batch_size`, from zero coefficients as in the paper, carried from pass to pass;
    `passes` > 1 repeats the epoch over the samples of one `accumulate`, so it needs the render in
    one call). alpha: a number (Salaün's default 1; traced, differentiable) or "optimal" (Cov/Var
    from the same samples). light_sampler, sampler and mis as for `MC` (with MIS the CV is fitted
    to the MIS-combined sample value). SGD steps are bounded (min(lr, 1/‖φ‖²)) and a diverged SGD
    fit (non-finite, or doubling the estimate's variance) falls back to the plain mean (`_regression`
    module doc); stats: ``diverged`` (H, W), 1 where that happened (always 0 for LS).
    cross_fit (default True): each half of a pixel's samples corrected by the other half's fit;
    fit_test T (default 2 with cross_fit, else 0; 0 turns it off): a half's fit is used only where
    n_h R²_h > T L (module doc). robust (LS only): each half's fit made without its largest sample,
    the test's bound T (K − 1). ``RMC(cross_fit=False)`` is the paper's same-sample form.
    """

    lr: Float[Array, ""]
    alpha: Float[Array, ""]
    order: int = eqx.field(static=True)
    cross_fit: bool = eqx.field(static=True)
    fit_test: float = eqx.field(static=True)
    robust: bool = eqx.field(static=True)
    basis_dims: str = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    passes: int = eqx.field(static=True)
    batch_size: int = eqx.field(static=True)
    alpha_mode: str = eqx.field(static=True)
    ridge: float = eqx.field(static=True)
    light_sampler: str = eqx.field(static=True)
    sampler: str = eqx.field(static=True)
    mis: str = eqx.field(static=True)

    def __init__(self, order: int = 1, basis_dims: str = "salaun", solver: str = "ls", lr=0.01, passes: int = 1,
                 batch_size: int = 1, alpha=1.0, ridge: float = DEFAULT_RIDGE, light_sampler: str = "power",
                 sampler: str = "stratified", mis: str = "auto", cross_fit: bool = True, fit_test: float | None = None,
                 robust: bool = False):
        if isinstance(order, bool) or not isinstance(order, int) or not 0 <= order <= 6:
            raise ValueError(f"order={order!r}; expected an integer 0..6")
        if basis_dims not in BASIS_DIMS:
            raise ValueError(f"basis_dims={basis_dims!r}; expected one of {', '.join(BASIS_DIMS)}")
        if solver not in SOLVERS:
            raise ValueError(f"solver={solver!r}; expected one of {', '.join(SOLVERS)}")
        for name, v in (("passes", passes), ("batch_size", batch_size)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r}; expected a positive integer")
        if isinstance(alpha, str) and alpha != "optimal":
            raise ValueError(f"alpha={alpha!r}; expected a number or 'optimal'")
        MC(light_sampler=light_sampler, sampler=sampler, mis=mis)  # validates the three names
        if not isinstance(cross_fit, (bool, np.bool_)):
            raise ValueError(f"RMC: cross_fit={cross_fit!r}; expected True or False")
        if fit_test is None:
            fit_test = FIT_TEST if cross_fit else 0.0
        if isinstance(fit_test, bool) or not isinstance(fit_test, (int, float)) or not 0 <= fit_test < np.inf:
            raise ValueError(f"RMC: fit_test={fit_test!r}; expected a finite number >= 0 (0: no test)")
        if fit_test > 0 and not cross_fit:
            raise ValueError(f"RMC: fit_test={fit_test!r} needs cross_fit=True: a test on the samples the CV "
                             "is applied to would bias the estimate")
        if not isinstance(robust, (bool, np.bool_)):
            raise ValueError(f"RMC: robust={robust!r}; expected True or False")
        if robust and not (cross_fit and solver == "ls"):
            raise ValueError("RMC: robust=True needs cross_fit=True and solver='ls' (a half's LS fit without its "
                             "largest sample)")
        self.cross_fit, self.fit_test, self.robust = bool(cross_fit), float(fit_test), bool(robust)
        self.order, self.basis_dims, self.solver = order, basis_dims, solver
        self.passes, self.batch_size, self.ridge = passes, batch_size, float(ridge)
        self.alpha_mode = "optimal" if isinstance(alpha, str) else "fixed"
        fd = jnp.result_type(float)  # the enabled default float (float64 under jax_enable_x64)
        self.alpha = jnp.asarray(1.0 if isinstance(alpha, str) else alpha, fd)
        self.lr = jnp.asarray(lr, fd)
        self.light_sampler, self.sampler, self.mis = light_sampler, sampler, mis

    def constructor_args(self) -> dict:
        args = super().constructor_args()
        return {**args, "alpha": "optimal"} if self.alpha_mode == "optimal" else args

    @property
    def basis(self) -> Basis:
        return Basis(len(BASIS_DIMS[self.basis_dims]), self.order)

    @property
    def domains(self) -> dict:
        return {"lr": POSITIVE, "alpha": FINITE}

    @property
    def stream_block(self) -> int:
        return self.batch_size if self.solver == "sgd" else 1

    @property
    def passes_ok(self) -> bool:
        return self.solver == "ls" or self.passes == 1

    def num_halves(self) -> int:
        return 2 if self.cross_fit else 1

    @property
    def replicates(self) -> int:
        """The cross-fit's halves as two independent streams with the stratified sampler (module doc)."""
        return 2 if self.cross_fit and self.sampler == "stratified" else 1

    @property
    def leverage_bound(self) -> float:
        """L = max_u ‖φ'(u)‖² = Σ_{α≠0} Π_d (2α_d + 1) (at the cube's corners): n_h R² of a fit
        that only one sample drives stays below about L (`fit_test`, module doc)."""
        return float(np.sum(np.prod(2 * self.basis.table + 1, axis=1)) - 1)

    @property
    def test_bound(self) -> float:
        """The fit test's n_h R² bound: T L, or with `robust` (the largest sample left out of the fit)
        T (K − 1), K − 1 being n R²'s expectation for a fit of noise (module doc)."""
        return self.fit_test * ((self.basis.num_coeffs - 1) if self.robust else self.leverage_bound)

    def fit_warnings(self, scene, spp: int, stats: dict | None = None) -> list[str]:
        """Where the fit test keeps RMC from using its CV (module doc): before a render, when it
        cannot pass at `spp` (each half has n_h ≤ ⌈spp / 2⌉ ≤ T L samples); after one (concrete
        `stats`), when fewer than half of the pixels' halves used their CV."""
        if self.fit_test <= 0:
            return []
        bound = self.test_bound
        what = (f"RMC order {self.order} uses a half's CV only where n R^2 > {bound:g} "
                + ("(fit_test x (K - 1), its fit made without the half's largest sample)" if self.robust else
                   f"(fit_test x {self.leverage_bound:g}, the basis's largest squared norm: the most one sample "
                   "can explain)"))
        fix = ("more spp, a lower order, or a lower fit_test use more fits (fit_test=0 uses every fit, "
               "cross_fit=False is the paper's same-sample form, which amplifies fireflies: benchmarks/RESULTS.md)")
        if stats is None:
            if (spp + 1) // 2 <= bound:
                return [f"{what}, but spp={spp} gives a half at most {(spp + 1) // 2} samples: no CV is used, the image "
                        f"is MC with light_sampler={self.light_sampler!r}; {fix}"]
            return []
        if "cv_used" not in stats or self.fit_warnings(scene, spp):   # said before the render
            return []
        used = np.asarray(stats["cv_used"])
        share = float(used.sum()) / max(2 * used.size, 1)
        if share < 0.5:
            return [f"{what}: at spp={spp} only {share:.1%} of the pixels' halves used their CV, the others are "
                    f"their plain mean; {fix}"]
        return []

    def init(self, scene, pixels):
        """State per pixel: `Stats` of (φ, Y) (one "cluster" per cross-fit half), Σ rgb, and the
        SGD coefficients (one set per half)."""
        P, K, H = pixels.shape[0], self.basis.num_coeffs, self.num_halves()
        dtype = jnp.result_type(float)
        stats = jax.vmap(lambda _: stats_init(H, K, dtype))(jnp.arange(P))
        state = dict(stats=stats, rgb_sum=jnp.zeros((P, 3), dtype), coeffs=jnp.zeros((P, H, K), dtype))
        if self.robust:   # each half's largest sample so far, held out of `stats` (module doc)
            state.update(top_y=jnp.full((P, H), -jnp.inf, dtype), top_phi=jnp.zeros((P, H, K), dtype))
        return state

    def accumulate(self, scene, state, pixels, batch):
        P, S, _ = batch.u.shape
        H = self.num_halves()
        values = MC(light_sampler=self.light_sampler, sampler=self.sampler, mis=self.mis).sample_values(
            scene, pixels, batch.u).reshape(P, S, 3)
        x = batch.u[:, :, jnp.array(BASIS_DIMS[self.basis_dims])]
        phi = jax.vmap(jax.vmap(features, in_axes=(None, 0)), in_axes=(None, 0))(self.basis, x)
        Y = luminance(values)
        valid = jnp.broadcast_to(batch.valid, (P, S))
        # a sample's half: the parity of its rank in the pixel's stream (all passes)
        held = jnp.sum(jnp.isfinite(state["top_y"]), axis=-1) if self.robust else 0
        before = (jnp.sum(state["stats"].n, axis=-1) + held).astype(jnp.int32)               # (P,)
        rank = jnp.cumsum(valid, axis=1, dtype=jnp.int32) - 1
        half = (before[:, None] + rank) % H                                                  # (P, S)
        if self.replicates == 2:   # the halves are the two streams (module doc): i mod 2
            half = jnp.broadcast_to(batch.index % 2, (P, S)).astype(half.dtype)
        out = {}
        if self.robust:
            out, valid_fit, (phi_old, y_old, displaced) = _hold_largest(state["top_y"], state["top_phi"], phi, Y,
                                                                        half, valid)
            stats = _update_pixels(state["stats"], phi, Y, half, valid_fit)
            stats = _update_pixels(stats, phi_old, y_old, jnp.broadcast_to(jnp.arange(H), (P, H)), displaced)
        else:
            stats = _update_pixels(state["stats"], phi, Y, half, valid)
        rgb_sum = state["rgb_sum"] + jnp.sum(jnp.where(valid[..., None], values, 0), axis=1)
        coeffs = state["coeffs"]
        if self.solver == "sgd":
            coeffs = jax.vmap(lambda f, y, h, m, c0: sgd_fit(f, y, h, H, lr=self.lr, passes=self.passes,
                                                             batch_size=self.batch_size, mask=m, coeffs0=c0))(
                phi, Y, half, valid, coeffs)
        return dict(stats=stats, rgb_sum=rgb_sum, coeffs=coeffs, **out)

    def finalize(self, scene, state, pixels):
        fit_stats = state["stats"]
        if self.robust:   # the fits without each half's largest sample; the estimates with all samples
            H = self.num_halves()
            halves = jnp.broadcast_to(jnp.arange(H), state["top_y"].shape)
            held = jnp.isfinite(state["top_y"])
            stats = _update_pixels(fit_stats, state["top_phi"], jnp.where(held, state["top_y"], 0), halves, held)
        else:
            stats = fit_stats
        rgb, var, diverged, used = jax.vmap(self._pixel)(stats, state["rgb_sum"], state["coeffs"], fit_stats)
        extra = {"diverged": diverged.astype(jnp.int32)}
        if self.fit_test > 0:
            extra["cv_used"] = used.astype(jnp.int32)
        return rgb, var, extra

    def _pixel(self, stats, rgb_sum, coeffs, fit_stats):
        """One pixel: (rgb (3,), variance (3,), diverged (), halves whose CV was used ()) from its
        statistics `stats` and those the fits are made on, `fit_stats` (the same but with `robust`;
        Eq. 4, paper §6; module doc for the cross-fit form and its test)."""
        c = solve_ls(fit_stats, self.ridge) if self.solver == "ls" else coeffs               # (H, K)
        alpha_of = lambda c: (stats_optimal_alpha(fit_stats, c) if self.alpha_mode == "optimal"  # noqa: E731
                              else jnp.broadcast_to(self.alpha, c.shape[:1]))
        diverged = jnp.zeros(c.shape[:1], bool)
        if self.solver == "sgd":   # the divergence fallback (`_regression.sgd_guard`)
            c, diverged = sgd_guard(stats, c, alpha_of(c))
        alpha = alpha_of(c)                                   # each on the samples its fit was made on
        used = jnp.ones(c.shape[:1], bool)
        if self.fit_test > 0:      # on the fit's own half only, so the other half's estimate stays unbiased
            r2 = 1 - _safe_div(stats_residual_m2(fit_stats, c, alpha), fit_stats.M_yy)
            used = (fit_stats.M_yy > 0) & (fit_stats.n * r2 > self.test_bound)
            c = jnp.where(used[:, None], c, 0)            # zero coefficients: the plain mean
        n_h = stats.n
        n = jnp.sum(n_h)
        if self.cross_fit:         # half h evaluated with the other half's fit
            other, a_o = c[::-1], alpha[::-1]
            est = _safe_div(jnp.sum(n_h * stats_cv_estimate(stats, other, a_o)), n)
            r_h = stats.mean_y - a_o * jnp.sum(other * stats.mean_phi, -1)
            m2 = jnp.sum(stats_residual_m2(stats, other, a_o)) + _safe_div(n_h[0] * n_h[1], n) * (r_h[1] - r_h[0]) ** 2
        else:
            est = stats_cv_estimate(stats, c, alpha)[0]
            m2 = stats_residual_m2(stats, c, alpha)[0]
        var_Y = _safe_div(m2, n * (n - 1))
        mean_rgb = _safe_div(rgb_sum, n)
        # The colour ratio is treated as fixed: Var(rgb) ≈ Var(⟨F⟩*) (mean rgb / Y(mean rgb))².
        ratio = mean_rgb / jnp.maximum(luminance(mean_rgb), jnp.finfo(mean_rgb.dtype).tiny)
        return rgb_from_luminance(mean_rgb, est), var_Y * ratio**2, jnp.any(diverged), jnp.sum(used & (n_h > 0))


# `stats_update` per pixel: statistics (P,), samples (P, n, ...) with their halves and mask (P, n)
_update_pixels = jax.vmap(lambda st, f, y, h, m: stats_update(st, f, y, h, None, m))


def _hold_largest(top_y, top_phi, phi, Y, half, valid):
    """Per pixel and half, the largest sample so far held out of the fit's statistics (`robust`):
    the batch's largest of the half replaces the held one when larger. Returns (the new held
    samples {top_y (P, H), top_phi (P, H, K)}, the batch's samples to add (P, S), and the displaced
    held samples (φ (P, H, K), y (P, H), mask (P, H)) to add as well). Exact: nothing is subtracted."""
    H = top_y.shape[1]
    in_h = valid[:, None, :] & (half[:, None, :] == jnp.arange(H)[None, :, None])              # (P, H, S)
    y_h = jnp.where(in_h, Y[:, None, :], -jnp.inf)
    i = jnp.argmax(y_h, axis=-1)                                                               # (P, H)
    cand = jnp.take_along_axis(y_h, i[..., None], axis=-1)[..., 0]
    take = cand > top_y
    cand_phi = jnp.take_along_axis(phi, i[..., None], axis=1)                                  # (P, H, K)
    held = jnp.any(take[..., None] & (jnp.arange(Y.shape[1]) == i[..., None]) & in_h, axis=1)  # (P, S)
    displaced = take & jnp.isfinite(top_y)
    new = dict(top_y=jnp.where(take, cand, top_y), top_phi=jnp.where(take[..., None], cand_phi, top_phi))
    return new, valid & ~held, (top_phi, jnp.where(displaced, top_y, 0), displaced)


def _from_args(a) -> RMC:
    if a.order == "auto":
        raise SceneError("--order", "'auto' is only available with --estimator mcv")
    cross_fit = bool(value(a, "cross_fit"))
    if a.fit_test is not None and a.fit_test > 0 and not cross_fit:
        raise SceneError("--fit-test", f"{a.fit_test:g} needs --cross-fit: a test on the samples the CV is applied "
                                       "to would bias the estimate")
    return RMC(order=a.order, solver=value(a, "solver"), lr=a.lr, passes=a.passes, alpha=a.alpha,
               light_sampler=a.light_sampler, sampler=a.sampler, mis=a.mis, cross_fit=cross_fit, fit_test=a.fit_test)


option("passes", only_with=("solver", "sgd"), type=positive(int), default=1,
       help="--solver sgd: passes over the samples (default 1)")
option("fit_test", type=non_negative, default=None,
       help=f"with --cross-fit: a half's CV is used only where n R^2 > T L, L the basis's largest squared norm "
            f"(T default {FIT_TEST:g}; 0: always; without --cross-fit 0)")
register("rmc", help="regression MC (Salaün et al. 2022)", build=_from_args,
         defaults={"solver": "ls", "cross_fit": True},
         takes=("order", "solver", "lr", "passes", "alpha", "cross_fit", "fit_test", "light_sampler", "sampler", "mis"))
