"""MCV, the adaptive multiple control variates estimator (jaxmcv.estimators._mcv).

Oracles: an exhaustive sum over every light at every primary sample (unbiased reference), RMC and a
hand-computed stratified MC on the same samples (reductions), synthetic clusters with known sums
(the per-pixel kernel), exact zeros where every sample is occluded, and central finite differences
(two subprocesses started with the module: float64 needs jax_enable_x64, which is global, and
both compile on the other core while the tests run).

Statistics: a render's estimate averaged over R independent keys; its standard error comes from
the spread over the keys, the reference's from its own samples. Aggregates over all pixels must lie
within 3 standard errors, single pixel-channels within 5 (108 of them: a Gaussian exceeds 5σ
somewhere with probability < 1e-4).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from conftest import fast_compile_env, glossy_scene
from jaxmcv.estimators._basis import features
from jaxmcv.estimators._regression import sgd_fit, sgd_fit_centred
from jaxmcv.estimators._allocation import allocate, clusters_of, selection_cdf
from jaxmcv.estimators._mcv import MCV
from jaxmcv.colour import luminance
from jaxmcv.estimators._rmc import RMC
from jaxmcv.integrand import light_contribution, primary, raster_positions
from jaxmcv._rendering import render
from jaxmcv.sampling import CLUSTER, DIM, allocation_uniforms, pixel_samples, stream_seed
from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at

SPP, KEYS = 32, 128
# The statistical configuration: K = 4 (order 1 over 3 dims), fit from 4 samples (8 with cross-fit)
# so that at 32 spp both fitted clusters and clusters without samples occur.
STAT = dict(min_samples_factor=1)


# ----------------------------------------------------------------------------- float64 subprocess

_X64_SCRIPT = r"""
import json, jax
jax.config.update("jax_enable_x64", True)
import equinox as eqx, jax.numpy as jnp
from jaxmcv.estimators._basis import features
from jaxmcv.estimators._allocation import clusters_of
from jaxmcv.estimators._mcv import MCV
from jaxmcv.sampling import DIM, allocation_uniforms, stream_seed
out = {}
m = MCV(solver="sgd", lr=0.05, min_samples_factor=1)
keys = jax.random.split(jax.random.key(0), 8)
def one(mm, V, key):
    u = jax.random.uniform(key, (32, DIM))
    c = clusters_of(V, allocation_uniforms(stream_seed(jax.random.fold_in(key, 1)), 0, jnp.arange(32)))
    y = (1 + jnp.arange(4.0))[c] * 3 * u[:, 2] ** 2 * (1 + u[:, 3])
    phi = jax.vmap(features, in_axes=(None, 0))(mm.basis, u[:, jnp.array([2, 3, 4])])
    o, v, _ = mm.pixel(V, c, y, y[:, None] * jnp.array([1.0, 0.5, 0.25]), phi)   # no emission
    return jnp.sum(o) + jnp.sum(v)
def loss(lr, V):
    return jnp.sum(jax.vmap(lambda k: one(eqx.tree_at(lambda e: e.lr, m, lr), V, k))(keys))
f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
V = jnp.array([0.5, 0.3, 0.18, 0.02])   # the last cluster: V S = 0.64, Horvitz-Thompson
v, (g, gV) = f(0.05, V)
h = 1e-6
fd = (f(0.05 + h, V)[0] - f(0.05 - h, V)[0]) / (2 * h)
out["kernel"] = dict(dtype=str(v.dtype), grad=float(g), fd=float(fd), grad_V=[float(t) for t in gV])
try:
    import jaxmcv
    from jaxmcv._rendering import render
    s = jaxmcv.load_scene("lit-plane:lights=2", resolution=(2, 2))
    mr = MCV(lr=0.05, min_samples_factor=1)
    def rloss(lr):
        r = render(s, eqx.tree_at(lambda e: e.lr, mr, lr), spp=32, key=jax.random.key(4))
        return jnp.sum(r.rgb) + 1e-3 * jnp.sum(r.variance)
    fr = jax.jit(jax.value_and_grad(rloss))
    v, g = fr(0.05)
    fd = (fr(0.05 + h)[0] - fr(0.05 - h)[0]) / (2 * h)
    out["render"] = dict(dtype=str(v.dtype), grad=float(g), fd=float(fd))
except Exception as e:
    out["render"] = dict(error=f"{type(e).__name__}: {e}"[:400])
print(json.dumps(out))
"""
# float32, end to end in the light-tree regime with random allocation and a cap that merges (the
# lax.cond / while_loop merge path on the reverse pass): d/d(lr, importance_power, floor).
_GRAD_SCRIPT = r"""
import json, jax
import equinox as eqx, jax.numpy as jnp, jaxmcv
from jaxmcv.estimators._mcv import MCV
from jaxmcv._rendering import render
s = jaxmcv.load_scene("cornell-box:lights=12,seed=2", resolution=(3, 3))
m = MCV(lr=0.05, min_samples_factor=1, max_cut=4, max_clusters=4, allocation="random")
def loss(lr, power, floor):   # power and floor traced beside lr; render refuses their gradients
    e = eqx.tree_at(lambda e: (e.lr, e.importance_power, e.floor), m, (lr, power, floor))
    r = render(s, e, spp=32, key=jax.random.key(4))
    return jnp.sum(r.rgb) + 1e-3 * jnp.sum(r.variance), r.stats["merged"].sum()
f = jax.jit(jax.value_and_grad(loss, has_aux=True))
x = (jnp.float32(0.05), jnp.float32(1.0), jnp.float32(0.02))
(v, merged), g = f(*x)
h = 2e-3
fd = (float(f(x[0] + h, x[1], x[2])[0][0]) - float(f(x[0] - h, x[1], x[2])[0][0])) / (2 * h)
try:
    jax.grad(lambda p: loss(x[0], p, x[2])[0])(x[1])
    refused = False
except jaxmcv.RenderError as e:
    refused = "importance_power" in str(e)
print(json.dumps(dict(dtype=str(v.dtype), merged=int(merged), grad=[float(g)], fd=fd, refused=refused)))
"""
_PROCS = {}


@pytest.fixture(scope="module", autouse=True)
def _subprocesses():
    """Start the gradient runs (the float64 one needs jax_enable_x64, which is global) as the
    module begins, so that they compile on the other core while the tests run."""
    for name, script in (("x64", _X64_SCRIPT), ("grad", _GRAD_SCRIPT)):
        _PROCS[name] = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True,
                                        env=fast_compile_env(JAX_PLATFORMS="cpu"))  # gradients to tolerances
    yield
    for proc in _PROCS.values():
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def _result(name):
    out, err = _PROCS[name].communicate(timeout=600)
    assert _PROCS[name].returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- helpers

def exhaustive_values(scene, spp, key):
    """F̂(x_s, l, y_s) for every light l at every primary sample s (the samples `render` uses for
    this key and spp): (P, S, N, 3), and each sample's Le (P, S, 3). Adapted from test_render_mc."""
    W, H = scene.resolution
    pix = jnp.arange(W * H)
    u = jax.vmap(lambda p: pixel_samples(stream_seed(key), p, jnp.arange(spp)))(pix).reshape(-1, DIM)
    surf = primary(scene, raster_positions(jnp.repeat(pix, spp), u, W))

    def per_light(_, l):
        return None, light_contribution(scene, surf, jnp.full(u.shape[0], l), u).F

    _, F = jax.lax.scan(per_light, None, jnp.arange(scene.num_lights))       # (N, P*S, 3)
    return jnp.moveaxis(F, 0, 1).reshape(W * H, spp, -1, 3), surf.Le.reshape(W * H, spp, 3)


_exhaustive = jax.jit(exhaustive_values, static_argnums=1)


def scaled(scene, s):
    """The scene with every emitter's radiance (and the tree's power) times s."""
    return eqx.tree_at(lambda sc: (sc.lights.L, sc.lights.power, sc.light_tree.phi), scene,
                       (scene.lights.L * s, scene.lights.power * s, scene.light_tree.phi * s))


def renders(scene, est, spp, keys):
    """rgb (R, H, W, 3) over keys, plus the first render's Estimate."""
    out = [render(scene, est, spp=spp, key=jax.random.key(int(k))) for k in keys]
    return np.stack([np.asarray(e.rgb, np.float64) for e in out]), out[0]


REF_SPP, REF_KEY = 1024, 12345


@pytest.fixture(scope="module")
def cornell():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(6, 6))


@pytest.fixture(scope="module")
def reference(cornell):
    """Exhaustive-sum reference of the 6x6 cornell box: mean (H, W, 3), variance of the mean, the
    variance of each pixel's channel sum, and the per-light values F (P, S, N, 3), Le (P, S, 3)."""
    F, Le = (np.asarray(x, np.float64) for x in _exhaustive(cornell, REF_SPP, jax.random.key(REF_KEY)))
    v = F.sum(axis=2) + Le                                                  # (P, S, 3)
    W, H = cornell.resolution
    mean = v.mean(1).reshape(H, W, 3)
    var = (v.var(1, ddof=1) / v.shape[1]).reshape(H, W, 3)
    var_sum = (v.sum(-1).var(1, ddof=1) / v.shape[1]).reshape(H, W)
    return mean, var, var_sum, F, Le


@pytest.fixture(scope="module")
def crossfit_runs(cornell):
    """Cross-fitted LS, stratified allocation, KEYS renders at SPP."""
    est = MCV(solver="ls", cross_fit=True, **{"sampler": "independent", **STAT})     # unresolved: the bound (40 = N) slots
    rgb, first = renders(cornell, est, SPP, range(KEYS))
    return est, rgb, first


def check_unbiased(rgb, reference, what):
    """rgb (R, H, W, 3) from independent keys against the reference; returns (z_agg, worst z)."""
    ref, ref_var, ref_var_sum = reference[:3]
    R = rgb.shape[0]
    mean = rgb.mean(0)
    var = rgb.var(0, ddof=1) / R + ref_var
    z = (mean - ref) / np.sqrt(np.maximum(var, 1e-30))
    agg = rgb.sum(axis=(1, 2, 3))                        # per key; channels and pixels correlate
    z_agg = (agg.mean() - ref.sum()) / math.sqrt(agg.var(ddof=1) / R + ref_var_sum.sum())
    print(f"\n{what}: aggregate {z_agg:+.2f} SE, worst pixel-channel {np.abs(z).max():.2f} SE, "
          f"relative bias {(mean.sum() - ref.sum()) / ref.sum():+.4f}")
    assert abs(z_agg) < 3, f"{what}: aggregate error {z_agg:.2f} standard errors"
    assert np.abs(z).max() < 5, f"{what}: worst pixel {np.abs(z).max():.2f} standard errors"
    return z_agg, np.abs(z).max()


# ----------------------------------------------------------------------------- unbiasedness, bias

@pytest.mark.slow
def test_unbiased_crossfit_stratified(cornell, crossfit_runs, reference):
    """Cross-fitted CVs with stratified allocation match the exhaustive sum on a box with
    occluders, with clusters that get no samples (Horvitz–Thompson) and fitted clusters present."""
    est, rgb, first = crossfit_runs
    stats = {k: np.asarray(v) for k, v in first.stats.items()}
    assert stats["empty_clusters"].sum() > 0 and stats["fitted_clusters"].sum() > 0
    assert np.all(stats["num_clusters"] <= est.num_slots(cornell)) and not stats["merged"].any()
    var = np.asarray(first.variance)
    assert np.all(np.isfinite(var)) and np.all(var >= 0)
    check_unbiased(rgb, reference, "cross-fit LS, stratified")


@pytest.mark.slow
def test_unbiased_crossfit_over_four_passes(cornell, reference):
    """Cross-fitted LS rendered as the CLI renders, in passes (`render_passes`, 4 passes of SPP/4
    spp, the fits over all SPP samples): the mean over 64 keys matches the exhaustive sum (3 SE
    aggregate, 5 SE worst pixel-channel, `check_unbiased`)."""
    from jaxmcv.progressive import Passes, render_passes

    est = MCV(solver="ls", cross_fit=True, **{"sampler": "independent", **STAT}).prepare(cornell)
    programs = Passes(cornell, est, pass_spp=SPP // 4)
    reps = [render_passes(cornell, est, key=jax.random.key(3000 + k), spp=SPP, pass_spp=SPP // 4, progress=False,
                          programs=programs) for k in range(64)]
    assert all(r.passes == 4 and r.spp == SPP for r in reps)
    assert sum(float(r.stats["fitted_clusters"].sum()) for r in reps) > 0
    check_unbiased(np.stack([r.rgb.astype(np.float64) for r in reps]), reference, "cross-fit LS, 4 passes")


@pytest.mark.slow
def test_same_sample_bias_is_measured(cornell, reference, crossfit_runs):
    """The paper's same-sample fit (the default: one SGD pass at lr 0.01, stratified allocation):
    its bias is measured on the same keys as the (unbiased) cross-fit runs, so the paired difference
    (which only fitted clusters make: the others are identical) resolves it; printed next to the
    RMSE of one render, and asserted finite and below that RMSE."""
    ref = reference[0]
    rgb, _ = renders(cornell, MCV(**{"sampler": "independent", **STAT}), SPP, range(KEYS))          # the same keys as cross-fit
    cf = crossfit_runs[1]
    R, scale = rgb.shape[0], ref.sum()
    rel = lambda x: x.sum(axis=(1, 2, 3)) / scale  # noqa: E731   per key, relative to the image sum
    bias, se = rel(rgb).mean() - 1, rel(rgb).std(ddof=1) / math.sqrt(R)
    cf_bias, cf_se = rel(cf).mean() - 1, rel(cf).std(ddof=1) / math.sqrt(R)
    d = rel(rgb) - rel(cf)
    paired, paired_se = d.mean(), d.std(ddof=1) / math.sqrt(R)
    rmse = math.sqrt(np.mean((rgb - ref) ** 2)) / np.sqrt(np.mean(ref ** 2))
    cf_rmse = math.sqrt(np.mean((cf - ref) ** 2)) / np.sqrt(np.mean(ref ** 2))
    px = (rgb.mean(0) - cf.mean(0)).sum(-1) / np.maximum(ref.sum(-1), 1e-6)
    print(f"\nsame-sample SGD (default): bias vs reference {bias:+.4f} ± {se:.4f}, paired vs cross-fit "
          f"{paired:+.4f} ± {paired_se:.4f} (relative to the image sum), worst pixel (paired) "
          f"{px.flat[np.abs(px).argmax()]:+.3f}; relative RMSE of one render {rmse:.3f}. Cross-fit LS: "
          f"bias {cf_bias:+.4f} ± {cf_se:.4f}, RMSE {cf_rmse:.3f} ({SPP} spp, {R} keys, reference {REF_SPP} spp)")
    assert np.all(np.isfinite(rgb))
    assert abs(bias) < rmse and abs(paired) < rmse


def _synthetic(m: MCV, V, F, S, key):
    """One synthetic pixel: clusters with known sums F_c, y = F_c · 3 u² (E = F_c) allocated as a
    render does (`clusters_of`); returns the luminance estimate."""
    u = jax.random.uniform(key, (S, DIM))
    t = allocation_uniforms(stream_seed(jax.random.fold_in(key, 1)), 0, jnp.arange(S))
    c = clusters_of(V, t if m.allocation == "stratified" else u[:, CLUSTER])
    y = F[c] * 3 * u[:, 2] ** 2
    phi = jax.vmap(features, in_axes=(None, 0))(m.basis, u[:, jnp.array([2, 3, 4])])
    rgb = y[:, None] * jnp.array([1.0, 1.0, 1.0])
    out, var, _ = m.pixel(V, c, y, rgb, phi)
    return luminance(out), jnp.all(jnp.isfinite(var))


def _footprint_Le(u):
    """A synthetic emitter footprint over the pixel, u (..., 2) in [0, 1)²: radiance 2 on the
    half-plane u_x + 0.3 u_y < 0.62 (area 0.62 − 0.15 = 0.47) and 5 on a disc of radius 0.05 at
    (0.8, 0.3), smaller than a 4x4 cell (area π/400, disjoint from the half-plane); RGB (1, ½, ¼)."""
    edge = (u[..., 0] + 0.3 * u[..., 1] < 0.62).astype(jnp.float32)
    disc = (jnp.sum((u - jnp.array([0.8, 0.3])) ** 2, -1) < 0.05 ** 2).astype(jnp.float32)
    return (2 * edge + 5 * disc)[..., None] * jnp.array([1.0, 0.5, 0.25])


def test_emission_cv_unbiased_and_reduces_variance():
    """The rep points' emission as a CV for the camera-seen emission (module doc, 8) on a synthetic
    footprint with a known integral (2 · 0.47 + 5 π/400 per unit colour): over 4096 keys at S = 16,
    the cross-fit (split-α) estimate lies within 3 standard errors of it, the same-sample one's
    bias is measured and below a tenth of one estimate's RMSE, and the variance is lower than the
    plain mean's by more than 2× (measured 2.3–2.5×: the edge crosses 5 of the 16 cells, and the
    rep points miss the disc)."""
    from jaxmcv.estimators._clusters import rep_offsets
    from jaxmcv.estimators._emission import emission_cv, emission_estimate
    from jaxmcv.estimators._moments import moments_init, moments_update

    exact = (2 * 0.47 + 5 * math.pi / 400) * np.array([1.0, 0.5, 0.25])
    Le_rep = _footprint_Le(jnp.asarray(rep_offsets(16), jnp.float32))
    S, R = 16, 4096

    def one(key, cross_fit, use_cv):
        u = jax.random.uniform(key, (S, 2))
        Le = _footprint_Le(u)
        g, G = emission_cv(Le_rep, u)
        if not use_cv:
            g, G = jnp.zeros_like(g), jnp.zeros_like(G)
        even = jnp.arange(S) % 2 == 0
        halves = jnp.stack([even, ~even]) if cross_fit else jnp.ones((1, S), bool)   # as MCV splits them
        em = jax.vmap(lambda m: moments_update(moments_init(6), jnp.concatenate([Le, g], -1), m))(halves)
        return emission_estimate(em, G)

    keys = jax.random.split(jax.random.key(17), R)
    out = {}
    for cf, cv in ((True, True), (False, True), (False, False)):
        est, var = jax.jit(jax.vmap(lambda k: one(k, cf, cv)))(keys)
        est, var = np.asarray(est, np.float64), np.asarray(var, np.float64)
        assert np.all(np.isfinite(est)) and np.all(var >= 0)
        out[cf, cv] = est
    for (cf, cv), est in out.items():
        z = (est.mean(0) - exact) / (est.std(0, ddof=1) / math.sqrt(R))
        print(f"\nemission cross_fit={cf} cv={cv}: mean {est.mean(0)[0]:.5f} vs {exact[0]:.5f} "
              f"({z[0]:+.2f} SE), variance {est.var(0)[0]:.3e}")
    cf = out[True, True]
    assert np.all(np.abs(cf.mean(0) - exact) < 3 * cf.std(0, ddof=1) / math.sqrt(R))
    ss = out[False, True]
    rmse = np.sqrt(np.mean((ss - exact) ** 2, axis=0))
    assert np.all(np.abs(ss.mean(0) - exact) < 0.1 * rmse)
    plain = out[False, False]
    assert np.all(np.abs(plain.mean(0) - exact) < 3 * plain.std(0, ddof=1) / math.sqrt(R))
    assert np.all(plain.var(0) > 2 * cf.var(0)) and np.all(plain.var(0) > 2 * ss.var(0))


def test_kernel_unbiased_for_both_allocations():
    """The per-pixel kernel on synthetic clusters (V·S from 8 down to 0.16, so CV, mean and HT forms
    all occur; rare clusters are the brightest): cross-fit is unbiased within 3 SE for both
    allocations, at 16 and at 1 sample; the (default) same-sample bias is printed."""
    V = jnp.array([0.5, 0.3, 0.1, 0.06, 0.03, 0.01])
    F = jnp.array([1.0, 1.0, 2.0, 3.0, 5.0, 8.0])
    truth = float(F.sum())
    keys = jax.random.split(jax.random.key(5), 4096)
    # (At S = 1 every stratified cluster is in the Horvitz–Thompson form, and P(n_c >= 1) = V_c = π_c.)
    configs = (("stratified", True, 16), ("random", True, 16), ("stratified", True, 1), ("stratified", False, 16))
    models = [MCV(solver="ls", allocation=a, cross_fit=x, min_samples_factor=1, sampler="independent") for a, x, _ in configs]

    # One program per model, run one after another: with all four in one program XLA ran their
    # batched Cholesky custom calls concurrently, and twice in CI that left two XLA threads blocked
    # on a mutex inside jaxlib/cpu/_lapack.so for good. The solve no longer calls LAPACK
    # (_regression._cholesky); the programs stay separate, which costs nothing here.
    def run(m, S):
        return jax.block_until_ready(jax.jit(jax.vmap(lambda k: _synthetic(m, V, F, S, k)))(keys))

    lines = []
    for (alloc, cross, S), m in zip(configs, models):
        est, ok = run(m, S)
        est = np.asarray(est, np.float64)
        assert np.all(np.isfinite(est)) and np.all(np.asarray(ok))
        z = (est.mean() - truth) / (est.std(ddof=1) / math.sqrt(len(est)))
        lines.append(f"{alloc:10s} cross_fit={cross!s:5s} S={S:2d}: bias {est.mean() / truth - 1:+.4f} "
                     f"({z:+.2f} SE), rel. RMSE {np.sqrt(np.mean((est - truth) ** 2)) / truth:.3f}")
        if cross:
            assert abs(z) < 3, lines[-1]
    print("\n" + "\n".join(lines))


def test_stratified_layout_pools_the_horvitz_thompson_clusters():
    """Heavy and light clusters interleaved in index order (V 0.125 / 0.025, F ∝ V within ±20%, as
    a light cut's importance gives): the render's CDF layout (by decreasing V, `clusters_of`) puts
    the Horvitz–Thompson clusters in one interval, whose count is then nearly fixed. In index order
    each light cluster's count rounds on its own and the pool's count noise added variance (4.1x at
    16 spp, 3.7x at 32 and 2.8x at 64 here; relMSE x spp on lit-plane:lights=64 was 5x higher at 32
    and 48 spp than at 16 or 128). The layout must at least halve the variance at 16–64 spp; the
    estimator stays unbiased (3 SE), and its variance estimate (the pool's, `_pool_variance`;
    before it, the Poisson form clamped at π ≥ 1 gave 0.14–0.46 of the truth on lit-plane) is
    within 0.6–1.3 of the variance over 4096 keys (whose own relative SE is about 3%; the estimate
    is an approximation that ignores the net's stratification, hence the band)."""
    V = jnp.array([0.125, 0.025] * 6) / 0.9
    F = V * (1 + 0.2 * jnp.cos(jnp.arange(12.0)))
    L = float(F.sum())
    m = MCV(order=0, solver="ls", emission_cv=False, sampler="independent")
    keys = jax.random.split(jax.random.key(11), 4096)

    def one(S, key, layout):
        u = jax.random.uniform(key, (S, DIM))
        t = allocation_uniforms(stream_seed(jax.random.fold_in(key, 1)), 0, jnp.arange(S))
        c = clusters_of(V, t) if layout == "render" else allocate(selection_cdf(V)[0], t)
        y = F[c] * (1 + 0.3 * (u[:, 2] - 0.5))
        phi = jax.vmap(features, in_axes=(None, 0))(m.basis, u[:, jnp.array([2, 3, 4])])
        out, var, _ = m.pixel(V, c, y, y[:, None] * jnp.ones(3), phi)
        return out[0], var[0]

    for S in (16, 32, 64):   # one program per S for both layouts
        (e, v), (e_idx, _) = jax.jit(jax.vmap(lambda k: (one(S, k, "render"), one(S, k, "index"))))(keys)
        e, e_idx = np.asarray(e, np.float64), np.asarray(e_idx, np.float64)
        z = (e.mean() - L) / (e.std(ddof=1) / math.sqrt(len(e)))
        calib = float(np.mean(v)) / e.var(ddof=1)
        print(f"S={S}: variance {e.var():.3g} (index order {e_idx.var():.3g}), bias {z:+.2f} SE, calibration {calib:.2f}")
        assert abs(z) < 3
        assert e.var() < 0.5 * e_idx.var()
        assert 0.6 < calib < 1.3


def test_sgd_started_at_the_mean_keeps_a_constant_exact():
    """A cluster whose samples all have the same value y = 2: from the mean (the default) the SGD
    gradient is 0 at the start, so the fit stays at g = 2 with zero residuals; from zero (the
    paper's start) one pass at lr 0.01 over 24 samples moves the constant only part of the way
    (1 − 0.99^24 ≈ 21% if the features were constant 1) and picks up slopes on the way."""
    u = jax.random.uniform(jax.random.key(2), (24, 3))
    phi = jax.vmap(features, in_axes=(None, 0))(MCV(sampler="independent").basis, u)
    y = jnp.full((24,), 2.0)
    c = jnp.zeros((24,), jnp.int32)
    mask = jnp.ones((24,), bool)
    z = jnp.zeros((1,))
    mean_fit, _, _ = sgd_fit_centred(phi, y, c, 1, 0.01, mask, jnp.zeros((1, 4)), z, z)   # sgd_init="mean"
    zero_fit = sgd_fit(phi, y, c, 1, lr=0.01, mask=mask)                                  # sgd_init="zero"
    np.testing.assert_array_equal(np.asarray(mean_fit), [[2.0, 0.0, 0.0, 0.0]])
    assert float(jnp.abs(y - phi @ mean_fit[0]).max()) == 0.0
    assert 0.2 < float(zero_fit[0, 0]) < 1.2 and float(jnp.abs(zero_fit[0, 1:]).max()) > 1e-3


# ----------------------------------------------------------------------------- reductions

@pytest.mark.slow
def test_one_cluster_reduces_to_rmc_with_ten_thousand_lights():
    """max_clusters=1 on 10^4 lights: every pixel's clusters (up to 241) merge upward into the root,
    and one cluster sampled by the light tree is RMC with the same basis and light_sampler="tree",
    on the same samples (lit-plane: no emitter in view, so Le = 0)."""
    scene = jaxmcv.load_scene("lit-plane:lights=10000,seed=1", resolution=(4, 4))
    P, S = 16, 16
    key = jax.random.key(3)
    # sgd_init="zero": RMC's SGD starts at 0 (Salaün's), MCV's default starts at the mean
    mcv = MCV(order=1, solver="sgd", max_clusters=1, basis_dims="light", sgd_init="zero", sampler="independent")
    rmc = RMC(order=1, solver="sgd", basis_dims="light", light_sampler="tree", cross_fit=False, sampler="independent")   # MCV's same-sample fit
    ra, rb = render(scene, mcv, spp=S, key=key), render(scene, rmc, spp=S, key=key)   # the same samples
    (a, va, stats), (b, vb) = (ra.rgb, ra.variance, ra.stats), (rb.rgb, rb.variance)
    assert np.all(np.asarray(stats["num_clusters"]) == 1) and np.asarray(stats["merged"]).all()
    assert np.asarray(stats["fitted_clusters"]).sum() == P
    assert np.all(np.isfinite(np.asarray(a))) and np.asarray(a).sum() > 0
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(va), np.asarray(vb), rtol=2e-4, atol=1e-9)


def test_per_light_order0_is_stratified_mc(cornell, reference):
    """Per-light clusters (N <= per_light_max) with order 0: the estimate is stratified MC over the
    lights, computed here by hand from the same samples (systematic allocation (s + ξ)/S) and the
    exhaustive per-light values of the reference run (same key, same spp); emission by its plain
    mean (emission_cv=False), as stratified MC has it."""
    key = jax.random.key(REF_KEY)
    est = render(cornell, MCV(order=0, per_light_max=64, emission_cv=False, sampler="independent"), spp=REF_SPP, key=key)
    F, Le = reference[3], reference[4]
    P, S, N, _ = F.shape
    t = np.asarray(jax.vmap(lambda p: allocation_uniforms(stream_seed(key), p, jnp.arange(S)))(jnp.arange(P)))
    hand = Le.mean(axis=1)
    # S = 1024 = 2^10 samples stratify [0, 1) into 1024 intervals with one point each, so a light
    # (width 1/N >= 2/S) always gets floor or ceil of S/N samples: its mean is the stratum's estimate.
    assert S >= 2 * N
    cdf = np.asarray(selection_cdf(jnp.full((N,), 1.0 / N))[0])   # the CDF the render inverts
    for p in range(P):
        c = np.minimum(np.searchsorted(cdf, t[p], side="right"), N - 1)
        for light in range(N):
            hand[p] += F[p, c == light, light].mean(axis=0)
    np.testing.assert_allclose(np.asarray(est.rgb).reshape(P, 3), hand, rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(est.stats["num_clusters"]) == N)


@pytest.mark.slow
def test_stratified_sampler_matches_the_exhaustive_sum(cornell, reference):
    """`sampler="stratified"` (the configuration benchmarks/mcv.py measures best) with cross-fitted
    LS: its two halves are placed jointly, so cross-fit is only nearly unbiased (module doc, 5);
    over 64 keys the mean still matches the exhaustive sum (3 SE aggregate, 5 SE worst
    pixel-channel, `check_unbiased`), so any bias from that dependence is below what 64 keys
    resolve."""
    est = MCV(solver="ls", cross_fit=True, sampler="stratified", **STAT)
    rgb, first = renders(cornell, est, SPP, range(2000, 2064))
    assert np.all(np.isfinite(np.asarray(first.variance)))
    check_unbiased(rgb, reference, "cross-fit LS, stratified sampler")


# ----------------------------------------------------------------------------- MIS

@pytest.mark.slow
def test_mis_crossfit_unbiased_many_lights(cornell, reference):
    """MIS (balance) with BSDF sampling in the light-tree regime: the BSDF sample's light pdf is
    the pixel's cluster mixture V_c p(l | c); any slip in it (wrong cluster, missing V_c) breaks
    w_light + w_bsdf = 1 and biases the image. Cross-fitted LS, so the estimate is unbiased; 3 SE
    aggregate, 5 SE worst pixel-channel (`check_unbiased`), over 64 keys (half of the other
    unbiasedness tests' KEYS, for the suite's time; the SE comes from the same keys)."""
    est = MCV(solver="ls", cross_fit=True, mis="balance", **{"sampler": "independent", **STAT})
    rgb, first = renders(cornell, est, SPP, range(1000, 1064))
    assert np.all(np.isfinite(np.asarray(first.variance)))
    check_unbiased(rgb, reference, "cross-fit LS + MIS balance")


@pytest.fixture(scope="module")
def glossy():
    """The glossy test scene (2 lights), its exhaustive-sum reference (4096 spp) as (mean, var,
    var_sum), and renders of MCV with and without MIS in both regimes."""
    scene = glossy_scene()
    F, Le = (np.asarray(x, np.float64) for x in _exhaustive(scene, 4096, jax.random.key(77)))
    v = F.sum(axis=2) + Le
    W, H = scene.resolution
    ref = (v.mean(1).reshape(H, W, 3), (v.var(1, ddof=1) / v.shape[1]).reshape(H, W, 3),
           (v.sum(-1).var(1, ddof=1) / v.shape[1]).reshape(H, W))
    keys = range(200, 216)  # 16 keys: the unbiasedness check's s.e. is over keys, so any number is valid
    runs = {}
    # light sampling alone in the per-light regime only (the variance comparison; the CI budget: one
    # compilation fewer). The tree regime's MIS is checked for bias here and, with many lights, by
    # test_mis_crossfit_unbiased_many_lights.
    for regime, plm, modes in (("per light", 8, ("none", "power")), ("tree", 0, ("power",))):
        for mis in modes:
            est = MCV(solver="ls", cross_fit=True, per_light_max=plm, mis=mis, **{"sampler": "independent", **STAT})
            runs[regime, mis] = renders(scene, est, 128, keys)[0]
    return scene, ref, runs


@pytest.mark.slow
@pytest.mark.parametrize("regime", ["per light", "tree"])
def test_mis_glossy_unbiased_and_lower_variance(glossy, regime):
    """On a rough-conductor floor, MCV with MIS (power heuristic) matches the exhaustive sum in
    either regime (3 SE aggregate, 5 SE worst pixel-channel over 16 keys), and in the per-light
    regime its variance over the keys is lower than light sampling's (the reason MIS exists;
    summed over the image; with these keys the ratio is 0.84 per light, and was 0.90 in the tree
    regime, with solid-angle light sampling; 0.72 and 0.85 when it sampled lights by area)."""
    scene, ref, runs = glossy
    assert scene.num_lights == 2
    check_unbiased(runs[regime, "power"], ref, f"MIS power, {regime}")
    if (regime, "none") not in runs:
        return
    var_mis = runs[regime, "power"].var(0, ddof=1).sum()
    var_plain = runs[regime, "none"].var(0, ddof=1).sum()
    print(f"variance over keys: MIS {var_mis:.3e}, light sampling {var_plain:.3e}, ratio {var_mis / var_plain:.2f}")
    assert var_mis < var_plain


# ----------------------------------------------------------------------------- extremes

def test_radiance_scale_tiny_and_huge(cornell, crossfit_runs):
    """Scaling every emitter by 1e-8 or 1e8 scales the estimate (same compile as the cross-fit
    runs): finite, and equal to the scaled base image to float tolerance."""
    est, rgb, first = crossfit_runs
    base, base_var = rgb[0], np.asarray(first.variance, np.float64)
    for s in (1e-8, 1e8):
        e = render(scaled(cornell, s), est, spp=SPP, key=jax.random.key(0))
        out, var = np.asarray(e.rgb, np.float64), np.asarray(e.variance, np.float64)
        assert np.all(np.isfinite(out)) and np.all(np.isfinite(var)) and np.all(var >= 0)
        np.testing.assert_allclose(out / s, base, rtol=2e-3, atol=1e-6 * np.abs(base).max())
        np.testing.assert_allclose(var / s**2, base_var, rtol=1e-2, atol=1e-6 * base_var.max())


def _blocked_scene(block_y):
    """One light at y = 2 over the plane y = 0, and a blocker quad at height ``block_y``: 1 blocks
    every shadow ray, -3 (under the plane) none. The camera (y = 0.9, looking down) sees only the
    plane. Both variants have the same array shapes (one compilation)."""
    plane = RawMesh(np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], float),
                    np.array([[0, 2, 1], [0, 3, 2]]), 0, source="plane")
    blocker = RawMesh(np.array([[-6, block_y, -6], [6, block_y, -6], [6, block_y, 6], [-6, block_y, 6]], float),
                      np.array([[0, 1, 2], [0, 2, 3]]), 0, source="blocker")
    lamp = RawMesh(np.array([[-0.1, 2, -0.1], [0.1, 2, -0.1], [0.0, 2, 0.1]], float),
                   np.array([[0, 1, 2]]), 1, emission=(4.0, 4.0, 4.0), two_sided=True, source="lamp")
    cam = RawCamera(look_at((0, 0.9, 0), (0, 0, 0), (0, 0, 1)), 90.0, (4, 4))
    mats = [RawMaterial("diffuse", name="grey", reflectance=(0.5,) * 3),
            RawMaterial("diffuse", name="black", reflectance=(0, 0, 0))]
    return build_scene(RawScene([plane, blocker, lamp], mats, cam, source="blocked"))


def test_one_light_two_spp_all_occluded():
    """One light, 2 spp (the fewest with a variance): with every shadow ray blocked the image is
    exactly 0 with variance 0; without the blocker it is positive and finite."""
    est = MCV(sampler="independent")
    for block_y, lit in ((1.0, False), (-3.0, True)):
        scene = _blocked_scene(block_y)
        assert scene.num_lights == 1
        e = render(scene, est, spp=2, key=jax.random.key(2))
        rgb, var = np.asarray(e.rgb), np.asarray(e.variance)
        assert np.all(np.isfinite(rgb)) and np.all(np.isfinite(var))
        if lit:
            assert np.all(rgb.sum(-1) > 0)
        else:
            assert np.all(rgb == 0) and np.all(var == 0)


# ----------------------------------------------------------------------------- gradients, API

def test_render_grads_float32():
    """Light-tree regime, random allocation, a merging cap: jax.grad of a rendered loss (Σ rgb + 1e-3 Σ variance)
    w.r.t. lr, with importance_power and floor traced beside it, agrees with central finite
    differences; w.r.t. importance_power the render refuses (tests/test_gradients.py)."""
    r = _result("grad")
    print(f"\nfloat32 render (cornell-box, 12 lights, max_clusters=4): {r}")
    (g_lr,) = r["grad"]
    assert r["merged"] > 0 and r["refused"]
    assert math.isfinite(g_lr) and g_lr != 0 and abs(g_lr - r["fd"]) <= 2e-2 * abs(r["fd"]) + 1e-4


@pytest.fixture(scope="module")
def x64_result():
    return _result("x64")


def test_kernel_grad_lr_float64(x64_result):
    """float64: d/d lr of the per-pixel kernel (SGD fits, Σ rgb + Σ variance over 8 pixels) equals
    central finite differences to 1e-6; the gradient w.r.t. the cluster weights V is finite."""
    r = x64_result["kernel"]
    print(f"\nfloat64 kernel: {r}")
    assert r["dtype"] == "float64"
    assert r["grad"] != 0 and abs(r["grad"] - r["fd"]) <= 1e-6 * abs(r["fd"])
    assert all(math.isfinite(t) for t in r["grad_V"]) and any(t != 0 for t in r["grad_V"])


def test_render_grad_lr_float64(x64_result):
    """float64 end to end: the rendered loss's d/d lr equals central finite differences."""
    r = x64_result["render"]
    print(f"\nfloat64 render: {r}")
    assert "error" not in r, r["error"]
    assert r["dtype"] == "float64" and abs(r["grad"] - r["fd"]) <= 1e-5 * abs(r["fd"])


@pytest.mark.parametrize("kw, match", [
    (dict(order=-1), "order"), (dict(order=1.5), "order"), (dict(solver="adam"), "solver"),
    (dict(rep_points=15), "perfect square"), (dict(rep_points=0), "rep_points"), (dict(max_cut=0), "max_cut"),
    (dict(max_clusters=0), "max_clusters"), (dict(allocation="greedy"), "allocation"),
    (dict(cross_fit="yes"), "cross_fit"), (dict(per_light_max=-1), "per_light_max"),
    (dict(min_samples_factor=-1), "min_samples_factor"), (dict(floor=1.5), "floor"),
    (dict(lr=0.0), "lr"), (dict(lr=float("nan")), "lr"), (dict(threshold=-0.1), "threshold"),
    (dict(basis_dims="xyz"), "basis_dims"), (dict(sampler="sobol"), "sampler"),
    (dict(importance_power=-1), "importance_power"), (dict(lr=[0.1, 0.2]), "lr"),
    (dict(sgd_init="random"), "sgd_init"), (dict(mis="always"), "mis")])
def test_bad_arguments(kw, match):
    with pytest.raises(ValueError, match=match):
        MCV(**{"sampler": "independent", **kw})


def test_pytree_and_static_fields():
    """Continuous knobs are traced leaves; what fixes a shape is static."""
    m = MCV(sampler="independent")
    leaves = jax.tree_util.tree_leaves(m)
    assert len(leaves) == 5 and all(x.shape == () for x in leaves)
    assert m.basis.num_coeffs == 4 and m.min_samples == 12
    assert m.with_max_clusters(7).max_clusters == 7 and m.max_clusters is None
