"""Regression-based MC (Salaün et al. 2022): one polynomial control variate per pixel.

Per pixel, the primary samples u_i (jaxmcv.sampling) and the luminance Y_i of the MC sample values
f̂(u_i) (Eq. 23, the same integrand and light selection as `MC`) are regressed by a polynomial
g(u) = c·φ(u) in a shifted-Legendre basis over the chosen dimensions (Eqs. 6–8), by a direct
least-squares solve or by SGD. The estimate is Eq. 4,

    ⟨F⟩* = α G + mean_i (Y_i − α g(u_i)),     G = ∫ g = c_0,

and RGB follows the paper's §6: rgb = (mean rgb / Y(mean rgb)) · ⟨F⟩*, with the plain mean where
Y(mean rgb) ≈ 0. Order 0 reduces to MC (g is the sample mean).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..colour import luminance, rgb_from_luminance
from ..errors import SceneError
from ..sampling import JITTER, LIGHT_CHOICE, LIGHT_POS
from ._base import FINITE, POSITIVE, Estimator
from ._basis import Basis, features
from ._mc import MC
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


class RMC(Estimator):
    """One polynomial CV per pixel (Salaün et al. 2022), fitted on all of the pixel's samples.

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
    """

    lr: Float[Array, ""]
    alpha: Float[Array, ""]
    order: int = eqx.field(static=True)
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
                 sampler: str = "independent", mis: str = "none"):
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

    def init(self, scene, pixels):
        """State per pixel: `Stats` of (φ, Y) (one cluster), Σ rgb, and the SGD coefficients."""
        P, K = pixels.shape[0], self.basis.num_coeffs
        dtype = jnp.result_type(float)
        stats = jax.vmap(lambda _: stats_init(1, K, dtype))(jnp.arange(P))
        return dict(stats=stats, rgb_sum=jnp.zeros((P, 3), dtype), coeffs=jnp.zeros((P, 1, K), dtype))

    def accumulate(self, scene, state, pixels, batch):
        P, S, _ = batch.u.shape
        values = MC(light_sampler=self.light_sampler, sampler=self.sampler, mis=self.mis).sample_values(
            scene, pixels, batch.u).reshape(P, S, 3)
        x = batch.u[:, :, jnp.array(BASIS_DIMS[self.basis_dims])]
        phi = jax.vmap(jax.vmap(features, in_axes=(None, 0)), in_axes=(None, 0))(self.basis, x)
        Y = luminance(values)
        valid = jnp.broadcast_to(batch.valid, (P, S))
        stats = jax.vmap(lambda st, f, y, m: stats_update(st, f, y, None, None, m))(state["stats"], phi, Y, valid)
        rgb_sum = state["rgb_sum"] + jnp.sum(jnp.where(valid[..., None], values, 0), axis=1)
        coeffs = state["coeffs"]
        if self.solver == "sgd":
            coeffs = jax.vmap(lambda f, y, m, c0: sgd_fit(f, y, None, 1, lr=self.lr, passes=self.passes,
                                                          batch_size=self.batch_size, mask=m, coeffs0=c0))(
                phi, Y, valid, coeffs)
        return dict(stats=stats, rgb_sum=rgb_sum, coeffs=coeffs)

    def finalize(self, scene, state, pixels):
        rgb, var, diverged = jax.vmap(self._pixel)(state["stats"], state["rgb_sum"], state["coeffs"])
        return rgb, var, {"diverged": diverged.astype(jnp.int32)}

    def _pixel(self, stats, rgb_sum, coeffs):
        """One pixel: (rgb (3,), variance (3,), diverged ()) from its statistics (Eq. 4, paper §6)."""
        c = solve_ls(stats, self.ridge) if self.solver == "ls" else coeffs
        alpha_of = lambda c: stats_optimal_alpha(stats, c) if self.alpha_mode == "optimal" else self.alpha  # noqa: E731
        diverged = jnp.zeros((1,), bool)
        if self.solver == "sgd":   # the divergence fallback (`_regression.sgd_guard`)
            c, diverged = sgd_guard(stats, c, alpha_of(c))
        alpha = alpha_of(c)
        est = stats_cv_estimate(stats, c, alpha)[0]
        n = stats.n[0]
        var_Y = _safe_div(stats_residual_m2(stats, c, alpha)[0], n * (n - 1))
        mean_rgb = _safe_div(rgb_sum, n)
        # The colour ratio is treated as fixed: Var(rgb) ≈ Var(⟨F⟩*) (mean rgb / Y(mean rgb))².
        ratio = mean_rgb / jnp.maximum(luminance(mean_rgb), jnp.finfo(mean_rgb.dtype).tiny)
        return rgb_from_luminance(mean_rgb, est), var_Y * ratio**2, diverged[0]


def _from_args(a) -> RMC:
    if a.order == "auto":
        raise SceneError("--order", "'auto' is only available with --estimator mcv")
    return RMC(order=a.order, solver=value(a, "solver"), lr=a.lr, passes=a.passes, alpha=a.alpha,
               light_sampler=a.light_sampler, sampler=a.sampler, mis=a.mis)


option("passes", only_with=("solver", "sgd"), type=positive(int), default=1,
       help="--solver sgd: passes over the samples (default 1)")
register("rmc", help="regression MC (Salaün et al. 2022)", build=_from_args, defaults={"solver": "ls"},
         takes=("order", "solver", "lr", "passes", "alpha", "light_sampler", "sampler", "mis"))
