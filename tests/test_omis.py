"""Optimal MIS (estimators._omis) against oracles: the balance heuristic sample for sample where no
coefficient is fitted, an exhaustive sum over lights where the coefficients act, the features' known
mean, and bad input; for two light selectors ("A+B", Fig. 11) their balance heuristic written out,
one distribution twice, the exhaustive sum, and an exact technique in a synthetic pixel."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from conftest import glossy_scene
from jaxmcv import MC, OptimalMIS, render
from jaxmcv.cli import main
from jaxmcv.errors import RenderError
from jaxmcv.sampling import pixel_samples, stream_seed
from jaxmcv.estimators._moments import moments_update
from jaxmcv.integrand import light_contribution, primary, raster_positions
from jaxmcv.lights._select import select, selection_pmf
from jaxmcv.sampling import BSDF_DIR, BSDF_LOBE, LIGHT_CHOICE, LIGHT_POS
from test_render_mc import _assert_within_se, exhaustive_reference


@pytest.fixture(scope="module")
def box():
    return jaxmcv.load_scene("cornell-box:lights=8,seed=5", resolution=(8, 8))


@pytest.fixture(scope="module")
def glossy():
    return glossy_scene()


def test_without_fitted_coefficients_it_is_the_balance_heuristic(box):
    """β = 0 (min_hits beyond any half's samples) leaves mean(z), which is MC's balance-heuristic
    estimate on the same samples (module doc), to float rounding (1e-5 relative: a few float32 ulp
    of the differently ordered sums)."""
    key = jax.random.key(4)
    bal = render(box, MC(mis="balance", sampler="independent"), spp=16, key=key)
    om = render(box, OptimalMIS(min_hits=10**6, sampler="independent"), spp=16, key=key)
    np.testing.assert_allclose(np.asarray(om.rgb), np.asarray(bal.rgb), rtol=1e-5, atol=1e-7)
    assert np.all(np.asarray(om.stats["fits_used"]) == 0)


def test_the_features_have_mean_zero(box):
    """E[ψ] = 0 (module doc) for both technique sets: the mean of each feature over 4096 samples of
    four pixels within 4 of its standard errors (the features are bounded by 2 / c_t, so the CLT
    holds at this n; 4 SE over 4 + 8 features: a false alarm below 1e-3)."""
    pix = jnp.array([9, 27, 36, 50])
    u = jax.vmap(lambda p: pixel_samples(stream_seed(jax.random.key(2)), p, jnp.arange(4096)))(pix)
    for est in (OptimalMIS(sampler="independent"), OptimalMIS(techniques="per-light", light_sampler="uniform", sampler="independent")):
        _, psi, _ = jax.jit(lambda u, est=est: est.sample_values(box, pix, u))(u)
        psi = np.asarray(psi, np.float64)
        z = psi.mean(0) / (psi.std(0, ddof=1) / math.sqrt(psi.shape[0]) + 1e-12)
        assert np.abs(z).max() < 4, (est.techniques, z)


def _image_sums(scene, est, base: int, R: int = 12, spp: int = 256) -> np.ndarray:
    return np.array([float(np.asarray(render(scene, est, spp=spp, key=jax.random.key(base + r)).rgb, float).sum())
                     for r in range(R)])


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(), dict(techniques="per-light", light_sampler="uniform"), dict(cross_fit=False)],
                         ids=["light+bsdf", "per-light", "same-sample"])
def test_same_mean_as_the_balance_heuristic_where_the_coefficients_act(glossy, kw):
    """On a rough-conductor floor under two large lights, with ``min_hits=2`` so that the
    coefficients act in a large share of the pixels' halves (the first check: 43-47% measured,
    the floor's pixels; at the default 16 they act in 7% here; cross-fitting keeps any β
    unbiased, and the same-sample form's O(1/n) bias is far below the check's standard error),
    the image sum's mean over 12 keys agrees with MC's balance heuristic (unbiased:
    tests/test_render_mc.py) over 12 other keys, within 3 standard errors taken from the spread
    over the keys. Not the renders' own variance estimates:
    light sampling on the glossy floor is heavy-tailed, and they were seen 3.5x below the spread
    over keys for the balance heuristic itself (as in test_render_mc's MIS test)."""
    scene = glossy
    est = OptimalMIS(min_hits=2, **{"sampler": "independent", **kw})
    bal = MC(mis="balance", light_sampler=est.light_sampler, sampler="independent")
    fits = np.asarray(render(scene, est, spp=256, key=jax.random.key(3)).stats["fits_used"])
    assert np.mean(fits) / 2 > 0.3, np.mean(fits) / 2   # the share of halves corrected by a fit
    got, ref = _image_sums(scene, est, 100), _image_sums(scene, bal, 200)
    z = (got.mean() - ref.mean()) / math.sqrt(got.var(ddof=1) / got.size + ref.var(ddof=1) / ref.size)
    assert abs(z) < 3, f"{kw}: means differ by {z:.2f} SE"


def test_scenes_it_cannot_render_are_refused(box):
    with pytest.raises(RenderError, match="at most 16 lights"):
        render(jaxmcv.load_scene("cornell-box:lights=40", resolution=(4, 4)), OptimalMIS(techniques="per-light", sampler="independent"),
               spp=2, key=jax.random.key(0))
    from test_extra_lights import POINT, _scene
    with pytest.raises(RenderError, match="area lights only"):
        render(_scene([POINT]), OptimalMIS(sampler="independent"), spp=2, key=jax.random.key(0))
    with pytest.raises(RenderError, match=r"two light selections of area lights only.*MC\(mis='none'\)"):
        render(_scene([POINT]), OptimalMIS(techniques="uniform+tree", sampler="independent"), spp=2, key=jax.random.key(0))


@pytest.mark.parametrize("kw, message", [
    (dict(techniques="all"), "techniques"), (dict(light_sampler="magic"), "light_sampler"),
    (dict(sampler="sobol"), "sampler"), (dict(cross_fit="yes"), "cross_fit"), (dict(min_hits=-1), "min_hits"),
    (dict(min_hits=2.5), "min_hits"),
    (dict(techniques="tree+uniform"), r"techniques='tree\+uniform'; .*in this order: 'uniform\+tree'"),
    (dict(techniques="tree+tree"), r"techniques='tree\+tree'; .*one technique: MC\(light_sampler='tree'"),
    (dict(techniques="tree+bsdf"), r"techniques='tree\+bsdf'; .*techniques='light\+bsdf', light_sampler='tree'"),
    (dict(techniques="uniform+tree+bsdf"), r"techniques=.*BSDF sampling combines with one light strategy only"),
    (dict(techniques="uniform+tree", light_sampler="tree"), "light_sampler='tree' does not apply to techniques="),
])
def test_bad_arguments_are_refused(kw, message):
    """A bad value names its argument (and for a technique set that names selectors or the BSDF
    but is not one of `TECHNIQUES`, what to write instead)."""
    with pytest.raises(ValueError, match=f"OptimalMIS: {message if '=' in message else message + '='}"):
        OptimalMIS(**{"sampler": "independent", **kw})


def test_cli(capsys, tmp_path):
    out = tmp_path / "o.exr"
    assert main(["render", "cornell-box:lights=8", "--resolution", "4x4", "--spp", "4", "--estimator", "omis",
                 "--techniques", "per-light", "--light-sampler", "uniform", "--out", str(out)]) == 0
    assert out.exists()
    capsys.readouterr()
    assert main(["render", "cornell-box", "--resolution", "4x4", "--spp", "2", "--estimator", "omis",
                 "--mis", "power", "--out", str(tmp_path / "p.exr")]) == 2
    assert "--mis: does not apply to --estimator omis" in capsys.readouterr().err
    # the selector pairs are --techniques choices; --light-sampler does not go with them
    from jaxmcv.cli import build_parser, make_estimator
    args = build_parser().parse_args(["render", "cornell-box", "--estimator", "omis", "--techniques", "uniform+tree",
                                     "--spp", "2", "--out", str(tmp_path / "r.exr")])
    assert make_estimator(args) == OptimalMIS(techniques="uniform+tree")
    assert main(["render", "cornell-box", "--resolution", "4x4", "--spp", "2", "--estimator", "omis",
                 "--techniques", "power+tree", "--light-sampler", "tree", "--out", str(tmp_path / "q.exr")]) == 2
    assert "light_sampler='tree' does not apply to techniques='power+tree'" in capsys.readouterr().err


# ------------------------------------------------------------------ two light selectors ("A+B", Fig. 11)


def _pair_oracle(scene, surf, a, b, u):
    """The balance heuristic of selectors a and b, one light sample by each (a from u[LIGHT_CHOICE],
    u[LIGHT_POS]; b from u[BSDF_LOBE], u[BSDF_DIR]), per sample (N, 3), written from its definition
    with the public selection and integrand functions: Le + Σ_t F̂(X_t) / (p_a(l_t) + p_b(l_t))."""
    total = surf.Le
    for own, uc, up in ((a, u[:, LIGHT_CHOICE], u[:, LIGHT_POS]), (b, u[:, BSDF_LOBE], u[:, BSDF_DIR])):
        light, _ = jax.vmap(lambda p, n, c, own=own: select(scene, own, p, n, c))(surf.p, surf.ns, uc)
        pa, pb = (jax.vmap(lambda p, n, l, s=s: selection_pmf(scene, s, p, n, l))(surf.p, surf.ns, light)
                  for s in (a, b))
        total = total + light_contribution(scene, surf, light, u.at[:, LIGHT_POS].set(up)).F / (pa + pb)[:, None]
    return total


@pytest.fixture(scope="module")
def pair_reference(box):
    """The exhaustive sum over the box's 8 lights at 256 spp (key 7): its mean and variance of the
    mean (jitted as a whole: a third of the eager call's time, which compiles op by op)."""
    return tuple(np.asarray(a) for a in eqx.filter_jit(exhaustive_reference)(box, 256, jax.random.key(7)))


def test_selector_pair_is_unbiased_against_the_exhaustive_sum(box, pair_reference):
    """Uniform + tree with its fitted coefficients (the default ``min_hits``; they act in most
    halves, checked) against the exhaustive sum over the 8 lights at 256 spp, as
    tests/test_render_mc.py judges MC: aggregate within 3 SE, every pixel-channel within 5 SE (192
    pixel-channels: a correct estimator exceeds 5 SE somewhere with probability ≈ 1e-4). The SE
    is the render's own variance estimate (each half's residual variance; a cross-fitted β is
    independent of the half it corrects, so that is the usual estimate of a mean's variance) plus
    the reference's; the render's key differs from the reference's, so the two are independent."""
    ref, ref_var = pair_reference
    est = render(box, OptimalMIS(techniques="uniform+tree", sampler="independent"), spp=128, key=jax.random.key(3))
    assert np.mean(np.asarray(est.stats["fits_used"])) / 2 > 0.5
    diff = np.asarray(est.rgb) - ref
    var = np.asarray(est.variance) + ref_var
    _assert_within_se("uniform+tree", diff, var, diff.sum() / math.sqrt(var.sum()))


@eqx.filter_jit
def _pair_values_and_oracle(scene, pix, u):
    """`OptimalMIS(techniques="uniform+power").sample_values` and `_pair_oracle` of the same samples,
    in one program (the scene an argument, so a scene of the same shapes reuses it): compiled
    apart, the two programs' fusions differ, and float32 spherical-triangle sampling turns a hit
    point's last-ulp differences into up to 1e-3 relative on 2% of the samples."""
    flat = u.reshape(-1, u.shape[-1])
    surf = primary(scene, raster_positions(jnp.repeat(pix, u.shape[1]), flat, scene.resolution[0]))
    return (OptimalMIS(techniques="uniform+power", sampler="independent").sample_values(scene, pix, u),
            _pair_oracle(scene, surf, "uniform", "power", flat))


@pytest.mark.parametrize("powers", ["as built", "equal"])
def test_selector_pair_without_coefficients_is_their_balance_heuristic(box, powers):
    """β = 0 leaves mean(z), and z is the balance heuristic of the two selectors sample for sample
    (`_pair_oracle`, to 1e-5 relative: float32 rounding of the differently grouped ratios), with
    ψ bounded by ±1 (g_A ∈ [0, 2]). Uniform against power selection on the 8-light box: as built
    its lights differ in power and ψ varies; with a uniform power table the two selectors are one
    distribution, so g_A ≡ 1, ψ ≡ 0 exactly, nothing is fitted (the ψ ≡ 0 pixel of
    `test_selector_pair_where_one_technique_is_exact_the_combination_is_exact`) and z is the
    two-sample MC estimate ½ (F̂(X_A) + F̂(X_B)) / p. (The tree's pmfs: the unbiasedness test.)"""
    scene = box
    if powers == "equal":
        n = box.num_lights
        flat = jnp.full(n, 1.0 / n, box.power_table.pmf.dtype)
        scene = eqx.tree_at(lambda s: (s.power_table.cdf, s.power_table.pmf), box,
                            (jnp.cumsum(flat).at[-1].set(1.0), flat))
    pix = jnp.arange(0, 64, 4)
    u = jax.vmap(lambda p: pixel_samples(stream_seed(jax.random.key(6)), p, jnp.arange(32)))(pix)
    (z, psi, hit), ref = jax.tree.map(np.asarray, _pair_values_and_oracle(scene, pix, u))
    np.testing.assert_allclose(z, ref, rtol=1e-5, atol=1e-7)
    assert psi.shape == hit.shape == (z.shape[0], 1) and np.all(np.abs(psi) <= 1 + 1e-6)
    assert 0 < hit.mean() < 1   # some samples' light samples were all occluded or faced away
    if powers == "equal":
        assert np.all(psi == 0)
    else:
        assert np.std(psi) > 0.05


def test_selector_pair_where_one_technique_is_exact_the_combination_is_exact(box):
    """If selector A were exact (F̂ / p_A ≡ F), every sample's value would be z = F·(1 + ψ) (module
    doc): a synthetic pixel with that z over ψ drawn as the pair draws it (uniform against a
    skewed pmf over 4 lights), through the estimator's own `finalize`. The fitted β is F in every
    channel and both halves, so the estimate is F with zero variance (float rounding: 1e-5
    relative), as technique A alone would give; the balance heuristic (β = 0, ``min_hits`` out
    of reach) is mean(z), off by F·mean(ψ). Where ψ ≡ 0 (one distribution twice) nothing is
    fitted and the estimate is mean(z)."""
    rng = np.random.default_rng(0)
    p_a, p_b = np.full(4, 0.25), np.array([0.7, 0.2, 0.07, 0.03])
    g_a = p_a / (0.5 * (p_a + p_b))
    S, F = 256, np.array([0.3, 0.5, 0.2])
    psi = 0.5 * (g_a[rng.choice(4, S, p=p_a)] + g_a[rng.choice(4, S, p=p_b)]) - 1
    noisy = F * (1 + rng.normal(0, 0.3, (S, 3)))
    xs = np.stack([np.concatenate([z, p[:, None], np.ones((S, 1))], axis=1)
                   for z, p in ((F * (1 + psi[:, None]), psi), (noisy, np.zeros(S)))]).astype(np.float32)
    masks = jnp.asarray(np.stack([np.arange(S) % 2 == 0, np.arange(S) % 2 == 1]))
    pixels = jnp.arange(2)
    fitted, balance = (OptimalMIS(techniques="uniform+tree", min_hits=m, sampler="independent") for m in (16, 10**6))

    def run(xs):
        state = jax.vmap(lambda m, x: jax.vmap(moments_update, in_axes=(0, None, 0))(m, x, masks))(
            fitted.init(box, pixels), xs)
        return fitted.finalize(box, state, pixels), balance.finalize(box, state, pixels)

    ((rgb, var, st), (rgb0, var0, st0)) = jax.tree.map(np.asarray, jax.jit(run)(jnp.asarray(xs)))
    np.testing.assert_allclose(rgb[0], F, rtol=1e-5)
    assert np.all(var[0] <= 1e-10 * F ** 2) and st["fits_used"][0] == 2
    np.testing.assert_allclose(rgb0[0], xs[0, :, :3].mean(0), rtol=1e-5)
    assert np.all(var0[0] > 1e-6 * F ** 2) and st0["fits_used"][0] == 0 and abs(psi.mean()) > 1e-3
    np.testing.assert_allclose(rgb[1], xs[1, :, :3].mean(0), rtol=1e-5)   # ψ ≡ 0: nothing to fit
    assert st["fits_used"][1] == 0
