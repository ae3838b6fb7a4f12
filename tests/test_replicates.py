"""`jaxmcv.Replicates`: R independently scrambled, interleaved streams, and the variance of the mean
of R estimates from their spread (jaxmcv.estimators._replicates, jaxmcv.sampling).

Oracles: the replicated stream against the one-stream sampler it is built from (bit for bit: the
replicate key and index, and R = 1 and the independent sampler unchanged); the net property within
each replicate; a chi-square test of independence between replicates; the estimate against the
plain mean of the same samples; and the calibration of the variance estimate over 256 keys.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import jaxmcv
from jaxmcv import io, sampling
from jaxmcv.cli import main
from jaxmcv.errors import RenderError, UnfittedWarning
from jaxmcv.sampling import DIM, allocation_uniforms, pixel_samples, stream_seed

R = 4
SEED = stream_seed(jax.random.key(3))
PIXELS = jnp.asarray([0, 9, 123457], jnp.int32)


def _draw(index, sampler="stratified", replicates=R):
    """(P, S, DIM + 1): pixel_samples with allocation_uniforms appended, float64 copies."""
    idx = jnp.asarray(index, jnp.int32)
    f = jax.vmap(lambda p: jnp.concatenate([pixel_samples(SEED, p, idx, sampler, replicates),
                                            allocation_uniforms(SEED, p, idx, replicates)[:, None]], -1))
    return np.asarray(jax.jit(f)(PIXELS), np.float64)


def test_replicate_r_is_a_stream_of_its_own():
    """Samples are the same in any batch split; R = 1 and the independent sampler are the
    one-stream samplers bit for bit; and within each replicate the first 2^k samples (k ≤ 6) put one point in each
    interval of width 2^-k of every dimension (the net property of tests/test_sampling.py)."""
    index = np.arange(R * 64)
    u = _draw(index)
    assert np.array_equal(_draw(np.arange(R * 16, R * 40)), u[:, R * 16:R * 40])   # any batch split
    one = np.asarray(jax.vmap(lambda p: pixel_samples(SEED, p, jnp.asarray(index, jnp.int32), "stratified"))(PIXELS))
    assert np.array_equal(_draw(index, replicates=1)[..., :DIM], one)
    assert np.array_equal(_draw(index, "independent")[..., :DIM], _draw(index, "independent", 1)[..., :DIM])
    for r in range(R):
        ur = u[:, r::R]                                                     # (P, 64, DIM + 1)
        for k in range(7):
            n = 1 << k
            cells = np.sort(np.floor(ur[:, :n] * n).astype(int), axis=1)
            assert (cells == np.arange(n)[None, :, None]).all(), f"replicate {r}, k={k}"
    # the replicates are different scrambles: no coordinate repeats across two of them
    assert not np.any(u[:, 0::R] == u[:, 1::R])


def test_replicates_are_independent():
    """Chi-square test of independence of (replicate 0, replicate 1) on a 16 x 16 table of their
    first light-position coordinate at the same replicate index, over 64 pixels x 64 indices (16
    expected per cell; threshold the 1e-4 upper quantile of chi-square with 225 degrees of freedom:
    a correct sampler fails with probability 1e-4, fixed seed)."""
    idx = jnp.arange(R * 64, dtype=jnp.int32)
    u = np.asarray(jax.jit(jax.vmap(lambda p: pixel_samples(SEED, p, idx, "stratified", R)))(
        jnp.arange(64, dtype=jnp.int32)))[..., sampling.LIGHT_POS.start]
    a, b = (np.floor(u[:, r::R] * 16).astype(int).ravel() for r in (0, 1))
    table = np.zeros((16, 16))
    np.add.at(table, (a, b), 1)
    chi2 = stats.chi2_contingency(table, correction=False)[0]
    assert chi2 < stats.chi2.isf(1e-4, 225), chi2


@pytest.fixture(scope="module")
def box():
    return jaxmcv.load_scene("cornell-box:lights=32", resolution=(4, 4))


def test_mean_of_the_samples_in_any_passes(box):
    """With the independent sampler the replicates take the estimator's own samples, so MC's mean
    of R means of equal counts is its mean of all samples (to float rounding); and passes of 8
    samples (2 per replicate) give the image and variance of one call."""
    key = jax.random.key(5)
    mc = jaxmcv.MC(light_sampler="tree", sampler="independent")
    est = jaxmcv.Replicates(mc, R)
    a, b = jaxmcv.render(box, mc, key=key, spp=32), jaxmcv.render(box, est, key=key, spp=32)
    # float32: the same 32 samples summed in another order (4 streamed means, then their mean), so the
    # difference scales with the largest sample (up to 10x a pixel's mean here), not with the mean:
    # atol 1e-6 is about 16 ulps of 1.0 (the legacy emitters differed by 1.5e-7 on a pixel of 0.019)
    np.testing.assert_allclose(np.asarray(b.rgb), np.asarray(a.rgb), rtol=2e-6, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(b.variance))) and np.all(np.asarray(b.variance) >= 0)
    passes = jaxmcv.render_passes(box, est, key=key, spp=32, pass_spp=8, progress=False)
    # passes merge the streamed moments in another order (equal up to float rounding, as above); the
    # variance is a difference of the replicates' means, so their rounding weighs more in it
    np.testing.assert_allclose(passes.rgb, np.asarray(b.rgb), rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(passes.variance, np.asarray(b.variance), rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("make", [lambda: jaxmcv.MC(light_sampler="tree", sampler="stratified"),
                                  lambda: jaxmcv.RMC(sampler="stratified"),
                                  lambda: jaxmcv.MCV(sampler="stratified")], ids=["mc", "rmc", "mcv"])
def test_calibrated_with_the_stratified_sampler(box, make):
    """The replicates' variance estimate over 256 keys, as `jaxmcv.sweep`'s calibration (its
    estimate over the variance across keys, luminance-weighted over 16 pixels), is in 0.8–1.25
    with the stratified sampler, whose own estimate is conservative. The estimate is unbiased (the
    R estimates are i.i.d.), so the ratio's error is the sampling error: per pixel s² over 256 keys
    has a relative standard error of √(2/255) ≈ 9% and the mean estimate about √(2/(3·256)) ≈ 5%;
    the band is more than twice their combined 10% even before averaging over the pixels."""
    keys = list(jax.random.split(jax.random.key(17), 256))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedWarning)   # RMC's and MCV's fits at 4 spp a replicate
        row = jaxmcv.sweep(box, jaxmcv.Replicates(make(), R), spp=16, keys=keys, progress=False)[0]
    assert 0.8 <= row.calibration <= 1.25, row.calibration


@pytest.mark.parametrize("count", [1, 0, -2, 2.5, True])
def test_bad_count(count):
    with pytest.raises(ValueError, match="count must be an integer >= 2"):
        jaxmcv.Replicates(jaxmcv.MC(sampler="independent"), count)


def test_bad_estimator_and_budget(box):
    with pytest.raises(ValueError, match="estimator must be a jaxmcv estimator"):
        jaxmcv.Replicates("mc", 2)
    with pytest.raises(ValueError, match="not itself replicated"):
        jaxmcv.Replicates(jaxmcv.Replicates(jaxmcv.MC(sampler="independent"), 2), 2)
    with pytest.raises(RenderError, match=r"spp=6 must be a multiple of the count"):
        jaxmcv.render(box, jaxmcv.Replicates(jaxmcv.MC(sampler="independent"), 4), key=jax.random.key(0), spp=6)


def test_cli_replicates_and_rgb_variance(capsys, tmp_path):
    """`--replicates 2` renders, and the EXR's variance layer holds one variance per channel."""
    out = tmp_path / "r.exr"
    code = main(["render", "cornell-box:lights=4", "--resolution", "4x4", "--spp", "8", "--sampler", "stratified",
                 "--replicates", "2", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    var = io.read_exr_layers(out)["variance"]
    assert var.shape == (4, 4, 3) and np.all(var >= 0)
    assert main(["render", "cornell-box:lights=4", "--resolution", "4x4", "--spp", "6", "--replicates", "4",
                 "--out", str(out), "--quiet"]) != 0
    assert "multiple of the count" in capsys.readouterr().err
    assert main(["render", "cornell-box:lights=4", "--resolution", "4x4", "--spp", "8", "--replicates", "2",
                 "--estimator", "mcv", "--order", "auto", "--out", str(out), "--quiet"]) == 2
    assert "--replicates: does not combine with --order auto" in capsys.readouterr().err


def test_a_batch_may_start_anywhere_in_the_stream(box):
    """The protocol lets a batch start at any index (here after a batch with padding): the state
    is then the one of the aligned batches, each sample in its own replicate's state (MC's sums,
    to float rounding)."""
    from jaxmcv._rendering import draw

    est = jaxmcv.Replicates(jaxmcv.MC(light_sampler="tree", sampler="stratified"), R)
    pix, seed = jnp.arange(16, dtype=jnp.int32), stream_seed(jax.random.key(4))

    @jax.jit
    def run():
        def add(st, i0, S, n):   # samples [i0, i0 + n) in a batch of S
            index = i0 + jnp.arange(S, dtype=jnp.int32)
            return est.accumulate(box, st, pix, draw(seed, pix, index, jnp.arange(S) < n, est))
        one = add(est.init(box, pix), 0, 16, 16)
        parts = add(add(est.init(box, pix), 0, 8, 6), 6, 12, 10)   # starts at 6: 6 mod 4 = 2
        return one, parts

    one, parts = run()
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(parts)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


def test_sweep_refuses_params_of_a_replicates(box):
    with pytest.raises(RenderError, match=r"params and static of a Replicates\(MCV"):
        jaxmcv.sweep(box, jaxmcv.Replicates(jaxmcv.MCV(), 2), spp=8, keys=[jax.random.key(0), jax.random.key(1)],
                     params={"lr": [0.01, 0.1]}, progress=False)


def test_defaults_and_cross_fit_streams():
    """Every estimator defaults to the stratified sampler; RMC's and OptimalMIS's cross-fit halves
    (the parity of the stream index) are then two independent streams, and a Replicates of them
    keeps that split inside each replicate (count × 2 streams)."""
    for est in (jaxmcv.MC(), jaxmcv.RMC(), jaxmcv.MCV(), jaxmcv.TreeSplit(), jaxmcv.OptimalMIS()):
        assert est.sampler == "stratified", est
    assert jaxmcv.RMC().replicates == 2 and jaxmcv.OptimalMIS().replicates == 2
    assert jaxmcv.RMC(cross_fit=False).replicates == 1 and jaxmcv.RMC(sampler="independent").replicates == 1
    assert jaxmcv.MC().replicates == 1 and jaxmcv.MCV(cross_fit=True).replicates == 1
    assert jaxmcv.Replicates(jaxmcv.RMC(), 3).replicates == 6
