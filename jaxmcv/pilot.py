"""Choosing the CVs' polynomial order per scene from a pilot pass: a model only as rich as the
scene requires, since each coefficient costs samples to fit.

The rule. For each candidate order k, render the scene once with ``pilot_spp`` samples per pixel
using the cross-fit form of the estimator (``cross_fit=True``: every cluster's residuals are
evaluated out of sample, so the estimator's own per-pixel variance estimate is not flattered by
over-fitting, which the same-sample residuals are, more so the more coefficients K has). Score it by

    cost_k = relvar_k · t_k,   relvar_k = mean over pixels and channels of Var̂ / (L̂² + ε)

with Var̂ the render's variance estimate (with the stratified sampler, the default, a conservative
one whose excess depends on the integrand rather than on the order, so it ranks the orders as
the true variance would only as far as that excess is the same for each: benchmarks/RESULTS.md,
"Calibration of the variance estimates"), L̂ its pixel estimate, ε = 1e-2 (the relMSE metric's),
and t_k the wall time of the compiled render (compilation excluded). relvar · t is the inverse of
the Monte Carlo efficiency (docs/design.md §5), so the chosen order is the one expected to reach the lowest
error at equal time. Ties (within ``tolerance``) go to the lower order: fewer coefficients,
smaller state, less compilation.

The pilot must be taken at the spp of the final render: a CV is only fitted when its cluster has
≥ min_samples_factor · K samples, so a higher order is fitted in fewer clusters at low spp. The
pilot costs one compile and four renders per candidate; it pays off for long renders or when one
scene is rendered many times.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from ._rendering import compile_render
from .metrics import EPSILON


@dataclasses.dataclass(frozen=True)
class PilotRow:
    order: int
    relvar: float   # mean Var̂ / (L̂² + ε) of the pilot render
    seconds: float  # its render time, compilation excluded
    cost: float     # relvar · seconds (lower is better)


def choose_order(scene, mcv, *, key, pilot_spp: int = 64, orders=(0, 1, 2), tolerance: float = 0.05
                 ) -> tuple[int, list[PilotRow]]:
    """The order of ``orders`` with the lowest pilot relvar · time (module doc), and the table.

    mcv: an `MCV` whose other settings are kept; key: the pilot's PRNG key (use one independent of
    the final render's). Returns (order, rows). Raises ValueError for an empty or invalid list.
    """
    orders = tuple(orders)
    if not orders or any(not isinstance(k, int) or isinstance(k, bool) or not 0 <= k <= 6 for k in orders):
        raise ValueError(f"choose_order: orders={orders!r}; expected a non-empty list of integers 0..6")
    if isinstance(pilot_spp, bool) or not isinstance(pilot_spp, int) or pilot_spp < 2:
        raise ValueError(f"choose_order: pilot_spp={pilot_spp!r}; the pilot compares variance estimates, "
                         f"which need at least 2 samples per pixel")
    rows = []
    mcv = mcv.prepare(scene)   # one cluster pre-pass for every order: the clusters do not depend on it
    for k in orders:
        est = with_order(mcv, k, cross_fit=True).prepare(scene)
        run, _ = compile_render(scene, est, spp=pilot_spp)
        run(jax.random.fold_in(key, 10**6)).rgb.block_until_ready()  # warm-up
        times = []
        for _ in range(3):  # the median of three: one timing on a busy machine is noise
            t0 = time.perf_counter()
            r = run(key)
            r.rgb.block_until_ready()
            times.append(time.perf_counter() - t0)
        seconds = float(np.median(times))
        rgb, var = np.asarray(r.rgb, np.float64), np.asarray(r.variance, np.float64)
        relvar = float(np.mean(var / (rgb**2 + EPSILON)))
        rows.append(PilotRow(k, relvar, seconds, relvar * seconds))
    return pick(rows, tolerance), rows


def pick(rows: list[PilotRow], tolerance: float = 0.05) -> int:
    """The lowest order whose cost is within (1 + tolerance) of the lowest cost."""
    best = min(r.cost for r in rows)
    return min(r.order for r in rows if r.cost <= best * (1 + tolerance))


def with_order(mcv, order: int, **changes):
    """`mcv` with another ``order`` and any other ``changes`` (`Estimator.replace`: re-validated)."""
    return mcv.replace(order=order, **changes)