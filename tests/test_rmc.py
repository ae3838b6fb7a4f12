"""The RMC estimator end to end (the regression machinery itself is tested in test_regression.py):
its default cross-fitted form with the fit test (issue 30) against a hand-computed cross-fit on the
same samples and against the exhaustive sum over lights; the paper's same-sample form beside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MC, RMC
from jaxmcv.colour import luminance
from jaxmcv.errors import SceneError, UnfittedWarning, VarianceUnavailableWarning
from jaxmcv.estimators._basis import features
from jaxmcv.estimators._regression import crossfit_estimate, fit_ls
from jaxmcv.estimators._rmc import BASIS_DIMS
from jaxmcv.sampling import pixel_samples, stream_seed
P, SPP = 36, 64
KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=24,seed=2", resolution=(6, 6))


@pytest.fixture(scope="module")
def mc(scene):
    """MC with the same light selection on the same samples (the same key and spp): (rgb, variance)."""
    r = jaxmcv.render(scene, MC(sampler="independent"), spp=SPP, key=KEY)
    return np.asarray(r.rgb), np.asarray(r.variance)


def rmc(scene, est, spp=SPP):
    r = jaxmcv.render(scene, est, spp=spp, key=KEY)
    return np.asarray(r.rgb), np.asarray(r.variance)


def test_order_0_is_mc(scene, mc):
    for solver in ("ls", "sgd"):
        rgb, _ = rmc(scene, RMC(order=0, solver=solver, passes=50, lr=0.5, sampler="independent"))
        # order 0: the CV estimate is the mean exactly in theory; 2e-3 covers the colour ratio's
        # float32 rounding of Y(mean rgb) (unchanged from before the protocol)
        np.testing.assert_allclose(rgb, mc[0], rtol=2e-3, atol=1e-6)


def test_orders_and_solvers_are_finite_and_close_to_mc(scene, mc):
    mc, var = mc
    for est in (RMC(order=1, sampler="independent"), RMC(order=3, sampler="independent"), RMC(order=1, solver="sgd", sampler="independent"), RMC(order=1, alpha="optimal", sampler="independent"),
                RMC(order=2, basis_dims="full", sampler="independent"), RMC(order=1, mis="power", sampler="independent")):
        rgb, v = rmc(scene, est)
        assert np.isfinite(rgb).all() and np.isfinite(v).all() and (v >= 0).all()
        # Same samples: the CV moves the image by at most a few of MC's standard errors (with MIS
        # the sample values differ from MC's by the BSDF samples, still unbiased for the same image).
        assert np.abs(rgb - mc).sum() < 5 * np.sqrt(var).sum()


def test_one_sample_per_pixel_is_finite(scene):
    """The image is finite; the variance is unavailable at 1 spp, NaN by rule (tests/test_radiance.py)."""
    with pytest.warns(VarianceUnavailableWarning):
        rgb, v = rmc(scene, RMC(order=3, sampler="independent"), spp=1)
    assert np.isfinite(rgb).all() and np.isnan(v).all()


def test_gradients_match_finite_differences(scene):
    """d(image mean)/d(alpha) and d/d(lr): the estimate is linear in alpha (Eq. 4), so a central
    difference with h = 0.05 is exact up to float32 rounding; in lr it is smooth, h = 1e-3."""

    # One program: the differences take the value from the gradient's program (the same render).
    vg = jax.jit(jax.value_and_grad(
        lambda alpha, lr: jaxmcv.render(scene, RMC(order=1, solver="sgd", lr=lr, alpha=alpha, sampler="independent"), spp=SPP,
                                        key=KEY).rgb.mean(), argnums=(0, 1)))
    loss = lambda alpha, lr: vg(alpha, lr)[0]  # noqa: E731
    g_alpha, g_lr = vg(0.7, 0.05)[1]
    fd_alpha = (loss(0.75, 0.05) - loss(0.65, 0.05)) / 0.1
    fd_lr = (loss(0.7, 0.051) - loss(0.7, 0.049)) / 0.002
    np.testing.assert_allclose(g_alpha, fd_alpha, rtol=1e-2, atol=1e-6)
    np.testing.assert_allclose(g_lr, fd_lr, rtol=5e-2, atol=1e-5)
    assert abs(float(g_lr)) > 0  # the gradient is not cut


def test_render_through_the_public_api(scene):
    # RMC(order=1) at SPP with KEY: the program test_orders_and_solvers_are_finite_and_close_to_mc compiled.
    # At 64 spp the fit test keeps few of these pixels' CVs, and the render says so after it.
    with pytest.warns(UnfittedWarning, match=r"RMC order 1 .* at spp=64 only [0-9.]+% of the pixels' halves used"):
        est = jaxmcv.render(scene, RMC(order=1, sampler="independent"), spp=SPP, key=KEY)
    assert est.rgb.shape == (6, 6, 3) and np.isfinite(est.rgb).all()
    used = np.asarray(est.stats["cv_used"])
    assert used.shape == (6, 6) and used.min() >= 0 and used.max() <= 2 and 0 < used.sum() < used.size


def test_a_budget_where_the_fit_test_cannot_pass_is_said_before_the_render(scene):
    """Order 3 (L = 69, T L = 138): a half of 32 spp has 16 samples and n R² ≤ n < 138."""
    assert RMC(order=3, sampler="independent").leverage_bound == 69 and RMC(order=1, sampler="independent").leverage_bound == 6
    with pytest.warns(UnfittedWarning, match=r"RMC order 3 .* spp=32 gives a half at most 16 samples: no CV is used"):
        r = jaxmcv.render(scene, RMC(order=3, sampler="independent"), spp=32, key=KEY)
    assert not np.asarray(r.stats["cv_used"]).any()


def _pixel_luminance_samples(scene, pixels, spp, key):
    """(φ (P, S, K), Y (P, S)): the samples RMC(order=1)'s render draws for `pixels` with `key`,
    computed here from the sampler and MC(light_sampler="power")'s sample values."""
    basis = RMC(order=1, sampler="independent").basis

    @jax.jit
    def draw(key):
        seed = stream_seed(key)
        u = jax.vmap(lambda p: pixel_samples(seed, p, jnp.arange(spp)))(pixels)
        values = MC(light_sampler="power", sampler="independent").sample_values(scene, pixels, u).reshape(len(pixels), spp, 3)
        phi = jax.vmap(jax.vmap(lambda x: features(basis, x)))(u[:, :, jnp.array(BASIS_DIMS["salaun"])])
        return phi, luminance(values)

    return *draw(key), basis


def test_cross_fit_matches_a_hand_computed_cross_fit(scene):
    """RMC(fit_test=0) is `_regression.crossfit_estimate` with LS fits on the pixel's own samples
    split by parity (an independent implementation: per-sample masks, not streamed statistics).
    Float32 rounding of two summation orders: 1e-4 relative."""
    pixels = jnp.arange(36)
    phi, Y, basis = _pixel_luminance_samples(scene, pixels, SPP, KEY)
    hand = jax.jit(jax.vmap(lambda f, y: crossfit_estimate(lambda *a: fit_ls(*a[:2], a[2], 1, a[3]), basis, f, y,
                                                           None, 1)[0]))(phi, Y)
    r = jaxmcv.render(scene, RMC(order=1, fit_test=0, sampler="independent"), spp=SPP, key=KEY)
    got = np.asarray(luminance(r.rgb)).reshape(-1)
    # float32: streamed centred statistics against per-sample masked sums, two summation orders
    # (about 1e-6 relative each); atol for the pixels near 0
    np.testing.assert_allclose(got, np.asarray(hand), rtol=1e-4, atol=1e-6)
    assert np.abs(got - np.asarray(Y.mean(1))).max() > 1e-4   # the CV moved the estimate


def test_robust_fit_leaves_each_half_largest_sample_out(scene):
    """RMC(robust=True, fit_test=0), rendered in 4 passes of 16 spp (the held sample is carried and
    displaced across passes), against a hand computation on the same samples: per parity half, the
    LS fit without the half's largest Y, applied to all of the other half's samples. 1e-4 relative
    (float32, two summation orders)."""
    from jaxmcv.estimators._regression import cv_estimate
    from jaxmcv.progressive import render_passes

    pixels = jnp.arange(36)
    phi, Y, basis = _pixel_luminance_samples(scene, pixels, SPP, KEY)

    @jax.jit
    @jax.vmap
    def hand(f, y):
        even = jnp.arange(SPP) % 2 == 0
        halves = (even, ~even)
        total = 0.0
        for h in (0, 1):
            in_h = halves[h]
            top = jnp.argmax(jnp.where(in_h, y, -jnp.inf))
            c = fit_ls(f, y, None, 1, in_h & (jnp.arange(SPP) != top))
            other = halves[1 - h]
            total = total + jnp.sum(other) * cv_estimate(c, basis, f, y, 1.0, None, other)[0]
        return total / SPP

    r = render_passes(scene, RMC(order=1, fit_test=0, robust=True, sampler="independent"), key=KEY, spp=SPP, pass_spp=16, progress=False)
    got = np.asarray(luminance(r.rgb)).reshape(-1)
    # float32, as above, plus the passes' merges of the statistics (another summation order)
    np.testing.assert_allclose(got, np.asarray(hand(phi, Y)), rtol=1e-4, atol=1e-6)
    plain = jaxmcv.render(scene, RMC(order=1, fit_test=0, sampler="independent"), spp=SPP, key=KEY)
    assert np.abs(got - np.asarray(luminance(plain.rgb)).reshape(-1)).max() > 1e-5   # another fit


@pytest.mark.parametrize("kwargs, match", [
    (dict(order=-1), "order"), (dict(order=1.5), "order"), (dict(basis_dims="xyz"), "basis_dims"),
    (dict(solver="adam"), "solver"), (dict(passes=0), "passes"), (dict(alpha="best"), "alpha"),
    (dict(light_sampler="magic"), "light_sampler"), (dict(cross_fit="yes"), "cross_fit"),
    (dict(fit_test=-1.0), "fit_test"), (dict(fit_test=float("nan")), "fit_test"), (dict(fit_test=True), "fit_test"),
    (dict(cross_fit=False, fit_test=2.0), "fit_test=2.0 needs cross_fit=True"),
    (dict(robust=1), "robust"), (dict(robust=True, solver="sgd"), "robust=True needs cross_fit=True and solver='ls'"),
    (dict(robust=True, cross_fit=False), "robust=True needs"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RMC(**{"sampler": "independent", **kwargs})


def test_fit_test_without_cross_fit_is_refused_on_the_command_line():
    from jaxmcv import cli

    args = cli.build_parser().parse_args(["render", "cornell-box", "--estimator", "rmc", "--no-cross-fit", "--fit-test", "2", "--spp", "4", "--out", "x.exr"])
    with pytest.raises(SceneError, match="--fit-test.*needs --cross-fit"):
        cli.make_estimator(args)
    args = cli.build_parser().parse_args(["render", "cornell-box", "--estimator", "rmc", "--no-cross-fit", "--spp", "4", "--out", "x.exr"])
    est = cli.make_estimator(args)
    assert (est.cross_fit, est.fit_test) == (False, 0.0)
    est = cli.make_estimator(cli.build_parser().parse_args(["render", "cornell-box", "--estimator", "rmc", "--spp", "4", "--out", "x.exr"]))
    assert (est.cross_fit, est.fit_test) == (True, 2.0)


@pytest.fixture(scope="module")
def exhaustive():
    """The box of test_mcv (occluders, 40 lights) and its exhaustive-sum reference (`test_mcv.reference`)."""
    from test_mcv import REF_KEY, REF_SPP, _exhaustive

    box = jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(6, 6))
    F, Le = (np.asarray(x, np.float64) for x in _exhaustive(box, REF_SPP, jax.random.key(REF_KEY)))
    v = F.sum(axis=2) + Le
    W, H = box.resolution
    ref = (v.mean(1).reshape(H, W, 3), (v.var(1, ddof=1) / v.shape[1]).reshape(H, W, 3),
           (v.sum(-1).var(1, ddof=1) / v.shape[1]).reshape(H, W))
    return box, ref


@pytest.mark.slow
@pytest.mark.parametrize("kwargs", [dict(fit_test=0.5), dict(fit_test=0.0), dict(solver="sgd", lr=0.05, fit_test=0.5),
                                    dict(robust=True, fit_test=0.5), dict(fit_test=0.5, sampler="stratified")])
def test_cross_fit_with_its_fit_test_is_unbiased(exhaustive, kwargs):
    """The cross-fitted estimate, with the test deciding per half (T = 0.5 at 32 spp: n R² > 3, which
    about half of the halves pass here; robust, n R² > 1 without the half's largest sample) and
    without it, matches the exhaustive sum over 128 keys
    (`test_mcv.check_unbiased`: 3 SE aggregate, 5 SE worst pixel-channel); with the stratified
    sampler too, whose two halves are then two independent streams (`RMC.replicates`)."""
    from test_mcv import check_unbiased

    box, ref = exhaustive
    est = RMC(order=1, **{"sampler": "independent", **kwargs})
    run = jax.jit(lambda k: jaxmcv.render(box, est, spp=32, key=k))
    out = [run(jax.random.key(5000 + k)) for k in range(128)]
    if kwargs["fit_test"] > 0:   # the test both kept and rejected fits
        used = np.stack([np.asarray(r.stats["cv_used"]) for r in out])
        assert 0.1 < used.mean() / 2 < 0.9, used.mean() / 2
    check_unbiased(np.stack([np.asarray(r.rgb, np.float64) for r in out]), ref, f"RMC cross-fit {kwargs}")


def test_cli_says_how_many_fits_the_test_kept(tmp_path, capsys):
    from jaxmcv import cli

    out = tmp_path / "rmc.exr"
    code = cli.main(["render", "cornell-box:lights=24,seed=2", "--resolution", "6x6", "--spp", "64",
                     "--estimator", "rmc", "--out", str(out), "--quiet"])
    stdout = capsys.readouterr().out
    assert code == 0 and out.exists()
    assert "the fit test kept the CV of" in stdout and "stats.cv_used" in stdout
