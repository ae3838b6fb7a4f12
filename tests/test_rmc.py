"""The RMC estimator end to end (the regression machinery itself is tested in test_regression.py).

The integrand is compiled once per module: MC sample values are computed once, and each RMC
configuration only runs its per-pixel regression (`RMC.pixel`) on them, as `RMC.estimate` does.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MC, RMC
from jaxmcv.errors import VarianceUnavailableWarning
P, SPP = 36, 64
KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=24,seed=2", resolution=(6, 6))


@pytest.fixture(scope="module")
def mc(scene):
    """MC with the same light selection on the same samples (the same key and spp): (rgb, variance)."""
    r = jaxmcv.render(scene, MC(), spp=SPP, key=KEY)
    return np.asarray(r.rgb), np.asarray(r.variance)


def rmc(scene, est, spp=SPP):
    r = jaxmcv.render(scene, est, spp=spp, key=KEY)
    return np.asarray(r.rgb), np.asarray(r.variance)


def test_order_0_is_mc(scene, mc):
    for solver in ("ls", "sgd"):
        rgb, _ = rmc(scene, RMC(order=0, solver=solver, passes=50, lr=0.5))
        # order 0: the CV estimate is the mean exactly in theory; 2e-3 covers the colour ratio's
        # float32 rounding of Y(mean rgb) (unchanged from before the protocol)
        np.testing.assert_allclose(rgb, mc[0], rtol=2e-3, atol=1e-6)


def test_orders_and_solvers_are_finite_and_close_to_mc(scene, mc):
    mc, var = mc
    for est in (RMC(order=1), RMC(order=3), RMC(order=1, solver="sgd"), RMC(order=1, alpha="optimal"),
                RMC(order=2, basis_dims="full"), RMC(order=1, mis="power")):
        rgb, v = rmc(scene, est)
        assert np.isfinite(rgb).all() and np.isfinite(v).all() and (v >= 0).all()
        # Same samples: the CV moves the image by at most a few of MC's standard errors (with MIS
        # the sample values differ from MC's by the BSDF samples, still unbiased for the same image).
        assert np.abs(rgb - mc).sum() < 5 * np.sqrt(var).sum()


def test_one_sample_per_pixel_is_finite(scene):
    """The image is finite; the variance is unavailable at 1 spp, NaN by rule (tests/test_radiance.py)."""
    with pytest.warns(VarianceUnavailableWarning):
        rgb, v = rmc(scene, RMC(order=3), spp=1)
    assert np.isfinite(rgb).all() and np.isnan(v).all()


def test_gradients_match_finite_differences(scene):
    """d(image mean)/d(alpha) and d/d(lr): the estimate is linear in alpha (Eq. 4), so a central
    difference with h = 0.05 is exact up to float32 rounding; in lr it is smooth, h = 1e-3."""

    # One program: the differences take the value from the gradient's program (the same render).
    vg = jax.jit(jax.value_and_grad(
        lambda alpha, lr: jaxmcv.render(scene, RMC(order=1, solver="sgd", lr=lr, alpha=alpha), spp=SPP,
                                        key=KEY).rgb.mean(), argnums=(0, 1)))
    loss = lambda alpha, lr: vg(alpha, lr)[0]  # noqa: E731
    g_alpha, g_lr = vg(0.7, 0.05)[1]
    fd_alpha = (loss(0.75, 0.05) - loss(0.65, 0.05)) / 0.1
    fd_lr = (loss(0.7, 0.051) - loss(0.7, 0.049)) / 0.002
    np.testing.assert_allclose(g_alpha, fd_alpha, rtol=1e-2, atol=1e-6)
    np.testing.assert_allclose(g_lr, fd_lr, rtol=5e-2, atol=1e-5)
    assert abs(float(g_lr)) > 0  # the gradient is not cut


def test_render_through_the_public_api(scene):
    # RMC(order=1) at SPP with KEY: the program test_orders_and_solvers_are_finite_and_close_to_mc compiled
    est = jaxmcv.render(scene, RMC(order=1), spp=SPP, key=KEY)
    assert est.rgb.shape == (6, 6, 3) and np.isfinite(est.rgb).all()


@pytest.mark.parametrize("kwargs, match", [
    (dict(order=-1), "order"), (dict(order=1.5), "order"), (dict(basis_dims="xyz"), "basis_dims"),
    (dict(solver="adam"), "solver"), (dict(passes=0), "passes"), (dict(alpha="best"), "alpha"),
    (dict(light_sampler="magic"), "light_sampler"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RMC(**kwargs)
