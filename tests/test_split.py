"""Adaptive light-tree splitting (estimators._split) against oracles: plain tree MC at threshold 1,
every light once at threshold 0, an exhaustive sum over lights with and without MIS, and bad input.
(Its extra lights are checked against closed forms in tests/test_extra_lights.py.)"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MC, TreeSplit, render
from jaxmcv.cli import main
from jaxmcv.errors import RenderError
from test_render_mc import _assert_within_se, exhaustive_reference


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(8, 8))


@pytest.fixture(scope="module")
def reference(scene):
    return exhaustive_reference(scene, 256, jax.random.key(7))


def test_threshold_one_is_plain_tree_mc_sample_for_sample(scene):
    """Threshold 1 never splits: one descent from the root with the sample's own uniforms, so the
    image is MC(light_sampler="tree")'s on the same key, to float rounding (the sum over the masked
    slots adds zeros; 1e-6 relative is a few ulp of float32). The variance is a difference of the
    moments' sums of squares, so its rounding scales with them, not with a small pixel's variance:
    1e-6 of the image's largest (a pixel of variance 8e-6 was 3e-4 off in relative terms under
    XLA's legacy emitters, 2.4e-9 absolute)."""
    key = jax.random.key(11)
    tree = render(scene, MC(light_sampler="tree", mis="none", sampler="independent"), spp=8, key=key)
    split = render(scene, TreeSplit(threshold=1.0, max_cut=4, mis="none", sampler="independent"), spp=8, key=key)
    np.testing.assert_allclose(np.asarray(split.rgb), np.asarray(tree.rgb), rtol=1e-6, atol=1e-6)
    v = np.asarray(tree.variance)
    np.testing.assert_allclose(np.asarray(split.variance), v, rtol=1e-5, atol=1e-6 * v.max())
    assert np.all(np.asarray(split.stats["light_samples"]) == 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(threshold=0.0, max_cut=64, mis="none"), dict(mis="none"),
                                dict(threshold=0.1, max_cut=8, mis="power", sampler="stratified")],
                         ids=["every light", "default cut", "MIS stratified"])
def test_unbiased_against_exhaustive_sum(scene, reference, kw):
    """Against the exhaustive sum (every light at every primary sample, 256 spp), as
    tests/test_render_mc.py judges MC: aggregate within 3 SE, every pixel-channel within 5 SE
    (with the 192 pixel-channels a correct estimator exceeds 5 SE with probability ≈ 1e-4).
    threshold 0 with max_cut ≥ 40 draws every light once per shading point. The stratified row's
    standard error is the renders' own i.i.d. estimate, which is conservative for that sampler
    (benchmarks/RESULTS.md, calibration), so the check stays valid."""
    ref, ref_var = reference
    est = render(scene, TreeSplit(**{"sampler": "independent", **kw}), spp=128, key=jax.random.key(3))
    diff = np.asarray(est.rgb) - np.asarray(ref)
    var = np.asarray(est.variance) + np.asarray(ref_var)
    _assert_within_se(str(kw), diff, var, diff.sum() / math.sqrt(var.sum()))
    drawn = np.asarray(est.stats["light_samples"])
    assert np.all((drawn >= 1) & (drawn <= TreeSplit(**{"sampler": "independent", **kw}).max_cut))
    if kw.get("threshold") == 0.0:   # every pixel of the box sees a surface: all 40 lights, every sample
        assert np.all(drawn == scene.num_lights)


def test_gradient_in_threshold_is_refused(scene):
    """threshold acts only through the cut's discrete splits: its gradient is refused at trace time."""
    def loss(t):
        return render(scene, TreeSplit(threshold=t, max_cut=2, sampler="independent"), spp=1, key=jax.random.key(0)).rgb.sum()

    with pytest.raises(RenderError, match="no gradient in threshold"):
        jax.grad(loss)(0.5)


@pytest.mark.parametrize("kw, message", [
    (dict(max_cut=0), "max_cut"), (dict(max_cut=2.5), "max_cut"), (dict(max_cut=True), "max_cut"),
    (dict(threshold=-0.1), "threshold"), (dict(threshold=float("nan")), "threshold"),
    (dict(threshold="0.1"), "threshold"), (dict(sampler="sobol"), "sampler"), (dict(mis="maybe"), "mis"),
])
def test_bad_arguments_are_refused(kw, message):
    with pytest.raises(ValueError, match=f"TreeSplit: {message}="):
        TreeSplit(**{"sampler": "independent", **kw})


def test_cli_renders_and_refuses_options_it_does_not_take(capsys, tmp_path):
    out = tmp_path / "s.exr"
    code = main(["render", "cornell-box:lights=40", "--resolution", "4x4", "--spp", "2", "--estimator", "split",
                 "--threshold", "0.1", "--max-cut", "4", "--out", str(out)])
    assert code == 0 and out.exists()
    capsys.readouterr()
    code = main(["render", "cornell-box", "--resolution", "4x4", "--spp", "2", "--estimator", "split",
                 "--order", "2", "--out", str(tmp_path / "t.exr")])
    assert code == 2
    assert "--order: does not apply to --estimator split" in capsys.readouterr().err
    code = main(["render", "cornell-box", "--resolution", "4x4", "--spp", "2", "--estimator", "split",
                 "--threshold", "-1", "--out", str(tmp_path / "t.exr")])
    assert code == 2
    assert "threshold=-1.0; expected a finite number >= 0" in capsys.readouterr().err
