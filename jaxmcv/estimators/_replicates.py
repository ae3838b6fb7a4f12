"""Independent replicates of any estimator: a variance estimate that is unbiased for every sampler.

The progressive stratified sampler places a pixel's samples jointly (one scrambled sequence), so
their spread overstates the error of their mean, by a factor that depends on the integrand and
grows with the spp (benchmarks/calibration.py). Randomised QMC estimates its error from
independent randomisations instead (Owen 1997; L'Ecuyer & Lemieux 2002): `Replicates(est, R)`
interleaves R independently scrambled streams (sample i is sample i div R of stream i mod R,
`jaxmcv.sampling`), runs `est` on each as if it were the only one, and returns

    L̂ = (1/R) Σ_r L̂_r,        Var(L̂) ≈ Σ_r (L̂_r − L̂)² / (R (R − 1)),

the mean of the R estimates and the sample variance of that mean. The L̂_r are independent and
identically distributed, so the variance estimate is unbiased whatever `est` and its sampler
(with `est`'s own estimate only as biased as it is: RMC's and MCV's same-sample fits), but it has
R − 1 degrees of freedom per pixel: a per-pixel interval from it is wide unless R is large, while
sums over pixels (relMSE estimates, `jaxmcv.sweep`'s calibration) average the noise away.

The price: each replicate's stream is 1/R of the samples, so a stratified sampler's nets are R
times coarser and its error grows (measured in RESULTS.md), and a fitted CV sees 1/R of the
samples. With the independent sampler MC's estimate is unchanged (the mean of all samples).

The state is the R states side by side on axis 1 (the leading P axis stays first, as the
protocol requires); the stats are the mean over replicates. spp (and every pass) is a multiple
of R, so each replicate gets the same number of samples.
"""

from __future__ import annotations

import inspect

import equinox as eqx
import jax
import jax.numpy as jnp

from ..errors import RenderError
from ._base import Batch, Estimator


def _stacked(state, R: int):
    """R copies of a state side by side on axis 1."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x[:, None], (x.shape[0], R) + x.shape[1:]), state)


class Replicates(Estimator):
    """`estimator` on R = `count` independent streams (module doc): its mean, and the variance
    of that mean from the spread of the R estimates. count ≥ 2."""

    estimator: Estimator
    count: int = eqx.field(static=True)
    sampler: str = eqx.field(static=True)   # the estimator's

    def __init__(self, estimator: Estimator, count: int = 4):
        if not isinstance(estimator, Estimator) or isinstance(estimator, Replicates):
            raise ValueError(f"Replicates: estimator must be a jaxmcv estimator (not itself replicated), "
                             f"got {estimator!r}")
        if not isinstance(count, int) or isinstance(count, bool) or count < 2:
            raise ValueError(f"Replicates: count must be an integer >= 2, got {count!r}")
        self.estimator, self.count, self.sampler = estimator, count, estimator.sampler

    @property
    def base(self) -> Estimator:
        return self.estimator

    @property
    def replicates(self) -> int:
        """count streams, each split as the estimator splits its own (RMC's cross-fit halves: two):
        sample i's stream, i mod (count · r), fixes both its replicate and the estimator's stream."""
        return self.count * self.estimator.replicates

    @property
    def stream_block(self) -> int:
        return self.count * self.estimator.stream_block

    @property
    def passes_ok(self) -> bool:
        return self.estimator.passes_ok

    @property
    def domains(self) -> dict:
        return self.estimator.domains

    @property
    def no_gradient(self) -> dict:
        return self.estimator.no_gradient

    def _with(self, estimator) -> "Replicates":
        return eqx.tree_at(lambda e: e.estimator, self, estimator)

    def guarded(self) -> "Replicates":
        return self._with(self.estimator.guarded())

    def refusing_gradients(self) -> "Replicates":
        return self._with(self.estimator.refusing_gradients())

    def needs_guard(self) -> bool:
        return self.estimator.needs_guard()

    def pixel_layout(self, resolution):
        return self.estimator.pixel_layout(resolution)

    @property
    def tile_group(self) -> int:
        return self.estimator.tile_group

    def prepare(self, scene, spp: int | None = None) -> "Replicates":
        """The estimator prepared for `scene` (and, where it sizes to a budget, for spp / R each)."""
        takes_spp = "spp" in inspect.signature(self.estimator.prepare).parameters
        inner = (self.estimator.prepare(scene, spp=spp // self.count) if spp is not None and takes_spp
                 else self.estimator.prepare(scene))
        return self._with(inner)

    def check(self, scene) -> None:
        self.estimator.check(scene)

    def check_budget(self, spp: int) -> None:
        if spp % self.count:
            raise RenderError(f"Replicates(count={self.count}): spp={spp} must be a multiple of the count, so "
                              f"that every replicate gets as many samples")
        self.estimator.check_budget(spp // self.count)

    def fit_warnings(self, scene, spp: int, stats: dict | None = None) -> list[str]:
        return self.estimator.fit_warnings(scene, spp // self.count, stats)

    def init(self, scene, pixels):
        return _stacked(self.estimator.init(scene, pixels), self.count)

    def accumulate(self, scene, state, pixels, batch: Batch):
        R = self.count
        P, S = batch.t.shape
        if S % R:
            raise RenderError(f"Replicates(count={R}): a batch of {S} samples is not a multiple of the count")

        shift = batch.index[0] % R   # position c of the batch holds replicate (i0 + c) mod R

        def split(x, axis):   # (..., S, ...) -> (R, ..., S / R, ...): slot r takes samples i ≡ r (mod R)
            x = jnp.moveaxis(x.reshape(x.shape[:axis] + (S // R, R) + x.shape[axis + 1:]), axis + 1, 0)
            return jnp.roll(x, shift, axis=0)

        sub = Batch(u=split(batch.u, 1), t=split(batch.t, 1), index=split(batch.index, 0) // R,
                    valid=split(batch.valid, 0))
        return jax.vmap(lambda st, b: self.estimator.accumulate(scene, st, pixels, b),
                        in_axes=(1, 0), out_axes=1)(state, sub)

    def finalize(self, scene, state, pixels):
        R = self.count
        rgb, _, stats = jax.vmap(lambda st: self.estimator.finalize(scene, st, pixels), in_axes=1)(state)
        mean = jnp.mean(rgb, axis=0)
        var = jnp.sum(jnp.square(rgb - mean), axis=0) / (R * (R - 1))
        return mean, var, {k: jnp.mean(v, axis=0) for k, v in stats.items()}

