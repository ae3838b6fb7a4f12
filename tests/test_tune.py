"""`jaxmcv.tune`: the variance objective's gradient, the model against measured variance, the
tuned weights against the defaults and the Neyman limit, and its errors.

The scene is lit-plane:lights=1000 at 8x8: the light tree regime, and no emitter in view, so a
render's whole variance is the light part the model describes (module doc of jaxmcv.tuning).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MCV
from jaxmcv.errors import RenderError, TuningWarning
from jaxmcv.colour import luminance
from jaxmcv.tuning import VarianceObjective, _with

SPP = 64


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("lit-plane:lights=1000", resolution=(8, 8))


@jax.jit
def _luminance(scene, mcv, key):
    """One program for every estimator of equal structure (default and tuned share it)."""
    return luminance(jaxmcv.render(scene, mcv, spp=SPP, key=key).rgb)


def _empirical_relvar(scene, mcv, keys):
    """Mean over pixels of the across-key variance of the rendered luminance / (mean² + ε)."""
    ys = np.stack([np.asarray(_luminance(scene, mcv, k), np.float64) for k in keys])
    return float(np.mean(ys.var(0, ddof=1) / (ys.mean(0) ** 2 + jaxmcv.metrics.EPSILON)))


@pytest.mark.slow
@pytest.mark.parametrize("allocation", ["stratified", "random"])
def test_objective_gradient_matches_central_differences(scene, allocation):
    """Autodiff of J (through the jitted cuts and weights) against central differences of J for
    each traced weight. min_samples_factor = 0 fits every CV, so J has no fitted/unfitted switch
    for a difference to straddle; what remains is smooth except for kinks of f(1 − f) at integer
    expected counts. float32: with h = 1e-3 (relative) the rounding error of a difference is about
    ε J / h ≈ 1e-4 J and the truncation error O(h²), so 2% of the gradient plus 1e-3 of J/h·h
    covers both with a wide margin; a wrong gradient (e.g. a dropped chain-rule term) is off by
    O(1)."""
    mcv = MCV(solver="ls", emission_cv=False, allocation=allocation, min_samples_factor=0, sampler="independent").prepare(scene)
    J = VarianceObjective(scene, mcv, spp=SPP, keys=[jax.random.key(3)], pilot_spp=256)
    x0 = {"importance_power": 0.8, "floor": 0.05, "alpha": 0.9}
    # One program for J and its gradient: the differences evaluate J with it too (the same rounding).
    vg = jax.jit(jax.value_and_grad(lambda v: J(v)))
    f = lambda v: float(vg(v)[0])  # noqa: E731
    J0, grad = vg({k: jnp.float32(v) for k, v in x0.items()})
    J0 = float(J0)
    for name, v in x0.items():
        h = 1e-3 * v
        up, dn = (f({**{k: jnp.float32(w) for k, w in x0.items()}, name: jnp.float32(v + s * h)})
                  for s in (1, -1))
        fd = (up - dn) / (2 * h)
        g = float(grad[name])
        assert np.isfinite(g)
        assert abs(g - fd) <= 0.02 * abs(fd) + 1e-3 * J0 / v, (name, g, fd)


@pytest.mark.slow
def test_tune_beats_the_defaults_on_fresh_keys_and_nears_the_neyman_limit(scene):
    """Tuned on 2 pilot keys, judged on 2 others (the model) and on 64 renders with fresh keys
    (measured). Measured here: model 3.29e-5 -> 3.24e-5 against a Neyman limit of 2.70e-5;
    renders 4.09e-5 -> 3.34e-5. The margins: the held-out objective must fall (it fell 1.5%); the
    tuned objective must lie within 1.5x of the limit (1.2x); over 64 keys each pixel's variance has
    a relative standard error of sqrt(2/63) = 18%, so a mean over 64 independent pixels about 2.2%
    and a ratio of two about 3.2%: a required drop of 5% (measured 18%) is 4 standard errors from
    the measured ratio."""
    mcv = MCV(solver="ls", emission_cv=False, sampler="independent")
    with warnings.catch_warnings():
        warnings.simplefilter("error", TuningWarning)  # the check agrees with the model here
        tuned, h = jaxmcv.tune(scene, mcv, spp=SPP, steps=30, params=("importance_power", "floor"),
                               pilot_spp=1024, verify=8)
    # the check's 8 renders each (their own keys): measured 4.07e-5 -> 3.21e-5, a gain of 1.27
    assert h.measured["keys"] == 8 and h.measured["gain"] > 1 and h.measured["z"] < 0, h.measured
    assert len(h.train) == len(h.held_out) == 31 and h.params[0] == pytest.approx(
        {"importance_power": 1.0, "floor": 0.02}, rel=1e-5)
    assert np.all(np.isfinite(h.train)) and h.train[-1] < h.train[0]
    assert h.held_out[-1] < h.default["held_out"]  # the model sees a small gain (1.5%); renders a larger one
    assert h.neyman["held_out"] <= h.held_out[-1] < 1.5 * h.neyman["held_out"]
    keys = list(jax.random.split(jax.random.key(77), 64))
    default, after = (_empirical_relvar(scene, m, keys) for m in (mcv.prepare(scene), tuned))
    assert after < 0.95 * default, (default, after)
    # The model's level against the measured one: within 1.5x (measured 1.24x and 1.03x). The model
    # misses part of the heavy tail of clusters with few samples, hence below rather than above.
    for model, measured in ((h.default["held_out"], default), (h.held_out[-1], after)):
        assert measured / 1.5 < model <= 1.5 * measured


@pytest.mark.slow
def test_the_check_warns_when_the_model_is_wrong(scene, monkeypatch):
    """A model with its sign flipped makes tune maximise the variance; the check's renders must
    say so. 10 steps from a 256-spp pilot suffice: measured, the tuned weights (gamma 1.65, floor
    0.013) render 2.5x worse, 6.9 standard errors (WORSE_Z = 2); the figures travel in
    history.measured."""
    import jaxmcv.tuning as tuning

    right = tuning.variance_model
    monkeypatch.setattr(tuning, "variance_model", lambda *a: -right(*a))
    with pytest.warns(TuningWarning, match="the tuned weights render worse than the defaults on 8 fresh keys"):
        _, h = jaxmcv.tune(scene, MCV(solver="ls", emission_cv=False, sampler="independent"), spp=SPP, steps=10, pilot_spp=256, verify=8)
    assert h.measured["gain"] < 1 and h.measured["z"] > tuning.WORSE_Z


def test_bad_requests_name_what_was_expected(scene):
    with pytest.raises(RenderError, match="must be a jaxmcv.MCV"):
        jaxmcv.tune(scene, jaxmcv.MC(sampler="independent"), spp=4)
    with pytest.raises(RenderError, match="expected some of importance_power, floor, alpha"):
        jaxmcv.tune(scene, MCV(sampler="independent"), params=("lr",), spp=4)
    with pytest.raises(RenderError, match="objective='mse'"):
        jaxmcv.tune(scene, MCV(sampler="independent"), objective="mse", spp=4)
    with pytest.raises(RenderError, match="steps=-1"):
        jaxmcv.tune(scene, MCV(sampler="independent"), steps=-1, spp=4)
    with pytest.raises(RenderError, match="verify=1; expected 0 \\(no check\\) or a number of renders >= 2"):
        jaxmcv.tune(scene, MCV(sampler="independent"), verify=1, spp=4)
    small = jaxmcv.load_scene("veach-mis", resolution=(4, 4))
    with pytest.raises(RenderError, match="per-light regime"):
        jaxmcv.tune(small, MCV(sampler="independent"), spp=4)


def test_with_sets_traced_values_without_touching_the_rest(scene):
    m = _with(MCV(order=2, sampler="independent"), {"floor": 0.5})
    assert float(m.floor) == 0.5 and m.order == 2 and float(m.importance_power) == 1.0
