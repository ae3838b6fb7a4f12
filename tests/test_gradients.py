"""Traced parameters: their domains enforced on the host and under jit (also after eqx.tree_at,
which bypasses the constructors' checks), finite jitted gradients with respect to each of them in
each estimator configuration, and MCV refusing a scene other than the one it was prepared for."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MCV, RMC
from jaxmcv.errors import RenderError

KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=32", resolution=(4, 4))


BAD = [  # (parameter, value, message): one per domain rule
    ("floor", 1.5, "MCV: floor must be a number in \\[0, 1\\]"),
    ("importance_power", -1.0, "MCV: importance_power must be a finite number >= 0"),
    ("lr", 0.0, "MCV: lr must be a finite number > 0"),
    ("alpha", float("nan"), "MCV: alpha must be a finite number"),
    ("threshold", float("inf"), "MCV: threshold must be a finite number >= 0"),
]
GOOD = {"floor": 0.02, "importance_power": 1.0, "lr": 0.01, "alpha": 1.0, "threshold": 0.02}


def _set(est, values):
    names = tuple(values)
    return eqx.tree_at(lambda e: tuple(getattr(e, k) for k in names), est,
                       tuple(jnp.float32(values[k]) for k in names))


def test_out_of_domain_parameters_are_refused_on_the_host_and_under_jit(scene):
    run = jax.jit(lambda values: jaxmcv.render(scene, _set(MCV(sampler="independent"), values), spp=2, key=KEY).rgb)
    assert np.isfinite(np.asarray(run(GOOD))).all()
    for name, value, message in BAD:
        bad = {**GOOD, name: value}
        with pytest.raises(RenderError, match=message):  # concrete: before anything is compiled
            jaxmcv.render(scene, _set(MCV(sampler="independent"), bad), spp=2, key=KEY)
        with pytest.raises(Exception, match=message):    # traced: eqx.error_if stops the program
            run(bad).block_until_ready()
    rmc = _set(RMC(solver="sgd", sampler="independent"), {"lr": -1.0})
    with pytest.raises(RenderError, match="RMC: lr must be a finite number > 0"):
        jaxmcv.render(scene, rmc, spp=2, key=KEY)


CONFIGS = {  # between them: both allocations, both solvers, both samplers, cross-fit, the
    # emission CV on and off, MIS, both regimes (float64: tests/test_float64.py)
    "MCV stratified LS": MCV(solver="ls", sampler="independent"),
    "MCV random SGD, cross-fit, stratified sampler, no emission CV": MCV(
        solver="sgd", allocation="random", sampler="stratified", cross_fit=True, emission_cv=False),
    "MCV per-light LS, MIS": MCV(solver="ls", per_light_max=64, mis="balance", sampler="independent"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONFIGS))
def test_jitted_gradients_are_finite_for_every_traced_parameter(scene, name):
    """The loss touches the image and its variance estimate, so both paths are differentiated. The
    tree-regime configurations have padded cluster slots (V = 0, π = 0): the Horvitz–Thompson
    variance term divides by π², the case that once gave NaN gradients under jit."""
    mcv = CONFIGS[name].prepare(scene)
    names = ("lr", "alpha")   # the differentiable ones; floor and importance_power are refused (below)

    def loss(values):
        m = eqx.tree_at(lambda e: tuple(getattr(e, k) for k in names), mcv, tuple(values[k] for k in names))
        est = jaxmcv.render(scene, m, spp=8, key=KEY)
        return jnp.mean(est.rgb) + jnp.mean(est.variance), est.stats.get("num_clusters")

    x = {"lr": 0.01, "alpha": 1.0}
    # One program: the cluster counts come from the differentiated render itself (no separate render).
    grads, counts = jax.jit(jax.grad(loss, has_aux=True))({k: jnp.float32(v) for k, v in x.items()})
    if not mcv.per_light(scene):
        C = mcv.num_slots(scene)
        assert np.asarray(counts).min() < C, "no pixel has padded cluster slots: the test would not test them"
    for k, g in grads.items():
        assert np.isfinite(float(g)), (name, k, g)


REFUSED = {"floor": 0.02, "importance_power": 1.0, "threshold": 0.02}


@pytest.mark.parametrize("name, value", list(REFUSED.items()))
def test_gradients_through_discrete_choices_are_refused(scene, name, value):
    """floor, importance_power and threshold act through discrete choices (issue 33: the render's
    gradient in floor and importance_power had the wrong sign against finite differences): jax.grad
    and jax.jvp through render raise at trace time, naming the parameter and what to use."""
    mcv = MCV(sampler="independent").prepare(scene)

    def loss(v, which=name):
        m = eqx.tree_at(lambda e: getattr(e, which), mcv, v)
        return jnp.mean(jaxmcv.render(scene, m, spp=4, key=KEY).rgb)

    what = "jaxmcv.tune" if name != "threshold" else "jaxmcv.sweep"
    with pytest.raises(RenderError, match=rf"MCV: no gradient in {name}: .*{what}"):
        jax.grad(loss)(jnp.float32(value))
    with pytest.raises(RenderError, match=rf"no gradient in {name}"):
        jax.jvp(loss, (jnp.float32(value),), (jnp.float32(1.0),))


def test_refused_parameters_stay_traced_beside_a_gradient_and_vmap(scene):
    """With floor, importance_power and threshold all traced by jit beside lr, the gradient in lr
    still runs; a vmap over the three together runs too (one program each: a refusal is per
    parameter, at trace time, so one program checks all three)."""
    mcv = MCV(sampler="independent").prepare(scene)
    names = tuple(REFUSED)
    values = jnp.asarray([REFUSED[n] for n in names], jnp.float32)

    def render_with(lr, v):
        m = eqx.tree_at(lambda e: (e.lr, *(getattr(e, n) for n in names)), mcv, (lr, *v))
        return jnp.mean(jaxmcv.render(scene, m, spp=4, key=KEY).rgb)

    assert np.isfinite(float(jax.jit(jax.grad(render_with))(jnp.float32(0.01), values)))
    batch = jnp.stack([values, 2 * values])
    assert np.isfinite(np.asarray(jax.vmap(lambda v: render_with(jnp.float32(0.01), v))(batch))).all()


@pytest.mark.slow
def test_rmc_gradients_are_finite():
    scene = jaxmcv.load_scene("cornell-box", resolution=(4, 4))
    rmc = RMC(solver="sgd", sampler="independent")

    def loss(lr, alpha):
        est = jaxmcv.render(scene, eqx.tree_at(lambda e: (e.lr, e.alpha), rmc, (lr, alpha)), spp=8, key=KEY)
        return jnp.mean(est.rgb) + jnp.mean(est.variance)

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.float32(0.01), jnp.float32(1.0))
    assert all(np.isfinite(float(v)) for v in g)


def test_mcv_prepared_for_another_resolution_is_refused(scene):
    """Prepared at 4x4 its cluster cap fits those pixels; a 6x6 render could need more and merge."""
    mcv = MCV(sampler="independent").prepare(scene)
    other = jaxmcv.load_scene("cornell-box:lights=32", resolution=(6, 6))
    with pytest.raises(RenderError, match=r"prepared \(max_clusters=\d+\) for cornell-box.* at 4x4 .* at 6x6"):
        jaxmcv.render(other, mcv, spp=1, key=KEY)
    MCV(max_clusters=mcv.max_clusters, sampler="independent").check(other)  # a cap the user set: their choice, not refused
    mcv.check(scene)
