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

from ..sampling import JITTER, LIGHT_CHOICE, LIGHT_POS
from ._basis import Basis, features
from ._mc import MC
from ._regression import DEFAULT_RIDGE, cv_estimate, fit_ls, optimal_alpha, sgd_fit

# Named groups of primary-sample dimensions a basis may span.
BASIS_DIMS = {
    "salaun": (LIGHT_CHOICE, LIGHT_POS.start),  # Salaün et al.: light-choice u and light u (2-D)
    "light": (LIGHT_CHOICE, LIGHT_POS.start, LIGHT_POS.start + 1),  # plus the second light coordinate
    "full": (JITTER.start, JITTER.start + 1, LIGHT_CHOICE, LIGHT_POS.start, LIGHT_POS.start + 1),
}
SOLVERS = ("ls", "sgd")
LUMINANCE = jnp.array([0.2126, 0.7152, 0.0722])  # linear Rec. 709
Y_EPSILON = 1e-12  # below this luminance of the mean, RGB falls back to the plain mean


def luminance(rgb: Float[Array, "... 3"]) -> Float[Array, "..."]:
    return rgb @ LUMINANCE.astype(rgb.dtype)


def rgb_from_luminance(mean_rgb, Y_est):
    """Paper §6: scale the mean colour so its luminance is the CV estimate; guard Y ≈ 0."""
    Y = luminance(mean_rgb)
    ok = jnp.abs(Y) > Y_EPSILON
    return jnp.where(ok[..., None], mean_rgb * (Y_est / jnp.where(ok, Y, 1.0))[..., None], mean_rgb)


class RMC(eqx.Module):
    """One polynomial CV per pixel (Salaün et al. 2022).

    order: polynomial total degree (static). basis_dims: "salaun" (2-D, default), "light" (3-D)
    or "full" (5-D, with the sub-pixel jitter). solver: "ls" (direct, ridge `ridge`) or "sgd"
    (optax SGD, learning rate `lr`, `passes` over the samples in batches of `batch_size`; the paper
    uses one pass at lr 0.01 from zero coefficients). alpha: a number (Salaün's default 1; traced,
    differentiable) or "optimal" (Cov/Var from the same samples). light_sampler and sampler as
    for `MC`.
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

    def __init__(self, order: int = 1, basis_dims: str = "salaun", solver: str = "ls", lr=0.01, passes: int = 1,
                 batch_size: int = 1, alpha=1.0, ridge: float = DEFAULT_RIDGE, light_sampler: str = "power",
                 sampler: str = "independent"):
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
        MC(light_sampler=light_sampler, sampler=sampler)  # validates both names
        self.order, self.basis_dims, self.solver = order, basis_dims, solver
        self.passes, self.batch_size, self.ridge = passes, batch_size, float(ridge)
        self.alpha_mode = "optimal" if isinstance(alpha, str) else "fixed"
        self.alpha = jnp.asarray(1.0 if isinstance(alpha, str) else alpha, jnp.float32)
        self.lr = jnp.asarray(lr, jnp.float32)
        self.light_sampler, self.sampler = light_sampler, sampler

    @property
    def basis(self) -> Basis:
        return Basis(len(BASIS_DIMS[self.basis_dims]), self.order)

    def fit(self, phi, Y):
        """Coefficients (1, K) for one pixel's features (S, K) and luminances (S,)."""
        cluster = jnp.zeros(Y.shape, jnp.int32)
        if self.solver == "ls":
            return fit_ls(phi, Y, cluster, 1, ridge=self.ridge)
        return sgd_fit(phi, Y, cluster, 1, lr=self.lr, passes=self.passes, batch_size=self.batch_size)

    def pixel(self, u, values):
        """One pixel: u (S, DIM), MC values (S, 3) -> (rgb (3,), variance (3,))."""
        basis = self.basis
        x = u[:, jnp.array(BASIS_DIMS[self.basis_dims])]
        phi = jax.vmap(features, in_axes=(None, 0))(basis, x)
        Y = luminance(values)
        c = self.fit(phi, Y)
        alpha = optimal_alpha(c, phi, Y) if self.alpha_mode == "optimal" else self.alpha
        est = cv_estimate(c, basis, phi, Y, alpha)[0]
        resid = Y - jnp.reshape(alpha, ()) * (phi @ c[0])
        S = Y.shape[0]
        var_Y = jnp.var(resid) * S / max(S - 1, 1) / S
        mean_rgb = values.mean(axis=0)
        # The colour ratio is treated as fixed: Var(rgb) ≈ Var(⟨F⟩*) (mean rgb / Y(mean rgb))².
        ratio = mean_rgb / jnp.maximum(luminance(mean_rgb), Y_EPSILON)
        return rgb_from_luminance(mean_rgb, est), var_Y * ratio**2

    def estimate(self, scene, pixels, u):
        P, S, _ = u.shape
        values = MC(light_sampler=self.light_sampler, sampler=self.sampler).sample_values(scene, pixels, u)
        rgb, var = jax.vmap(self.pixel)(u, values.reshape(P, S, 3))
        return rgb, var, {}
