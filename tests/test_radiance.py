"""Numerics at the radiance extremes and at one sample per pixel.

- Every built-in takes ``emission_scale=``; images, variances and gradients are linear in it from
  1e-12 to 1e12 in float32, and a scene whose brightest emitter lies outside what the float type
  can render (`radiance_range`: the variance squares the samples) is refused, naming the limit.
- At spp = 1 the variance is unavailable: NaN with a `VarianceUnavailableWarning` on every render
  path (render, compile_render, render_passes, the CLI), never a silent 0.
"""

from __future__ import annotations

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv.cli import main
from jaxmcv.errors import SceneError, VarianceUnavailableWarning
from jaxmcv.progressive import render_passes
from jaxmcv.model import for_jit as _for_jit
from jaxmcv._rendering import compile_render
from jaxmcv.scene._build import radiance_range

SPEC = "cornell-box:lights=32"
RES = (4, 4)
KEY = jax.random.key(3)


def _scene(k=None):
    return jaxmcv.load_scene(SPEC + ("" if k is None else f",emission_scale={k}"), resolution=RES)


def test_emission_scale_multiplies_every_emitter_and_is_checked():
    for name in ("cornell-box", "veach-mis", "lit-plane:lights=4"):
        base, scaled = jaxmcv.load_scene(name, resolution=RES), jaxmcv.load_scene(name, resolution=RES,
                                                                                   emission_scale=1e3)
        np.testing.assert_allclose(np.asarray(scaled.lights.L), 1e3 * np.asarray(base.lights.L), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(scaled.lights.area), np.asarray(base.lights.area))
        assert "emission_scale=1000" in scaled.info.source
    for bad in ("0", "-1", "inf", "nan", "abc"):
        with pytest.raises(SceneError, match=r"option emission_scale=.*expected a number in \(0"):
            jaxmcv.load_scene(f"cornell-box:emission_scale={bad}")


def test_radiance_outside_the_float_range_is_refused_naming_the_limit():
    lo, hi = radiance_range(np.float32)
    assert 1e-16 < lo < 1e-14 and 1e15 < hi < 1e16  # √tiny · 1e4 and √max / 1e4 (module doc)
    top = float(np.max(np.asarray(_scene().lights.L)))
    with pytest.raises(SceneError, match=r"emission_scale=1e\+20: the brightest emitter's radiance .* is above "
                                         r"1\.8e\+15, the brightest a float32 render supports .*JAX_ENABLE_X64"):
        _scene(1e20)
    with pytest.raises(SceneError, match=r"is below 1\.1e-15, the dimmest a float32 render supports"):
        _scene(1e-20)
    _scene(0.99 * hi / top), _scene(1.01 * lo / top)  # just inside: accepted
    code = main(["render", SPEC + ",emission_scale=1e30", "--spp", "2", "--out", "/tmp/never-written.exr"])
    assert code == 2  # the CLI prints the SceneError (tests/test_cli.py checks its format)


ESTIMATORS = {
    "MC tree": jaxmcv.MC(light_sampler="tree", sampler="independent"),
    "RMC SGD": jaxmcv.RMC(solver="sgd", sampler="independent"),
    # max_clusters set: a prepared MCV would (rightly) refuse the rescaled scenes, whose sources differ.
    # (MCV with LS, random allocation and cross-fit was linear too, measured; left out for CI's time.)
    "MCV SGD": jaxmcv.MCV(max_clusters=16, sampler="independent"),
}
# the parameters a render differentiates (floor, importance_power and threshold are refused: test_gradients.py)
TRACED = {"RMC SGD": ("lr", "alpha"), "MCV SGD": ("lr", "alpha")}


@functools.partial(jax.jit, static_argnames="names")
def _program(values, scene, est, k, names):
    """The render and d mean(rgb) / k w.r.t. the traced parameters `names`, in one program."""
    def loss(values):
        e = eqx.tree_at(lambda m: tuple(getattr(m, n) for n in names), est, values)
        r = jaxmcv.render(scene, e, spp=8, key=KEY)
        return jnp.mean(r.rgb) / k, (r.rgb, r.variance)
    return jax.grad(loss, has_aux=True)(values)


def _render(scene, est, name, k):
    """(rgb, variance, gradients or None) as float64. With traced parameters, one program per
    estimator for every scale: the scene (its metadata stripped, as `render` does, so that the
    scaled scenes share one treedef) and k are arguments of the program, not constants of it, and
    the image and variance come from the gradient's own forward pass (the same render)."""
    if name not in TRACED:
        out = jaxmcv.render(scene, est, spp=8, key=KEY)
        return np.asarray(out.rgb, np.float64), np.asarray(out.variance, np.float64), None
    names = TRACED[name]
    g, (rgb, var) = _program(tuple(getattr(est, n) for n in names), _for_jit(scene), est, jnp.float32(k), names)
    return np.asarray(rgb, np.float64), np.asarray(var, np.float64), np.array([float(v) for v in g])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_images_variances_and_gradients_are_linear_in_the_emission_scale(name):
    """1e-12 and 1e12 against 1: the renders share their random numbers, so rgb / k, variance / k²
    and the gradients of mean(rgb) / k equal the unscaled ones up to float32 rounding. The scale
    is not a power of two, so each of the O(10) roundings between the radiance and the pixel adds
    up to 6e-8 relative; 1e-5 of the image's maximum (2e-4 of the variance's, which is squared and
    sums more terms) leaves a wide margin and still catches a threshold that is absolute in
    radiance (the old RMC luminance guard was off by 6% at 1e-12)."""
    est = ESTIMATORS[name]
    rgb0, var0, g0 = _render(_scene(), est, name, 1.0)
    for k in (1e-12, 1e12):
        rgb, var, g = _render(_scene(k), est, name, k)
        assert np.isfinite(rgb).all() and np.isfinite(var).all()
        assert np.abs(rgb / k - rgb0).max() <= 1e-5 * np.abs(rgb0).max(), (k, name)
        assert np.abs(var / k**2 - var0).max() <= 2e-4 * np.abs(var0).max(), (k, name)
        if g0 is not None:
            assert np.isfinite(g).all(), (k, name, g)
            np.testing.assert_allclose(g, g0, rtol=1e-4, atol=1e-5 * np.abs(g0).max(), err_msg=f"{name} at {k}")


@pytest.fixture(scope="module")
def small():
    return jaxmcv.load_scene("cornell-box:lights=32", resolution=(2, 2))


def test_spp_1_variance_is_nan_with_a_warning_on_every_path(small):
    """The rule lives in the shared render paths, so one estimator covers them; RMC and MCV
    (their own variance formulas) are checked through `render` below."""
    est = jaxmcv.MC(sampler="independent")
    with pytest.warns(VarianceUnavailableWarning, match="spp=1: a variance needs at least 2 samples"):
        one = jaxmcv.render(small, est, spp=1, key=KEY)
    assert np.isfinite(np.asarray(one.rgb)).all() and np.isnan(np.asarray(one.variance)).all()
    with pytest.warns(VarianceUnavailableWarning):
        run, _ = compile_render(small, est, spp=1)
        assert np.isnan(np.asarray(run(KEY).variance)).all()
    with pytest.warns(VarianceUnavailableWarning):
        rep = render_passes(small, est, key=KEY, spp=1, pass_spp=1, progress=False)
    assert np.isfinite(rep.rgb).all() and np.isnan(rep.variance).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error", VarianceUnavailableWarning)  # 2 samples: a real variance, no warning
        two = jaxmcv.render(small, est, spp=2, key=KEY)
    assert np.isfinite(np.asarray(two.variance)).all() and (np.asarray(two.variance) > 0).any()


@pytest.mark.parametrize("est", [jaxmcv.RMC(sampler="independent"), jaxmcv.MCV(per_light_max=64, sampler="independent")], ids=["RMC", "MCV"])
def test_spp_1_variance_is_nan_for_the_cv_estimators(small, est):
    with pytest.warns(VarianceUnavailableWarning):
        one = jaxmcv.render(small, est, spp=1, key=KEY)
    assert np.isfinite(np.asarray(one.rgb)).all() and np.isnan(np.asarray(one.variance)).all()


def test_cli_prints_the_spp_1_warning_as_one_line(capsys, tmp_path):
    code = main(["render", "cornell-box:lights=32", "--resolution", "2x2", "--spp", "1", "--pass-spp", "1",
                 "--out", str(tmp_path / "a.exr"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0 and "jaxmcv: warning: spp=1: a variance needs at least 2 samples per pixel" in err, err
    assert "VarianceUnavailableWarning" not in err  # the CLI's one-line format, not Python's
    layers = jaxmcv.io.read_exr_layers(tmp_path / "a.exr")
    assert np.isnan(layers["variance"]).all()


def test_order_pilot_refuses_one_sample(small):
    from jaxmcv.pilot import choose_order

    with pytest.raises(ValueError, match="pilot_spp=1; the pilot compares variance estimates"):
        choose_order(small, jaxmcv.MCV(sampler="independent"), key=KEY, pilot_spp=1)
