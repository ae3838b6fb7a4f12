"""The emission control variate of MCV (beyond the paper): the emission the camera sees.

The rep points trace the centres of the M = k × k sub-pixel cells, so their emission is a
piecewise-constant control variate in the pixel-jitter dimensions, g(u) = Le(rep point of the cell
holding u[JITTER]), with the exact integral G = mean_m Le(rep point m) (equal cells, box filter).
α G + mean_s (Le_s − α g(u_s)) is unbiased for any fixed α and any sample distribution uniform over
the pixel; where an emitter is larger than a cell, the residual is nonzero only in the cells its
edge crosses. It targets the emitter-footprint noise that no light selection reduces.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._moments import Moments
from ._regression import _safe_div


def emission_cv(Le_rep: Float[Array, "M 3"], jitter: Float[Array, "S 2"]
                ) -> tuple[Float[Array, "S 3"], Float[Array, " 3"]]:
    """One pixel's emission control variate (module doc, 8): g(u_s) = Le of the rep point whose
    sub-pixel cell holds u_s[JITTER] (S, 3), and its exact integral over the pixel (3,)."""
    M = Le_rep.shape[0]
    k = int(round(M ** 0.5))
    ij = jnp.clip(jnp.floor(jitter * k).astype(jnp.int32), 0, k - 1)
    return Le_rep[ij[:, 1] * k + ij[:, 0]], jnp.mean(Le_rep, axis=0)   # `rep_offsets` order


def emission_estimate(em: Moments, Le_G: Float[Array, " 3"]) -> tuple[Float[Array, " 3"], Float[Array, " 3"]]:
    """(α G + mean(Le − α g), its variance estimate: the residual's sample variance / N) from the
    moments (H,) of x = [Le (3), g (3)] of H = 1 or 2 halves of the samples.

    α = Cov(Le, g) / Var(g) (Eq. 5, all channels pooled), clipped to [0, 1], 0 where g does not
    vary. It matters: where emitters are smaller than a sub-pixel cell, the cell centres' emission
    is a poor predictor and α = 1 added noise (measured on cornell-box:lights=1494). With one half
    α is the same-sample estimate (biased by O(1/N)); with two (cross_fit) each half is evaluated
    with the other half's α, which is unbiased for independent samples. g = 0 gives the plain mean."""
    M2 = em.M2
    ch = jnp.arange(3)
    cov, var_g, var_l = M2[:, ch, ch + 3], M2[:, ch + 3, ch + 3], M2[:, ch, ch]          # (H, 3)
    alpha = jnp.clip(_safe_div(jnp.sum(cov, -1), jnp.sum(var_g, -1)), 0.0, 1.0)          # (H,)
    a = alpha[::-1]                                               # half h uses the other half's α
    r_h = em.mean[:, :3] - a[:, None] * em.mean[:, 3:]                                   # (H, 3)
    m2_h = var_l - 2 * a[:, None] * cov + a[:, None] ** 2 * var_g
    N = jnp.sum(em.n)
    w = _safe_div(em.n, N)
    mean_r = jnp.sum(w[:, None] * r_h, 0)
    m2 = jnp.maximum(jnp.sum(m2_h, 0) + jnp.sum(em.n[:, None] * (r_h - mean_r) ** 2, 0), 0)
    return jnp.sum(w * a) * Le_G + mean_r, _safe_div(m2, N * (N - 1))
