"""Regression control variates for one pixel: C polynomial CVs (C = 1 is RMC, C > 1 is MCV).

A sample is (φ_i, y_i, cluster_i): the basis features of its primary sample u_i (see `_basis`), the
integrand value f̂(u_i) and the stratum / light cluster it was drawn in. Every function here is a
kernel for ONE pixel, pure and jitted (C, passes, batch sizes and `refine` are static arguments;
K and n come from the shapes); callers vmap them over pixels. Nothing NaNs on degenerate input.

- Fit (Eqs. 6–8): minimise the sample residual ⟨R⟩(c) = 1/n Σ (y_i − c·φ_i)² per cluster, either by
  the normal equations from streamed sufficient statistics (`Stats`, `solve_ls`) or by SGD (`sgd_fit`).
- Estimate (Eqs. 4, 14, with G = ∫g = c[0]): ⟨F_c⟩* = α_c G_c + mean_{i∈c}(y_i − α_c g_c(u_i)).
  The per-cluster results are combined by the caller as Σ_c v_c ⟨F_c⟩* (Eq. 16).
- α: 1 (Salaün et al.'s default) or the sample estimate Cov(y, g)/Var(g) (Eq. 5, 15).
- Bias: fitting and evaluating on the same samples is slightly biased (paper §7); `crossfit_estimate`
  fits on one half of each cluster's samples and evaluates on the other, then swaps.

Ridge rule (`solve_ls`). The fit has an unpenalised intercept (φ_0 = 1 in `Basis`): with the centred
moments A = Cov(φ'), b = Cov(φ', y) of the non-constant features φ' (weighted, from `Stats`) we
solve (A + λ s I) c' = b, s = tr(XᵀX/W)/K, by Cholesky (`_cholesky`, plain jnp, no LAPACK), then
`refine` steps of c' ← c' + (A + λsI)⁻¹(b − A c') (iterated Tikhonov), and set c_0 = ȳ − c'·φ̄'. The
ridge is needed because A is singular whenever a cluster has fewer distinct samples than
coefficients (n < K, identical or collinear samples), where a plain Cholesky returns NaN. The scale
s makes λ relative to the data (independent of the units of φ and of the weights). An undetermined
fit shrinks towards the constant c = (ȳ, 0, …, 0), whose CV estimate is the plain mean (identical
samples give exactly the mean, not an arbitrary minimum-norm intercept). λ = 1e-4 keeps the float32
factorisation safely positive definite (λ/K ≫ ε); the refinement steps remove the ridge bias in
every well-determined direction (a factor (λ/(σ+λ))^(refine+1) for an eigenvalue σ of A), so exact
polynomial data is fitted to float precision, while directions with σ ≲ λ stay damped. y needs no
internal rescaling: the system is linear in y and A, s, λ do not depend on y, so scaling y scales c;
the moments are centred, and float32 holds (y − ȳ)² up to |y| ~ 1e19.

SGD step-size guard (`sgd_fit`, `sgd_fit_centred`). A plain SGD step on ½(c·φ − y)² with step η
changes that sample's own residual r to (1 − η‖φ‖²) r: it overshoots (flips the residual's sign)
once η‖φ‖² > 1 and grows it once η‖φ‖² > 2. In the orthonormal basis ‖φ‖² reaches Σ_k Π(2k_d + 1)
at the cube's corners (7 for RMC's default order 1 over 2 dims, 10 for MCV's order 1 over 3, 70 at
order 3 over 2, 131 at order 2 over 5), so unguarded steps overshoot from lr ≈ 0.1 and diverge
above. Each step is therefore taken with

    η_i = lr / max(1, lr ‖φ_i‖²) = min(lr, 1 / ‖φ_i‖²)

(‖φ'_i‖², the moving coefficients only, for `sgd_fit_centred`; for a batch, the cluster's mean
‖φ‖² over its samples in the batch, which bounds the largest eigenvalue of its Hessian): plain SGD
wherever lr ‖φ_i‖² ≤ 1 (bit for bit; at the paper's lr 0.01, for every basis with ‖φ‖² ≤ 100), and the
normalised-LMS step of step size 1 (the projection onto the sample's hyperplane c·φ_i = y_i, a
Kaczmarz step) where lr would overshoot. Every step is then a relaxed projection, which never
moves the coefficients away from any point that fits the sample, so no lr makes them grow without
bound; it is implemented as optax.sgd(lr) on the gradient divided by max(1, lr ‖φ_i‖²), and the
result stays differentiable in lr (d/d lr is 0 on the projected steps). Dividing by a running mean
of ‖φ‖² instead (power-normalised LMS) was not used: for this orthonormal basis E‖φ‖² = K
exactly, so it would only rescale lr by about 1/K (breaking the paper's lr 0.01) and still need
this bound for the samples with ‖φ_i‖² above the mean.

Divergence fallback (`sgd_guard`, applied by RMC and MCV to SGD fits). The CV estimate's variance
is s²_r / n, r = y − α c·φ, against s²_y / n for the plain mean, both estimated on the samples the
fit was made on. A cluster's fit is *diverged* when its coefficients are not finite, or when
Σ(r − r̄)² > 2 Σ(y − ȳ)² (``DIVERGED_RATIO``): the CV at least doubles the estimate's variance.
Its coefficients are then zeroed, which gives exactly the plain mean. Why 2 and not 1 ("the CV
made things worse"): SGD fits of a weak correlation from a few samples routinely land slightly
above 1 where the paper's setting is meant to work, and switching those to the mean would change
that estimator and make the image jump in lr; a step size out of range lands far above 2. The
switch is still a discontinuity in lr, at that boundary only. An LS fit (α = 1 or optimal) never qualifies:
it minimises Σ(r − r̄)², and c' = 0 is one candidate. The test uses the fit's own samples only
(with cross-fitting, the half it was fitted on), so cross-fitting stays unbiased.
"""

from __future__ import annotations

import functools
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._basis import Basis, integral
from ._order import stable_argsort_keys

__all__ = ["Stats", "stats_init", "stats_update", "stats_merge", "solve_ls", "fit_mask", "fit_ls",
           "sgd_fit", "sgd_fit_centred", "sgd_guard", "step_scale", "stats_residual_m2", "cv_estimate", "optimal_alpha", "stats_mean", "stats_cv_estimate",
           "stats_optimal_alpha", "crossfit_masks", "crossfit_estimate", "DEFAULT_RIDGE"]

DEFAULT_RIDGE = 1e-4
DIVERGED_RATIO = 2.0   # an SGD fit whose residuals vary more than this many times y's is diverged (module doc)


class Stats(eqx.Module):
    """Per-cluster sufficient statistics of a weighted sample stream, in centred form.

    n (C,): valid sample count; W (C,): Σw; mean_phi (C,K), mean_y (C,): weighted means;
    M_phiphi (C,K,K) = Σw(φ−φ̄)(φ−φ̄)ᵀ, M_phiy (C,K) = Σw(φ−φ̄)(y−ȳ), M_yy (C,) = Σw(y−ȳ)².
    Centred sums are merged with Chan et al.'s pairwise update, so identical samples give exactly
    zero (co)variance instead of the rounding noise of Σφφᵀ − nφ̄φ̄ᵀ. XtX, Xty, sum_y, sum_y2 are
    available as derived properties.
    """

    n: Float[Array, " C"]
    W: Float[Array, " C"]
    mean_phi: Float[Array, "C K"]
    mean_y: Float[Array, " C"]
    M_phiphi: Float[Array, "C K K"]
    M_phiy: Float[Array, "C K"]
    M_yy: Float[Array, " C"]

    @property
    def num_clusters(self) -> int:
        return self.mean_phi.shape[0]

    @property
    def num_coeffs(self) -> int:
        return self.mean_phi.shape[1]

    @property
    def XtX(self) -> Float[Array, "C K K"]:
        return self.M_phiphi + self.W[:, None, None] * self.mean_phi[:, :, None] * self.mean_phi[:, None, :]

    @property
    def Xty(self) -> Float[Array, "C K"]:
        return self.M_phiy + (self.W * self.mean_y)[:, None] * self.mean_phi

    @property
    def sum_y(self) -> Float[Array, " C"]:
        return self.W * self.mean_y

    @property
    def sum_y2(self) -> Float[Array, " C"]:
        return self.M_yy + self.W * self.mean_y ** 2


def stats_init(num_clusters: int, num_coeffs: int, dtype=None) -> Stats:
    """Empty statistics for C clusters and K coefficients (default float dtype unless given)."""
    C, K = num_clusters, num_coeffs
    z = lambda *shape: jnp.zeros(shape, dtype or jnp.result_type(float))
    return Stats(z(C), z(C), z(C, K), z(C), z(C, K, K), z(C, K), z(C))


def _valid(n: int, C: int, cluster, mask):
    """(valid (n,), cluster ids (n,) in range): padding, masked or out-of-range samples are invalid."""
    cl = jnp.zeros((n,), jnp.int32) if cluster is None else jnp.asarray(cluster)
    valid = (cl >= 0) & (cl < C)
    if mask is not None:
        valid = valid & jnp.asarray(mask, bool)
    return valid, jnp.where(valid, cl, 0)


def _safe_div(x, d):
    """x / d where d > 0, else 0 (with a gradient-safe denominator)."""
    ok = d > 0
    return jnp.where(ok, x / jnp.where(ok, d, 1), 0)


@jax.jit
def stats_merge(a: Stats, b: Stats) -> Stats:
    """Statistics of the union of two sample streams (Chan et al.'s pairwise centred update)."""
    W = a.W + b.W
    f = _safe_div(b.W, W)                                   # share of b
    d_phi, d_y = b.mean_phi - a.mean_phi, b.mean_y - a.mean_y
    h = a.W * f                                             # W_a W_b / W
    return Stats(
        n=a.n + b.n, W=W,
        mean_phi=a.mean_phi + f[:, None] * d_phi,
        mean_y=a.mean_y + f * d_y,
        M_phiphi=a.M_phiphi + b.M_phiphi + h[:, None, None] * d_phi[:, :, None] * d_phi[:, None, :],
        M_phiy=a.M_phiy + b.M_phiy + (h * d_y)[:, None] * d_phi,
        M_yy=a.M_yy + b.M_yy + h * d_y ** 2,
    )


@jax.jit
def stats_update(stats: Stats, phi: Float[Array, "B K"], y: Float[Array, " B"],
                 cluster: Int[Array, " B"] | None = None, weight: Float[Array, " B"] | None = None,
                 mask: Bool[Array, " B"] | None = None) -> Stats:
    """Add a batch of samples: two-pass centred segment sums by cluster, then `stats_merge`.

    weight defaults to 1; masked / padded entries and clusters outside [0, C) are ignored and may
    hold garbage (NaN, inf). Memory is O(B·K²) per call: stream long sample sets in batches.
    """
    C, dtype = stats.num_clusters, stats.mean_phi.dtype
    valid, cl = _valid(y.shape[0], C, cluster, mask)
    phi = jnp.where(valid[:, None], phi, 0).astype(dtype)
    y = jnp.where(valid, y, 0).astype(dtype)
    w = valid.astype(dtype) if weight is None else jnp.where(valid, weight, 0).astype(dtype)
    seg = lambda x: jax.ops.segment_sum(x, cl, num_segments=C)
    W = seg(w)
    mean_phi, mean_y = _safe_div(seg(w[:, None] * phi), W[:, None]), _safe_div(seg(w * y), W)
    d_phi = jnp.where(valid[:, None], phi - mean_phi[cl], 0)
    d_y = jnp.where(valid, y - mean_y[cl], 0)
    wd_phi = w[:, None] * d_phi
    batch = Stats(n=seg(valid.astype(dtype)), W=W, mean_phi=mean_phi, mean_y=mean_y,
                  M_phiphi=seg(wd_phi[:, :, None] * d_phi[:, None, :]), M_phiy=seg(wd_phi * d_y[:, None]),
                  M_yy=seg(w * d_y * d_y))
    return stats_merge(stats, batch)


def _cholesky(A: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Lower Cholesky factor of a small SPD matrix, column by column (left-looking), in plain jnp:
    NaN where A is not positive definite (as LAPACK's). Not jnp.linalg.cholesky: jaxlib's CPU
    LAPACK custom calls, run concurrently from several XLA threads on these tiny batched systems,
    left two threads blocked for good on a mutex in jaxlib/cpu/_lapack.so (tests/test_mcv.py hung
    in CI, jaxlib 0.10.2). n is K − 1 ≤ 83 here, and the loop is vectorised over the batch."""
    n = A.shape[-1]
    idx = jnp.arange(n)

    def column(j, L):
        v = A[:, j] - L @ L[j]                     # L's columns ≥ j are still 0
        d = jnp.sqrt(v[j])
        return L.at[:, j].set(jnp.where(idx >= j, v / d, 0))

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(A))


def _cho_solve(L: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """x = (L Lᵀ)⁻¹ b by forward then back substitution (plain jnp, see `_cholesky`)."""
    n = b.shape[-1]

    def fwd(i, z):
        return z.at[i].set((b[i] - L[i] @ z) / L[i, i])        # z's entries ≥ i are still 0

    def bwd(k, x):
        i = n - 1 - k
        return x.at[i].set((z[i] - L[:, i] @ x) / L[i, i])     # x's entries ≤ i are still 0

    z = jax.lax.fori_loop(0, n, fwd, jnp.zeros_like(b))
    return jax.lax.fori_loop(0, n, bwd, jnp.zeros_like(b))


def _solve_one(mean_phi, mean_y, M_phiphi, M_phiy, W, ridge, refine):
    """Ridge LS with an unpenalised intercept: c' from the centred system, c0 = ȳ − c'·φ̄'."""
    K = mean_phi.shape[-1]
    if K == 1:
        return mean_y[None]
    A, b = _safe_div(M_phiphi[1:, 1:], W), _safe_div(M_phiy[1:], W)       # Cov(φ'), Cov(φ', y)
    s = (jnp.trace(A) + jnp.sum(mean_phi ** 2)) / K                         # tr(XᵀX / W) / K
    s = jnp.where((s > 0) & jnp.isfinite(s), s, 1)
    L = _cholesky(A + ridge * s * jnp.eye(K - 1, dtype=A.dtype))
    c = _cho_solve(L, b)
    for _ in range(refine):                      # iterated Tikhonov: removes the ridge bias
        c = c + _cho_solve(L, b - A @ c)
    c = jnp.concatenate([(mean_y - c @ mean_phi[1:])[None], c])
    ok = (W > 0) & jnp.all(jnp.isfinite(c))
    return jnp.where(ok, c, 0)


@functools.partial(jax.jit, static_argnames=("refine",))
def solve_ls(stats: Stats, ridge: float = DEFAULT_RIDGE, refine: int = 2) -> Float[Array, "C K"]:
    """Least-squares coefficients per cluster (Eqs. 7–8), ridge rule in the module doc.

    Needs φ_0 ≡ 1 (as `Basis` has). A cluster without samples (or with a non-finite solve) gets
    coefficients 0, i.e. g = 0 and the CV estimate falls back to the plain mean (0).
    """
    return jax.vmap(_solve_one, in_axes=(0, 0, 0, 0, 0, None, None))(
        stats.mean_phi, stats.mean_y, stats.M_phiphi, stats.M_phiy, stats.W, ridge, refine)


def fit_mask(stats: Stats, min_samples: float) -> Bool[Array, " C"]:
    """Which clusters may be fitted: n_c ≥ min_samples (docs/design.md §2: about 3K); others use the mean."""
    return stats.n >= min_samples


@functools.partial(jax.jit, static_argnames=("num_clusters", "refine"))
def fit_ls(phi: Float[Array, "n K"], y: Float[Array, " n"], cluster: Int[Array, " n"] | None,
           num_clusters: int, mask: Bool[Array, " n"] | None = None,
           weight: Float[Array, " n"] | None = None, *, ridge: float = DEFAULT_RIDGE, refine: int = 2,
           min_samples: float = 0) -> Float[Array, "C K"]:
    """Direct LS fit of a sample set; clusters below `min_samples` get coefficients 0 (plain mean)."""
    stats = stats_update(stats_init(num_clusters, phi.shape[-1], jnp.result_type(phi, y)),
                         phi, y, cluster, weight, mask)
    return jnp.where(fit_mask(stats, min_samples)[:, None], solve_ls(stats, ridge, refine), 0)


@functools.partial(jax.jit, static_argnames=("num_clusters", "passes", "batch_size"))
def sgd_fit(phi: Float[Array, "n K"], y: Float[Array, " n"], cluster: Int[Array, " n"] | None,
            num_clusters: int, lr: float | Float[ArrayLike, ""] = 0.01, passes: int = 1,
            batch_size: int = 1, mask: Bool[Array, " n"] | None = None,
            coeffs0: Float[Array, "C K"] | None = None, min_samples: float = 0) -> Float[Array, "C K"]:
    """SGD (optax.sgd, step-size guard in the module doc) on ½(c·φ − y)² per sample, in stream
    order (Salaün et al.'s solver; plain SGD wherever lr‖φ‖² ≤ 1).

    The n samples are cut into consecutive batches of `batch_size` (the tail padded and masked); each
    step averages the loss over each cluster's own samples in the batch, so a sample only moves its
    own cluster's coefficients and batch_size = 1 is one update per sample (the paper: one pass,
    lr 0.01). Coefficients start at `coeffs0` (default 0), so a stream can be continued batch by batch.
    `lr` may be traced: the result is differentiable with respect to it. Clusters with fewer than
    `min_samples` valid samples get 0.
    """
    n, K = phi.shape
    C, B = num_clusters, batch_size
    dtype = jnp.result_type(phi, y)
    valid, cl = _valid(n, C, cluster, mask)
    phi = jnp.where(valid[:, None], phi, 0).astype(dtype)
    y = jnp.where(valid, y, 0).astype(dtype)
    opt = optax.sgd(lr)
    c0 = jnp.zeros((C, K), dtype) if coeffs0 is None else jnp.asarray(coeffs0, dtype)
    count = jax.ops.segment_sum(valid.astype(dtype), cl, num_segments=C)
    if B == 1:
        c = _sgd_per_sample(opt, lr, phi, y, cl, valid, c0, passes)
    else:
        c = _sgd_batched(opt, lr, phi, y, cl, valid, c0, passes, B)
    return jnp.where((count >= min_samples)[:, None], c, 0)


def step_scale(lr, phi2):
    """The guard's factor on the gradient, 1 / max(1, lr ‖φ‖²) (module doc): the step lr times it
    is min(lr, 1 / ‖φ‖²), so one step never overshoots the sample(s) it is taken on."""
    return 1 / jnp.maximum(1, lr * phi2)


def _sgd_per_sample(opt, lr, phi, y, cl, valid, c0, passes):
    """Batch 1: each cluster's SGD sees only its own samples, in stream order, so the clusters are
    run one after another over the samples sorted stably by cluster, with a (K,) carry reset to the
    cluster's coefficients at each cluster's first sample: O(n K) work instead of the O(n C K) of
    updating a (C, K) table per sample (the same updates, in the same order, per cluster)."""
    n, C = y.shape[0], c0.shape[0]
    order = stable_argsort_keys(cl, C)
    phi_s, y_s, cl_s, v_s = phi[order], y[order], cl[order], valid[order]
    first = jnp.concatenate([jnp.ones((1,), bool), cl_s[1:] != cl_s[:-1]])
    last = jax.ops.segment_max(jnp.arange(n), cl_s, num_segments=C)       # < 0 where no sample
    loss = lambda w, phi_i, y_i: 0.5 * (w @ phi_i - y_i) ** 2  # noqa: E731

    def step(w, x):
        phi_i, y_i, first_i, v_i, start_i = x
        w = jnp.where(first_i, start_i, w)
        g = jax.grad(loss)(w, phi_i, y_i) * step_scale(lr, phi_i @ phi_i).astype(w.dtype)
        updates, _ = opt.update(g, opt.init(w), w)  # SGD: no state
        w = jnp.where(v_i, optax.apply_updates(w, updates), w)
        return w, w

    def one_pass(c, _):
        _, ws = jax.lax.scan(step, jnp.zeros_like(c0[0]), (phi_s, y_s, first, v_s, c[cl_s]))
        return jnp.where((last >= 0)[:, None], ws[jnp.maximum(last, 0)], c), None

    return jax.lax.scan(one_pass, c0, None, length=passes)[0]


@functools.partial(jax.jit, static_argnames=("num_clusters",))
def sgd_fit_centred(phi: Float[Array, "n K"], y: Float[Array, " n"], cluster: Int[Array, " n"],
                    num_clusters: int, lr: float | Float[ArrayLike, ""], mask: Bool[Array, " n"],
                    coeffs0: Float[Array, "C K"], n0: Float[Array, " C"], sum0: Float[Array, " C"]
                    ) -> tuple[Float[Array, "C K"], Float[Array, " C"], Float[Array, " C"]]:
    """One SGD pass, batch 1, in stream order, with the intercept held at the running mean.

    For the k-th sample of a cluster (k counted over the whole stream: n0 samples came before),
    c_0 = ȳ_k, the mean of the cluster's first k samples, and the other coefficients take one
    optax.sgd step on ½(c·φ_k − y_k)² (step min(lr, 1/‖φ'_k‖²), the guard in the module doc,
    φ' = φ without φ_0). ȳ_k is the SGD step on c_0 with step size 1/k, the
    best-conditioned start a one-pass fit can have and a function of the stream alone, so a stream
    continued batch by batch (coeffs0, n0, sum0 carried) gives the same coefficients as one pass.
    Returns (coefficients (C, K), count (C,), running sum of y (C,)).
    """
    n, K = phi.shape
    C = num_clusters
    dtype = jnp.result_type(phi, y)
    valid, cl = _valid(n, C, cluster, mask)
    opt = optax.sgd(lr)
    order = stable_argsort_keys(cl, C)
    phi_s, y_s, cl_s, v_s = phi[order].astype(dtype), y[order].astype(dtype), cl[order], valid[order]
    first = jnp.concatenate([jnp.ones((1,), bool), cl_s[1:] != cl_s[:-1]])
    last = jax.ops.segment_max(jnp.arange(n), cl_s, num_segments=C)
    loss = lambda w, phi_i, y_i: 0.5 * (w @ phi_i - y_i) ** 2  # noqa: E731

    def step(carry, x):
        w, k, s = carry
        phi_i, y_i, first_i, v_i, w0, k0, s0 = x
        w, k, s = (jnp.where(first_i, w0, w), jnp.where(first_i, k0, k), jnp.where(first_i, s0, s))
        k1, s1 = k + 1, s + y_i
        w1 = w.at[0].set(s1 / k1)                                 # c_0 = ȳ_k
        g = jax.grad(loss)(w1, phi_i, y_i).at[0].set(0)          # the slopes only
        g = g * step_scale(lr, phi_i[1:] @ phi_i[1:]).astype(g.dtype)   # the guard: ‖φ'‖²
        updates, _ = opt.update(g, opt.init(w1), w1)
        w1 = optax.apply_updates(w1, updates)
        w, k, s = jnp.where(v_i, w1, w), jnp.where(v_i, k1, k), jnp.where(v_i, s1, s)
        return (w, k, s), (w, k, s)

    x = (phi_s, y_s, first, v_s, coeffs0.astype(dtype)[cl_s], n0.astype(dtype)[cl_s], sum0.astype(dtype)[cl_s])
    z = jnp.zeros((), dtype)
    _, (ws, ks, ss) = jax.lax.scan(step, (jnp.zeros((K,), dtype), z, z), x)
    has = (last >= 0)
    j = jnp.maximum(last, 0)
    return (jnp.where(has[:, None], ws[j], coeffs0), jnp.where(has, ks[j], n0), jnp.where(has, ss[j], sum0))


def _sgd_batched(opt, lr, phi, y, cl, valid, c0, passes, B):
    """Batches of B consecutive samples (tail padded and masked); each step averages each cluster's
    loss over its own samples in the batch. The guard (module doc) scales each cluster's gradient by
    `step_scale` of its mean ‖φ‖² in the batch, which bounds the largest eigenvalue of its Hessian."""
    n, C = y.shape[0], c0.shape[0]
    nb = -(-n // B)
    pad = nb * B - n
    padded = lambda x: jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1)).reshape((nb, B) + x.shape[1:])  # noqa: E731
    batches = (padded(phi), padded(y), padded(cl), padded(valid))

    def loss(c, batch):
        phi_b, y_b, cl_b, m_b = batch
        r = jnp.sum(c[cl_b] * phi_b, axis=-1) - y_b
        per_cluster = jax.ops.segment_sum(jnp.where(m_b, 0.5 * r * r, 0), cl_b, num_segments=C)
        count = jax.ops.segment_sum(m_b.astype(phi.dtype), cl_b, num_segments=C)
        return jnp.sum(_safe_div(per_cluster, count))

    def step(carry, batch):
        c, state = carry
        phi_b, _, cl_b, m_b = batch
        count = jax.ops.segment_sum(m_b.astype(phi.dtype), cl_b, num_segments=C)
        phi2 = _safe_div(jax.ops.segment_sum(jnp.where(m_b, jnp.sum(phi_b * phi_b, -1), 0), cl_b, num_segments=C), count)
        g = jax.grad(loss)(c, batch) * step_scale(lr, phi2).astype(c.dtype)[:, None]
        updates, state = opt.update(g, state, c)
        return (optax.apply_updates(c, updates), state), None

    def one_pass(carry, _):
        return jax.lax.scan(step, carry, batches)[0], None

    (c, _), _ = jax.lax.scan(one_pass, (c0, opt.init(c0)), None, length=passes)
    return c


@jax.jit
def sgd_guard(stats: Stats, coeffs: Float[Array, "C K"], alpha: Float[ArrayLike, "*C"] = 1.0
              ) -> tuple[Float[Array, "C K"], Bool[Array, " C"]]:
    """The divergence fallback (module doc): (coefficients (C, K) with every diverged cluster's
    zeroed, i.e. its plain mean, and diverged (C,)). `stats` must hold the samples the fit was made
    on; diverged: a non-finite coefficient (or α), or Σ(r − r̄)² > DIVERGED_RATIO · Σ(y − ȳ)² for
    r = y − α c·φ. Clusters that did not diverge are returned unchanged, bit for bit."""
    alpha = jnp.broadcast_to(jnp.asarray(alpha, coeffs.dtype), coeffs.shape[:1])
    finite = jnp.all(jnp.isfinite(coeffs), axis=-1) & jnp.isfinite(alpha)
    c = jnp.where(finite[:, None], coeffs, 0)
    m2 = stats_residual_m2(stats, c, jnp.where(finite, alpha, 0))
    diverged = ~finite | (m2 > DIVERGED_RATIO * stats.M_yy)
    return jnp.where(diverged[:, None], 0, c), diverged


def _per_cluster(C, cl, valid, *values):
    n = jax.ops.segment_sum(valid.astype(values[0].dtype), cl, num_segments=C)
    sums = [jax.ops.segment_sum(jnp.where(valid, v, 0), cl, num_segments=C) for v in values]
    return n, [_safe_div(s, n) for s in sums]


@jax.jit
def cv_estimate(coeffs: Float[Array, "C K"], basis: Basis, phi: Float[Array, "n K"],
                y: Float[Array, " n"], alpha: Float[ArrayLike, "*C"] = 1.0,
                cluster: Int[Array, " n"] | None = None,
                mask: Bool[Array, " n"] | None = None) -> Float[Array, " C"]:
    """Per-cluster CV estimate ⟨F_c⟩* = α G + mean_{i∈c}(y_i − α g(u_i)), G = ∫g = c[0] (Eqs. 4, 14).

    α multiplies G as well (Eq. 4), so the estimate is unbiased for any α fixed beforehand; for α = 1
    it is G + mean(y − g). Zero coefficients give the plain mean. A cluster without samples returns
    α G (zero when it was not fitted).
    """
    C = coeffs.shape[0]
    valid, cl = _valid(y.shape[0], C, cluster, mask)
    g = jnp.sum(coeffs[cl] * phi, axis=-1)
    _, (mean_y, mean_g) = _per_cluster(C, cl, valid, y, g)
    alpha = jnp.broadcast_to(jnp.asarray(alpha, coeffs.dtype), (C,))
    return alpha * integral(basis, coeffs) + mean_y - alpha * mean_g


def _alpha(cov, var, scale2):
    eps = jnp.finfo(var.dtype).eps
    ok = var > jnp.maximum((64 * eps) ** 2 * scale2, jnp.finfo(var.dtype).tiny)
    return jnp.where(ok, cov / jnp.where(ok, var, 1), 1)


@jax.jit
def optimal_alpha(coeffs: Float[Array, "C K"], phi: Float[Array, "n K"], y: Float[Array, " n"],
                  cluster: Int[Array, " n"] | None = None,
                  mask: Bool[Array, " n"] | None = None) -> Float[Array, " C"]:
    """α_c = Cov(y, g)/Var(g) over the cluster's samples (Eqs. 5, 15); 1 where Var(g) ≈ 0.

    Two-pass (centred) moments of g − c[0] (the constant does not change either moment and would
    only cost precision). Var(g) counts as zero below (64ε)² times the squared mean of g − c[0].
    Note: for a least-squares fit (with its intercept) on these same samples the residual is
    orthogonal to g, so this returns 1 up to the ridge; it matters for SGD fits and for a g fitted
    on other samples.
    """
    C = coeffs.shape[0]
    valid, cl = _valid(y.shape[0], C, cluster, mask)
    g = jnp.sum(coeffs[cl, 1:] * phi[:, 1:], axis=-1)
    _, (mean_y, mean_g) = _per_cluster(C, cl, valid, y, g)
    dy, dg = y - mean_y[cl], g - mean_g[cl]
    _, (cov, var) = _per_cluster(C, cl, valid, dy * dg, dg * dg)
    return _alpha(cov, var, mean_g ** 2)


@jax.jit
def stats_mean(stats: Stats) -> Float[Array, " C"]:
    """Plain (weighted) mean of y per cluster, Eq. 9; 0 for a cluster without samples."""
    return jnp.where(stats.W > 0, stats.mean_y, 0)


@jax.jit
def stats_cv_estimate(stats: Stats, coeffs: Float[Array, "C K"],
                      alpha: Float[ArrayLike, "*C"] = 1.0) -> Float[Array, " C"]:
    """`cv_estimate` from streamed statistics: α c[0] + ȳ − α c·φ̄ (α G for an empty cluster)."""
    alpha = jnp.broadcast_to(jnp.asarray(alpha, coeffs.dtype), coeffs.shape[:1])
    mean_g = jnp.where(stats.W > 0, jnp.sum(coeffs * stats.mean_phi, axis=-1), 0)
    return alpha * coeffs[:, 0] + stats_mean(stats) - alpha * mean_g


@jax.jit
def stats_optimal_alpha(stats: Stats, coeffs: Float[Array, "C K"]) -> Float[Array, " C"]:
    """`optimal_alpha` from streamed (weighted, centred) statistics: c'ᵀCov(φ', y) / c'ᵀCov(φ')c'."""
    W = stats.W
    c = coeffs[:, 1:]
    var = _safe_div(jnp.einsum("ck,ckl,cl->c", c, stats.M_phiphi[:, 1:, 1:], c), W)
    cov = _safe_div(jnp.sum(c * stats.M_phiy[:, 1:], -1), W)
    return _alpha(cov, var, jnp.sum(c * stats.mean_phi[:, 1:], -1) ** 2)


@jax.jit
def stats_residual_m2(stats: Stats, coeffs: Float[Array, "C K"], alpha: Float[ArrayLike, "*C"] = 1.0
                      ) -> Float[Array, " C"]:
    """Σ (r − r̄)² over each cluster's samples, r = y − α c·φ, from the centred moments:
    M_yy − 2α c·M_φy + α² cᵀ M_φφ c (clipped at 0 against rounding)."""
    alpha = jnp.broadcast_to(jnp.asarray(alpha, coeffs.dtype), coeffs.shape[:1])
    quad = jnp.einsum("ck,ckl,cl->c", coeffs, stats.M_phiphi, coeffs)
    m2 = stats.M_yy - 2 * alpha * jnp.sum(coeffs * stats.M_phiy, -1) + alpha ** 2 * quad
    return jnp.maximum(m2, 0)


@functools.partial(jax.jit, static_argnames=("num_clusters", "n"))
def crossfit_masks(cluster: Int[Array, " n"] | None, num_clusters: int, n: int,
                   mask: Bool[Array, " n"] | None = None) -> tuple[Bool[Array, " n"], Bool[Array, " n"]]:
    """Split each cluster's valid samples by the parity of their rank within the cluster.

    Returns (even, odd) masks: the halves differ by at most one sample in every cluster. Uses an
    (n, C) running count, so memory is O(n·C).
    """
    valid, cl = _valid(n, num_clusters, cluster, mask)
    onehot = (cl[:, None] == jnp.arange(num_clusters)) & valid[:, None]
    rank = jnp.take_along_axis(jnp.cumsum(onehot, axis=0), cl[:, None], axis=1)[:, 0] - 1
    even = valid & (rank % 2 == 0)
    return even, valid & ~even


def crossfit_estimate(fit: Callable, basis: Basis, phi: Float[Array, "n K"], y: Float[Array, " n"],
                      cluster: Int[Array, " n"] | None, num_clusters: int,
                      mask: Bool[Array, " n"] | None = None,
                      alpha: float | Float[ArrayLike, "*C"] | str = 1.0) -> Float[Array, " C"]:
    """Cross-fitted CV estimate per cluster: fit on one half, evaluate Eq. 14 on the other, swap.

    `fit(phi, y, cluster, mask) -> coeffs (C, K)` is any fitter (e.g. `fit_ls` or `sgd_fit` with
    its options bound). alpha="optimal" estimates α on the fitting half too, so each half's residual
    mean is independent of its CV (for an LS fit that α is 1, see `optimal_alpha`). The two estimates are averaged weighted by their sample counts,
    which keeps the result unbiased given the counts (0 for an empty cluster).
    """
    if isinstance(alpha, str) and alpha != "optimal":
        raise ValueError(f"crossfit_estimate: alpha must be a number, an array or 'optimal', got {alpha!r}")
    C = num_clusters
    halves = crossfit_masks(cluster, C, y.shape[0], mask)
    cl = jnp.zeros(y.shape, jnp.int32) if cluster is None else cluster
    total, weights = 0.0, []
    for fit_half, eval_half in (halves, halves[::-1]):
        coeffs = fit(phi, y, cl, fit_half)
        a = optimal_alpha(coeffs, phi, y, cl, fit_half) if isinstance(alpha, str) else alpha
        n_eval = jax.ops.segment_sum(eval_half.astype(coeffs.dtype), jnp.where(eval_half, cl, 0),
                                     num_segments=C)
        total = total + n_eval * cv_estimate(coeffs, basis, phi, y, a, cl, eval_half)
        weights.append(n_eval)
    return _safe_div(total, weights[0] + weights[1])
