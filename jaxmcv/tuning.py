"""Tuning MCV's cluster weights by gradient: `tune` (`jaxmcv.tune`).

Why not the render's own gradient. ``importance_power`` γ (w ↦ w^γ in Eq. 25) and ``floor`` act
on the image through the allocation, how many of a pixel's S samples each cluster gets: a
discrete choice with no pathwise derivative. The gradient of a rendered image or of its variance
estimate with respect to them is therefore biased. `tune` minimises instead the analytic variance
of the estimator as a function of the cluster weights V(θ), with each cluster's residual variance
τ_c² estimated once from pilot renders. τ_c² does not depend on V: a cluster's samples are drawn
from its own conditional pmf whatever its weight. The variance model per pixel is

    stratified:  Var(θ) = Σ_c τ_c² / π_c + (Σ_{c∈G} I_c² / V_c − I_G² / V_G) / S
    random:      Var(θ) = Σ_c τ_c² / π_c + Σ_c I_c² q_c / (1 − q_c),   q_c = (1 − V_c)^S,

with π_c = S V_c the expected samples (Eq. 10, n_c = S V_c). The second terms are the price of a
random count. In the stratified allocation, G are the clusters of the Horvitz–Thompson form (below
two samples of a full net of Q = 2^⌊log2 S⌋, `_mcv`, laid out as one interval at the end of the
allocation's CDF), V_G and I_G their total weight and estimate: their samples are modelled as one
pool drawn in proportion to V, whose estimator
Σ y / (S V_c) has this variance (0 where I_c ∝ V_c; the net's stratification only lowers it), as
their counts are not independent (they share the pool's samples). In the random allocation's
conditional estimator a cluster gets no sample with probability q_c. Here
τ_c² is the sample variance of the CV residual y − α c·φ in cluster c (so ``alpha`` is tuned
through it) where the render will fit the cluster's CV (S V_c ≥ min_samples), else of y itself,
and I_c the cluster's estimate. The objective is the mean over pixels of
Var / (Î² + ε) ("relvar", with ε = 1e-2 as in the relMSE metric and Î the pixel's pilot estimate),
or of Var ("var"), averaged over the pilot keys. It is smooth in θ, and its gradient is exact.

The Neyman limit. For fixed τ, Σ_c τ_c² / (S V_c) with Σ_c V_c = 1 is least at V_c ∝ τ_c, where it
is (Σ_c τ_c)² / S. No weighting of the stratified estimator does better. `tune` reports this
limit next to the defaults' and the tuned objective, on the training keys and on held-out keys.

The check. The model is only as good as the pilots' τ²: a pilot that misses a cluster's rare
bright samples (fireflies) underrates it, and the weights then starve it. So `tune` renders the
default and the tuned estimator at `spp` on ``verify`` fresh keys and measures each pixel's
relative variance across them (var_k Y / (mean_k Y² + ε), Y the luminance). Where the tuned
weights render measurably worse (the mean paired difference over the pixels more than 2 standard
errors above 0) it warns with a `TuningWarning`; the figures are in ``history.measured``.

The pilots. τ_c² is estimated where the pilot gives cluster c samples, so the pilots allocate them
uniformly over the pixel's clusters (floor = 1): each gets about pilot_spp / C samples, also those
the final weights starve (a pilot at the default weights leaves them with none, and any stand-in
for their τ² then dominates the model). A cluster with fewer than two samples takes its pixel's
pooled τ². The model describes the light part of a pixel; the emission seen by the camera adds a
variance that no cluster weight changes.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _xla
from .colour import luminance
from .errors import RenderError, TuningWarning
from .estimators._mcv import MCV
from .estimators._regression import _safe_div, stats_mean
from .metrics import EPSILON
from .progressive import _init_image, _pass_image
from .model import for_jit as _for_jit
from ._rendering import check_key, check_render_args, default_tile, render
from .sampling import stream_seed

OBJECTIVES = ("relvar", "var")
# Each tunable parameter, unconstrained u ↦ its value, and back: γ > 0, floor in (0, 1), α free.
_TRANSFORMS = {
    "importance_power": (jnp.exp, jnp.log),
    "floor": (jax.nn.sigmoid, lambda v: jnp.log(v) - jnp.log1p(-v)),
    "alpha": (lambda u: u, lambda v: v),
}


@dataclasses.dataclass
class TuneHistory:
    """What `tune` did. ``train`` / ``held_out`` (steps + 1,): the objective at each step on the
    pilot keys it was tuned on and on fresh ones; ``params``: the values at each step; ``default``,
    ``neyman``: {"train", "held_out"} objectives of the starting weights and of the Neyman limit."""

    train: np.ndarray
    held_out: np.ndarray
    params: list[dict]
    default: dict
    neyman: dict
    objective: str
    spp: int
    measured: dict | None = None  # the check's renders (module doc): default, tuned, gain, z, keys


# The check warns when the tuned renders are worse than the defaults' by more than this many
# standard errors of the mean paired difference of the pixels' relative variances.
WORSE_Z = 2.0


class Pilot(eqx.Module):
    """Per pixel (P,) and cluster (P, C) statistics of one pilot render: the samples per cluster
    ``n``, CV residual second moments ``m2`` at ``alpha`` = 1 split as M_yy, M_φy·c, cᵀM_φφc so that
    any α can be applied, the cluster means ``ybar`` and ``gbar`` (of y and of c·φ), the CV integral
    ``c0`` and the cluster slots in use ``valid``."""

    n: jax.Array
    m_yy: jax.Array
    m_yg: jax.Array
    m_gg: jax.Array
    ybar: jax.Array
    gbar: jax.Array
    c0: jax.Array
    valid: jax.Array
    pixel: jax.Array   # (P,) bool: a real pixel (not a tile's padding)


def _pixel_pilot(mcv: MCV, st) -> tuple:
    """One pixel's cluster statistics (C,) from its render state (halves pooled, each half's
    residuals taken against the coefficients `finalize` uses for it)."""
    stats = st["stats"]
    coeffs, _ = mcv._coefficients(stats, st)   # (H, C, K), 0 where unfitted or diverged
    coeffs = coeffs[::-1] if mcv.cross_fit else coeffs
    n_h = stats.n                                                           # (H, C)
    n = jnp.sum(n_h, 0)
    pool = lambda a: _safe_div(jnp.sum(n_h * a, 0), n)  # noqa: E731  (the halves' sample-weighted mean)
    m_yy = jnp.sum(stats.M_yy, 0)
    m_yg = jnp.sum(jnp.sum(coeffs * stats.M_phiy, -1), 0)
    m_gg = jnp.sum(jnp.einsum("hck,hckl,hcl->hc", coeffs, stats.M_phiphi, coeffs), 0)
    ybar = pool(jax.vmap(stats_mean)(stats))
    gbar = pool(jnp.sum(coeffs * stats.mean_phi, -1))
    c0 = pool(coeffs[..., 0])
    return n, m_yy, m_yg, m_gg, ybar, gbar, c0, st["V_eff"] > 0


@_xla.jit(static_argnames=("spp", "tile"))
def _pilot(scene, mcv: MCV, seed, spp: int, tile: int) -> Pilot:
    num = scene.resolution[0] * scene.resolution[1]
    state = _init_image(scene, mcv, tile, refuse=False)
    state = _pass_image(scene, mcv, state, seed, jnp.int32(0), jnp.int32(spp), spp, tile, refuse=False)
    flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), state)
    out = jax.vmap(lambda st: _pixel_pilot(mcv, st))(flat)
    real = jnp.arange(out[0].shape[0]) < num
    return Pilot(*out, pixel=real)


def _tau2(pilot: Pilot, alpha) -> jax.Array:
    """τ_c² (P, C) at α: the residual sample variance; a cluster with < 2 pilot samples takes its
    pixel's pooled value (Σ m2 / Σ (n − 1) over the others)."""
    m2 = jnp.maximum(pilot.m_yy - 2 * alpha * pilot.m_yg + alpha**2 * pilot.m_gg, 0)
    ok = pilot.valid & (pilot.n >= 2)
    tau2 = _safe_div(m2, pilot.n - 1)
    pooled = _safe_div(jnp.sum(jnp.where(ok, m2, 0), -1), jnp.sum(jnp.where(ok, pilot.n - 1, 0), -1))
    return jnp.where(ok, tau2, jnp.where(pilot.valid, pooled[:, None], 0))


def cluster_estimates(pilot: Pilot, alpha) -> jax.Array:
    """I_c (P, C): each cluster's CV estimate α c₀ + ȳ − α ḡ (0 for unsampled clusters)."""
    return jnp.where(pilot.n > 0, alpha * pilot.c0 + pilot.ybar - alpha * pilot.gbar, 0)


def fitted_tau2(V, tau2_cv, tau2_plain, spp: int, min_samples: float):
    """τ_c² (P, C) of the render the model describes: the CV residual's where the cluster's expected
    samples S V_c reach the estimator's ``min_samples`` (per cross-fit half), else the plain
    variance of y, as a cluster with fewer samples is not fitted."""
    return jnp.where(jax.lax.stop_gradient(spp * V) >= min_samples, tau2_cv, tau2_plain)


def variance_model(V, tau2, I_c, spp: int, allocation: str):
    """The module doc's Var (P,) of each pixel's light estimate at weights V (P, C) (0: unused)."""
    use = V > 0
    Vs = jnp.where(use, V, 1)
    pi = spp * Vs
    var = jnp.sum(jnp.where(use, tau2 / pi, 0), -1)
    if allocation == "stratified":  # the Horvitz–Thompson clusters' count noise, as one pool
        Q = 2.0 ** np.floor(np.log2(spp))
        ht = use & (Vs * Q < 2)
        V_G = jnp.sum(jnp.where(ht, Vs, 0), -1)
        I_G = jnp.sum(jnp.where(ht, I_c, 0), -1)
        pooled = jnp.sum(jnp.where(ht, I_c**2 / Vs, 0), -1) - _safe_div(I_G**2, V_G)
        var = var + jnp.maximum(pooled, 0) / spp
    else:
        q = jnp.exp(spp * jnp.log1p(-jnp.minimum(Vs, 1 - 1e-7)))
        var = var + jnp.sum(jnp.where(use, I_c**2 * q / (1 - q), 0), -1)
    return var


def neyman_variance(tau2, spp: int):
    """(Σ_c τ_c)² / S (P,): the least stratified variance any weights give (module doc)."""
    return jnp.sum(jnp.sqrt(tau2), -1) ** 2 / spp


def _normalise(var, pilot: Pilot, alpha, objective: str):
    I = jnp.sum(cluster_estimates(pilot, alpha), -1)
    per = var / (I**2 + EPSILON) if objective == "relvar" else var
    w = pilot.pixel.astype(per.dtype)
    return jnp.sum(per * w) / jnp.sum(w)


def _with(mcv: MCV, values: dict) -> MCV:
    names = tuple(values)
    return eqx.tree_at(lambda m: tuple(getattr(m, k) for k in names), mcv,
                       tuple(jnp.asarray(values[k], jnp.result_type(float)) for k in names))


class VarianceObjective:
    """The module doc's objective J(θ) for `mcv` on `scene`, from pilot renders with `keys`.

    ``J(values)`` (jittable, differentiable) takes {name: value} of MCV's traced weights
    (importance_power, floor, alpha; the others keep mcv's values); `neyman` is the limit."""

    def __init__(self, scene, mcv: MCV, *, spp: int, keys, pilot_spp: int, objective: str = "relvar",
                 tile: int | None = None):
        self.scene, self.mcv, self.spp, self.objective = _for_jit(scene), mcv, int(spp), objective
        W, H = scene.resolution
        self.tile = min(int(tile or default_tile(W * H, pilot_spp)), W * H)
        uniform = _with(mcv, {"floor": 1.0})  # the pilots sample every cluster alike (module doc)
        self.pilots = [_pilot(self.scene, uniform, stream_seed(k), int(pilot_spp), self.tile) for k in keys]
        self.need = mcv.min_samples * mcv.num_halves()

    def weights(self, m: MCV, scene=None):
        """V (P, C) of every pixel's clusters under m's weights (differentiable in them)."""
        V = _init_image(self.scene if scene is None else scene, m, self.tile, refuse=False)["V_eff"]
        return V.reshape((-1,) + V.shape[2:])

    def evaluate(self, values: dict, pilots, scene):
        """J at `values` from `pilots` on `scene` (arguments, so that a jit takes them as inputs)."""
        m = _with(self.mcv, values)
        V = self.weights(m, scene)
        alpha = jnp.asarray(m.alpha, V.dtype)
        terms = [_normalise(variance_model(V, fitted_tau2(V, _tau2(p, alpha), _tau2(p, 0.0), self.spp, self.need),
                                           cluster_estimates(p, alpha), self.spp, self.mcv.allocation),
                            p, alpha, self.objective) for p in pilots]
        return sum(terms) / len(terms)

    def __call__(self, values: dict):
        return self.evaluate(values, self.pilots, self.scene)

    def neyman(self) -> float:
        """The objective at V_c ∝ τ_c (every CV fitted): the stratified estimator's limit."""
        alpha = jnp.asarray(self.mcv.alpha)
        terms = [_normalise(neyman_variance(_tau2(p, alpha), self.spp), p, alpha, self.objective)
                 for p in self.pilots]
        return float(sum(terms) / len(terms))


def measured_relvar(scene, estimators, *, spp: int, keys, tile: int | None = None) -> list[np.ndarray]:
    """Per estimator, each pixel's relative variance across renders with `keys` (P,): var_k Y /
    (mean_k Y² + ε) of the luminance Y, ddof 1 (needs ≥ 2 keys)."""
    run = _xla.jit(lambda m, k: luminance(render(scene, m, spp=spp, key=k, tile=tile).rgb))
    out = []
    for est in estimators:
        ys = np.stack([np.asarray(run(est, k), np.float64).ravel() for k in keys])
        out.append(ys.var(0, ddof=1) / (ys.mean(0) ** 2 + EPSILON))
    return out


def check_gain(scene, default: MCV, tuned: MCV, *, spp: int, keys, predicted: float, tile=None) -> dict:
    """The module doc's check: renders of both on `keys`; a `TuningWarning` if the tuned one is
    measurably worse. Returns {default, tuned (mean relvars), gain (default ÷ tuned), z, keys}."""
    r_d, r_t = measured_relvar(scene, (default, tuned), spp=spp, keys=keys, tile=tile)
    d = r_t - r_d
    se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("inf")
    z = float(np.mean(d) / se) if se > 0 else 0.0
    m = {"default": float(np.mean(r_d)), "tuned": float(np.mean(r_t)),
         "gain": float(np.mean(r_d) / np.mean(r_t)) if np.mean(r_t) > 0 else float("inf"), "z": z,
         "keys": len(keys)}
    if z > WORSE_Z:
        warnings.warn(
            f"tune: the tuned weights render worse than the defaults on {len(keys)} fresh keys (relative variance "
            f"{m['tuned']:.3g} against {m['default']:.3g}, {z:.1f} standard errors), though the variance model "
            f"predicted a {predicted:.3g}x gain: the pilots' cluster variances miss what the renders see (rare "
            "bright samples?). Raise pilot_spp or the number of keys, or keep the defaults (history.measured)",
            TuningWarning, stacklevel=3)
    return m


def tune(scene, estimator: MCV, *, params=("importance_power", "floor"), objective: str = "relvar",
         spp: int = 64, steps: int = 50, keys=None, held_out=None, optimizer=None, pilot_spp: int | None = None,
         verify: int = 8, tile: int | None = None, progress: bool = False) -> tuple[MCV, TuneHistory]:
    """Tune an MCV's traced weights for renders of `scene` at `spp` (module doc).

    Args:
      estimator: the MCV to start from (its other settings are kept; `prepare` is applied).
      params: names among "importance_power", "floor", "alpha".
      objective: "relvar" (mean Var / (Î² + ε), the relMSE a render of `spp` is expected to reach)
        or "var".
      spp: the samples per pixel of the renders the weights are tuned for (S in the model).
      steps: optimiser steps. keys / held_out: the pilot renders' PRNG keys to tune on and to judge
        on (default: 2 keys each, independent). optimizer: an optax transformation (default
        adam(0.05)) acting on the unconstrained parameters (log γ, logit floor, α).
      pilot_spp: samples per pixel of each pilot render (default 4 × spp, four times the renders' own; module doc).
      verify: renders per estimator at `spp` on fresh keys to check the model's gain (module doc;
        0: no check, else ≥ 2).
    Returns the tuned MCV and a `TuneHistory` (``measured``: the check's figures, or None).
    """
    if not isinstance(estimator, MCV):
        raise RenderError(f"tune: estimator must be a jaxmcv.MCV, got {estimator!r}")
    if estimator.block > 1:
        raise RenderError(f"tune: MCV(block={estimator.block}) pools each pixel's fit over its block, which the "
                          "tuning model (one pixel's own fits) does not describe yet: tune MCV(block=1), or sweep "
                          "the block form's weights with jaxmcv.sweep")
    params = (params,) if isinstance(params, str) else tuple(params)
    bad = [p for p in params if p not in _TRANSFORMS]
    if not params or bad:
        raise RenderError(f"tune: params={params!r}; expected some of {', '.join(_TRANSFORMS)}")
    if objective not in OBJECTIVES:
        raise RenderError(f"tune: objective={objective!r}; expected one of {', '.join(OBJECTIVES)}")
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 0:
        raise RenderError(f"tune: steps={steps!r}; expected an integer >= 0")
    if not isinstance(verify, (int, np.integer)) or isinstance(verify, bool) or verify < 0 or verify == 1:
        raise RenderError(f"tune: verify={verify!r}; expected 0 (no check) or a number of renders >= 2")
    pilot_spp = 4 * spp if pilot_spp is None else pilot_spp
    check_render_args(scene, spp, tile, estimator)
    check_render_args(scene, pilot_spp, tile, estimator)
    if estimator.per_light(scene) and set(params) & {"importance_power", "floor"}:
        if scene.extra_lights is None:
            raise RenderError(f"tune: {scene.info.source} has {scene.num_lights} lights, MCV's per-light regime, "
                              "where every light is a cluster of weight 1/N: importance_power and floor do nothing")
        raise RenderError(f"tune: {scene.info.source} has {scene.num_lights} area lights, MCV's per-light regime, and "
                          f"{scene.extra_lights.count} infinite, distant, point or spot lights: every light is a cluster "
                          "of fixed weight (module doc of estimators._mcv, 10), so importance_power and floor do nothing")
    split = jax.random.split(jax.random.key(0x7E57), 4)
    keys = list(split[:2]) if keys is None else list(keys)
    held_out = list(split[2:]) if held_out is None else list(held_out)
    for k in keys + held_out:
        check_key(k)
    if not keys or not held_out:
        raise RenderError("tune: keys and held_out must each hold at least one PRNG key")
    mcv = estimator.prepare(scene)
    J = {which: VarianceObjective(scene, mcv, spp=spp, keys=ks, pilot_spp=pilot_spp, objective=objective, tile=tile)
         for which, ks in (("train", keys), ("held_out", held_out))}
    fwd = {k: _TRANSFORMS[k][0] for k in params}
    u = {k: _TRANSFORMS[k][1](jnp.asarray(getattr(mcv, k), jnp.result_type(float))) for k in params}
    to_values = lambda u: {k: fwd[k](v) for k, v in u.items()}  # noqa: E731
    f = _xla.jit(lambda u, pilots, sc: J["train"].evaluate(to_values(u), pilots, sc))
    train_loss = _xla.jit(jax.value_and_grad(f))
    sc = _for_jit(scene)
    opt = optimizer if optimizer is not None else optax.adam(0.05)
    opt_state = opt.init(u)
    train, held, history = [], [], []
    steps_iter = range(steps + 1)
    if progress:
        from tqdm.auto import tqdm

        steps_iter = tqdm(steps_iter, desc="tune", leave=False)
    for _ in steps_iter:
        value, grad = train_loss(u, J["train"].pilots, sc)
        train.append(float(value))
        held.append(float(f(u, J["held_out"].pilots, sc)))
        history.append({k: float(v) for k, v in to_values(u).items()})
        if len(train) > steps:
            break
        if not all(bool(jnp.isfinite(g)) for g in grad.values()):
            raise RenderError(f"tune: the objective's gradient is not finite at {history[-1]} (please report)")
        updates, opt_state = opt.update(grad, opt_state, u)
        u = optax.apply_updates(u, updates)
    tuned = _with(mcv, to_values(u))
    measured = None
    if verify:
        fresh = list(jax.random.split(jax.random.key(0x5EED), verify))
        measured = check_gain(scene, mcv, tuned, spp=spp, keys=fresh, predicted=held[0] / held[-1], tile=tile)
    return tuned, TuneHistory(train=np.asarray(train), held_out=np.asarray(held), params=history,
                              default={"train": train[0], "held_out": held[0]},
                              neyman={"train": J["train"].neyman(), "held_out": J["held_out"].neyman()},
                              objective=objective, spp=int(spp), measured=measured)
