"""Gradients against finite differences, and the extremes: polynomial orders 0 and 3 in float32 and
float64, 1 and 10^5 lights, 1 sample per pixel (the learning-rate sweep 1e-6 … 1e3 is in
tests/test_regression.py).

1. Pathwise gradient against central finite differences, float64, for the traced parameters whose
   effect on a render is continuous given its random numbers: ``lr`` and ``alpha`` of `MCV` (SGD)
   and of `RMC(solver="sgd", fit_test=0)`, in four configurations on cornell-box:lights=32 at 4×4 (`FD_CONFIGS`):
   MCV's default (stratified allocation, light-tree regime, emission CV), random allocation with
   cross-fitting, the per-light regime (``per_light_max=64``: 32 clusters, one per light) with the
   emission CV off, and RMC with SGD. The loss of a key is mean((rgb − ref)²) + mean(variance), ref
   a 1024-spp MC render, so the variance estimate's path is differentiated too. Over 64 keys (one
   jitted program per configuration, vmapped over the keys) the gradient and the central
   difference (L(x + h) − L(x − h)) / 2h use common random numbers, so per key they differ only by
   the difference's truncation, O(h²), and by the rounding of the two float64 losses, about
   ε L / h (`fd_tolerance` states the bounds and their reasons). h = 1e-6 (relative, for lr): no
   discrete decision moves between x − h and x + h, checked per key on the stats that count them
   (fitted, empty and diverged clusters). At lr = 0.01 no SGD step is projected (lr ‖φ‖² ≤ 0.1 at
   order 1 over 3 dimensions, ≤ 0.07 over RMC's 2), so the step bound min(lr, 1/‖φ‖²) has no kink
   there either.

   ``floor`` and ``importance_power`` act through discrete choices (the stratified allocation's
   counts, a cluster's Horvitz–Thompson / CV form, the cut and the merge), so a render's gradient
   with respect to them is not the gradient of the expected loss and no finite difference of a
   render checks it: `jaxmcv.tune` optimises a model of the variance as a function of the cluster
   weights instead, and tests/test_tune.py checks that model. ``threshold`` only moves the cut.
   A render refuses the gradient in these three (tests/test_gradients.py).

2. Sweeps: no NaN or Inf in any image, variance or jitted gradient (reverse mode, of mean(rgb) +
   mean(variance), with respect to every differentiable traced parameter and the lights' radiance
   L) for
   - orders 0 and 3 for MCV SGD, MCV LS and RMC SGD, each pair in float32 or float64 (`SWEEP_32`,
     `SWEEP_64`: every pair and both types, half the compilations), in MCV's per-light regime
     (cornell-box, 2 lights, 2×2, 16 spp, ``min_samples_factor=0.25``): about 8 samples per
     cluster, so the fits at orders 2 and 3 (K = 10, 20 coefficients) are under-determined, the
     ridge's case. d/dL runs back through the fits (the LS solve, the SGD scan), which no traced
     parameter of LS does. The regime and the emission CV (off here, saving a fifth of each
     compilation) do not depend on the order. floor, importance_power and threshold are traced
     but not differentiated (render refuses their gradients, `Estimator.no_gradient`), so one
     program still covers their extremes;
   - 1 light (lit-plane:lights=1) and 10^5 lights (lit-plane:lights=100000, the most a built-in
     takes; about 4 s to build) at 2×2: MC with each light sampler (at 10^5 lights not uniform
     selection, which has no table to break), RMC and MCV;
   - 1 sample per pixel for each estimator (one MCV fitting clusters from a single sample). The
     variance needs two samples, so at spp = 1 it is either NaN everywhere (the documented rule) or
     finite, and the loss is mean(rgb) alone;
   - the cluster weights' extremes (importance_power 0 and 60 with floor 0, floor 1), through the
     light-tree MCV programs above, and a cluster of weight 1e-10 … 1e-40 in the per-pixel kernel.

float64 needs jax_enable_x64, which is global, so the float64 part (finite differences, then the
float64 sweep) runs in one subprocess, this file run as a script, started with the module so that
it compiles on the other core while the float32 tests run here. Compilation dominates, one program
per configuration: measured on the 2-core dev box under a load of 3-5, 9-15 CPU-seconds per sweep
configuration, 13-40 per finite-difference configuration (with its 5 × 64 evaluations), 6-25 per
in-process test.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MC, MCV, RMC, render

KEY = jax.random.key(3)
TRACED = ("lr", "alpha", "floor", "importance_power", "threshold")


@functools.lru_cache(maxsize=None)
def _scene(spec: str, res: tuple[int, int]):
    return jaxmcv.load_scene(spec, resolution=res)


def _params(est) -> tuple[str, ...]:
    """The estimator's traced parameters (none for MC)."""
    return tuple(k for k in TRACED if isinstance(getattr(est, k, None), jax.Array))


def _differentiable(est) -> tuple[str, ...]:
    """The traced parameters a render differentiates: not floor, importance_power or threshold, whose
    gradients render refuses (`Estimator.no_gradient`; tests/test_gradients.py)."""
    return tuple(k for k in _params(est) if k not in est.no_gradient)


def _with(est, p: dict):
    names = tuple(k for k in _params(est) if k in p)   # the others keep est's values
    if not names:
        return est
    return eqx.tree_at(lambda e: tuple(getattr(e, k) for k in names), est, tuple(p[k] for k in names))


def compiled(scene, est, spp, key=KEY, variance_in_loss=True):
    """(f, p0): f(p) -> (loss, Estimate, gradients), one jitted value and reverse-mode gradient of
    mean(rgb) (+ mean(variance)) with respect to p, the estimator's traced parameters and the
    lights' radiance L (the scene is an argument of the program, not a constant of it), and p0
    their values. Other parameter values reuse the compiled program."""

    diff = set(_differentiable(est)) | {"L"}

    def loss(pd, pn, s):   # pd differentiated, pn (the refused parameters) traced only
        p = pd | pn
        s = eqx.tree_at(lambda s: s.lights.L, s, p["L"])
        r = render(s, _with(est, p), spp=spp, key=key)
        return jnp.mean(r.rgb) + (jnp.mean(r.variance) if variance_in_loss else 0.0), r

    jf = jax.jit(jax.value_and_grad(loss, has_aux=True))

    def f(p):
        (v, r), g = jf({k: x for k, x in p.items() if k in diff}, {k: x for k, x in p.items() if k not in diff}, scene)
        return float(v), r, g

    return f, {k: getattr(est, k) for k in _params(est)} | {"L": scene.lights.L}


def value_and_grad(scene, est, spp, **kw):
    f, p0 = compiled(scene, est, spp, **kw)
    return f(p0)


# ------------------------------------------------------------------ the cases (in process, or in the float64 script)

FD_CONFIGS = {   # name: (estimator, keyword arguments, spp); min_samples_factor so that every key fits
    "MCV default (stratified, tree, emission CV)": ("MCV", dict(min_samples_factor=1), 64),
    "MCV random allocation, cross-fit": ("MCV", dict(allocation="random", cross_fit=True, min_samples_factor=1), 64),
    # 32 clusters: V Q = 4 needs 128 spp for the CV form (at 64, V Q = 2 is below 2 + 8 eps Q: all HT)
    "MCV per-light regime, no emission CV": ("MCV", dict(per_light_max=64, emission_cv=False, min_samples_factor=1),
                                             128),
    # fit_test=0: every cross-fitted fit is used, so the gradients run through the fits (RMC's
    # default test would keep none at this budget, and its indicator is piecewise constant)
    "RMC SGD": ("RMC", dict(solver="sgd", fit_test=0.0), 64),
}
FD_SCENE, FD_RES, FD_KEYS, FD_REF_SPP, FD_H = "cornell-box:lights=32", (4, 4), 64, 1024, 1e-6
SWEEP_SCENE, SWEEP_RES, SWEEP_SPP = "cornell-box", (2, 2), 16
# The ends of the orders, 0 (K = 1: the constant only) and 3 (K = 20, the most under-determined),
# for each of MCV SGD, MCV LS and RMC SGD (the CI budget: each configuration is a compilation of
# 10-16 CPU-seconds, in both float types). Orders 1 and 2 of MCV SGD were here too; order 1 is the
# default every other MCV test renders, and order 2 lies between the ends in every quantity the
# sweep checks (K, the ridge's share, the SGD step bound).
# Each (estimator, order) pair runs in one float type only, so that every pair and both float types
# are exercised at half the compilations (the CI budget). float32 keeps order 3 of the LS solve and
# of RMC's SGD, where its conditioning is the tighter (K = 20, under-determined: the ridge's case);
# float64 checks that every array follows the float type, which the order does not change.
SWEEP_32 = [("MCV SGD", 0), ("MCV LS", 3), ("RMC SGD", 3)]
SWEEP_64 = [("MCV SGD", 3), ("MCV LS", 0), ("RMC SGD", 0)]


@functools.lru_cache(maxsize=None)
def _reference():
    """The finite-difference loss's fixed reference image: a 1024-spp MC render."""
    return render(_scene(FD_SCENE, FD_RES), MC(light_sampler="tree", sampler="independent"), spp=FD_REF_SPP, key=jax.random.key(12345)).rgb


def fd_case(name: str) -> dict:
    """Per key: the loss, the pathwise gradients (every traced parameter), the central differences
    (lr, alpha) and whether the decision-counting stats agree at x and x ± h (module doc, 1)."""
    t0, c0 = time.perf_counter(), time.process_time()
    cls, kw, spp = FD_CONFIGS[name]
    scene = _scene(FD_SCENE, FD_RES)
    ref = _reference()
    keys = jax.random.split(jax.random.key(2024), FD_KEYS)
    est = dict(MCV=MCV, RMC=RMC)[cls](**kw).prepare(scene)

    def loss(p, key):
        r = render(scene, _with(est, p), spp=spp, key=key)
        counts = jnp.stack([jnp.sum(r.stats[k]) for k in ("fitted_clusters", "empty_clusters", "diverged")
                            if k in r.stats])
        return jnp.mean((r.rgb - ref) ** 2) + jnp.mean(r.variance), (counts, jnp.isfinite(r.rgb).all())

    f = jax.jit(jax.vmap(jax.value_and_grad(loss, has_aux=True), in_axes=(None, 0)))
    x = {k: getattr(est, k) for k in _differentiable(est)}
    (L, (counts, finite)), g = f(x, keys)
    out = dict(L=np.asarray(L).tolist(), finite=bool(np.all(finite)), counts=np.asarray(counts).tolist(),
               grad={k: np.asarray(v).tolist() for k, v in g.items()}, fd={}, h={}, same_counts={})
    for k in ("lr", "alpha"):
        h = FD_H * (float(x[k]) if k == "lr" else 1.0)
        (Lp, (cp, _)), _ = f({**x, k: x[k] + h}, keys)
        (Lm, (cm, _)), _ = f({**x, k: x[k] - h}, keys)
        out["fd"][k] = ((np.asarray(Lp) - np.asarray(Lm)) / (2 * h)).tolist()
        out["h"][k] = h
        out["same_counts"][k] = bool(np.array_equal(cp, counts) and np.array_equal(cm, counts))
    out["seconds"], out["cpu"] = time.perf_counter() - t0, time.process_time() - c0
    return out


def sweep_case(name: str, order: int) -> dict:
    """One configuration of the orders sweep (module doc, 2), as plain numbers."""
    t0, c0 = time.perf_counter(), time.process_time()
    scene = _scene(SWEEP_SCENE, SWEEP_RES)
    if name == "RMC SGD":
        est = RMC(order=order, solver="sgd", fit_test=0.0, sampler="independent")   # the fits used (as FD_CONFIGS' RMC SGD)
    else:
        est = MCV(order=order, solver=name.split()[1].lower(), min_samples_factor=0.25,
                  emission_cv=False, sampler="independent").prepare(scene)
    assert not isinstance(est, MCV) or est.per_light(scene)
    v, r, g = value_and_grad(scene, est, SWEEP_SPP)
    rgb, var = np.asarray(r.rgb), np.asarray(r.variance)
    return dict(name=name, order=order, dtype=str(rgb.dtype), loss=v, mean=float(rgb.mean()),
                rgb_finite=bool(np.isfinite(rgb).all()), var_finite=bool(np.isfinite(var).all() and (var >= 0).all()),
                grad={k: float(a) for k, a in g.items() if k != "L"}, grad_L_finite=bool(np.isfinite(g["L"]).all()),
                grad_L_nonzero=bool(np.any(np.asarray(g["L"]) != 0)),
                fitted=int(np.asarray(r.stats["fitted_clusters"]).sum()) if "fitted_clusters" in r.stats else -1,
                seconds=time.perf_counter() - t0, cpu=time.process_time() - c0)


def _check_sweep(r: dict, dtype: str):
    """Finite image, variance and gradients; the fits exercised (MCV: fitted clusters), and d/d alpha
    (order ≥ 1), d/d lr (SGD, order ≥ 1; at order 0 the CV is the running mean) and d/d L nonzero."""
    assert r["dtype"] == dtype, r
    assert r["rgb_finite"] and r["var_finite"] and r["mean"] > 0, r
    assert all(np.isfinite(v) for v in r["grad"].values()) and r["grad_L_finite"] and r["grad_L_nonzero"], r
    if r["name"].startswith("MCV"):
        assert r["fitted"] > 0, r
    if r["order"] >= 1:
        assert r["grad"]["alpha"] != 0, r
        if r["name"].endswith("SGD"):
            assert r["grad"]["lr"] != 0, r


# ------------------------------------------------------------------ the float64 subprocess

_PROC = {}


@pytest.fixture(scope="module", autouse=True)
def _float64_run(request):
    """Start the float64 run as the module begins (if any of its tests is selected)."""
    if any(it.module is request.module and "float64" in it.name for it in request.session.items):
        # compile-bound: XLA's faster-compiling legacy emitters (conftest.fast_compile_env); its checks
        # are finiteness and finite differences to stated tolerances, not bit-for-bit identities
        from conftest import fast_compile_env  # here: this file also runs as the script

        env = fast_compile_env(JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
        _PROC["run"] = (subprocess.Popen([sys.executable, __file__], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         text=True, env=env), time.perf_counter())
    yield
    if "run" in _PROC:
        proc = _PROC.pop("run")[0]
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    _PROC.pop("result", None)


def _float64():
    if "result" not in _PROC:
        proc, t0 = _PROC["run"]
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-3000:]
        r = _PROC["result"] = json.loads(out.strip().splitlines()[-1])
        print(f"\nfloat64 run: done {time.perf_counter() - t0:.0f} s after the module began; CPU seconds: "
              "finite differences " + ", ".join(f"{k}: {v['cpu']:.0f}" for k, v in r["fd"].items())
              + "; sweep " + ", ".join(f"{s['name']} {s['order']}: {s['cpu']:.1f}" for s in r["sweep"]))
    return _PROC["result"]


# ------------------------------------------------------------------ 2a. orders 0 and 3, float32 here

@pytest.mark.parametrize("name,order", SWEEP_32, ids=[f"{n.replace(' ', '-')}-order{o}" for n, o in SWEEP_32])
def test_orders_float32(name, order):
    r = sweep_case(name, order)
    print(f"\nfloat32 {name} order {order}: {r['seconds']:.1f} s ({r['cpu']:.1f} CPU s), mean {r['mean']:.4f}, fitted {r['fitted']}, "
          f"grads {r['grad']}")
    _check_sweep(r, "float32")


# ------------------------------------------------------------------ 2b. 1 and 10^5 lights, spp = 1

def _check(label, r, g, variance="finite"):
    rgb, var = np.asarray(r.rgb), np.asarray(r.variance)
    assert np.isfinite(rgb).all() and rgb.mean() > 0, (label, rgb)
    if variance == "finite":
        assert np.isfinite(var).all() and (var >= 0).all(), (label, var)
    else:   # spp = 1: NaN everywhere (no sample variance from one sample), or finite
        assert np.isnan(var).all() or (np.isfinite(var).all() and (var >= 0).all()), (label, var)
    for k, v in g.items():
        assert np.isfinite(np.asarray(v)).all(), (label, k, v)
    assert np.any(np.asarray(g["L"]) != 0), label


LIGHT_ESTIMATORS = {
    "MC uniform": lambda: MC(light_sampler="uniform", sampler="independent"),
    "MC power": lambda: MC(light_sampler="power", sampler="independent"),
    "MC tree": lambda: MC(light_sampler="tree", sampler="independent"),
    "RMC SGD": lambda: RMC(solver="sgd", sampler="independent"),
    "MCV": lambda: MCV(sampler="independent"),
}


def _marked(names, slow):
    """Parameters, the light-tree MCV ones (15-25 CPU-seconds each: cuts, merges) marked slow."""
    return [pytest.param(n, marks=pytest.mark.slow) if n in slow else n for n in names]


# MC uniform and power pick the one light with probability 1 through the same code as any other
# count (a CDF of one entry); the light tree's one-leaf tree is the degenerate case kept here.
@pytest.mark.parametrize("name", [n for n in LIGHT_ESTIMATORS if n not in ("MC uniform", "MC power")])
def test_one_light(name):
    scene = _scene("lit-plane:lights=1", (2, 2))
    est = LIGHT_ESTIMATORS[name]().prepare(scene)
    if isinstance(est, MCV):
        assert est.per_light(scene)
    _, r, g = value_and_grad(scene, est, spp=16)
    _check(name, r, g)


@pytest.fixture(scope="module")
def many_lights():
    t0 = time.perf_counter()
    scene = jaxmcv.load_scene("lit-plane:lights=100000", resolution=(2, 2))
    print(f"\nlit-plane:lights=100000 built in {time.perf_counter() - t0:.1f} s")
    assert scene.num_lights == 100_000
    return scene


# The cluster weights' extremes (in their domains), run by the light-tree MCV tests below with the
# program compiled for the defaults (the parameters are traced). floor = 0 with a large
# importance_power gives clusters of V ≈ 1e-20 and below, which once made every gradient NaN
# (`test_empty_cluster_of_tiny_weight_has_finite_gradients`).
WEIGHT_EXTREMES = [dict(importance_power=0.0, floor=0.0), dict(importance_power=60.0, floor=0.0),
                   dict(floor=1.0), dict(importance_power=60.0, floor=0.0, threshold=0.0)]


def _check_weight_extremes(label, f, p0, variance="finite"):
    for q in WEIGHT_EXTREMES:
        _, r, g = f(p0 | {k: jnp.asarray(v, p0[k].dtype) for k, v in q.items()})
        _check(f"{label} {q}", r, g, variance)


@pytest.mark.parametrize("name", _marked([n for n in LIGHT_ESTIMATORS if n != "MC uniform"], {"MCV"}))
def test_hundred_thousand_lights(many_lights, name):   # (uniform selection has no table to break)
    est = LIGHT_ESTIMATORS[name]().prepare(many_lights)
    f, p0 = compiled(many_lights, est, spp=16)
    _, r, g = f(p0)
    _check(name, r, g)
    if name == "MCV":
        assert not est.per_light(many_lights) and np.asarray(r.stats["num_clusters"]).max() > 1
        _check_weight_extremes(name, f, p0)


SPP1_ESTIMATORS = {
    "MC tree": lambda: MC(light_sampler="tree", sampler="independent"),
    "RMC LS": lambda: RMC(solver="ls", sampler="independent"),
    "RMC SGD": lambda: RMC(solver="sgd", sampler="independent"),
    "MCV SGD": lambda: MCV(sampler="independent"),
    # random allocation: every cluster with a sample is in the CV form, and with
    # min_samples_factor=0 it is fitted from its one sample (n − 1 = 0 in the variance)
    "MCV LS random, fits from 1 sample": lambda: MCV(solver="ls", allocation="random", min_samples_factor=0, sampler="independent"),
}


@pytest.mark.filterwarnings("ignore:spp=1:UserWarning")   # the variance is unavailable: expected
@pytest.mark.filterwarnings("ignore:MCV order 1 needs:UserWarning")   # MCV SGD fits nothing at spp=1: expected
@pytest.mark.parametrize("name", _marked(SPP1_ESTIMATORS, {"MCV SGD", "MCV LS random, fits from 1 sample"}))
def test_one_sample_per_pixel(name):
    scene = _scene("cornell-box:lights=32", (3, 3))
    est = SPP1_ESTIMATORS[name]().prepare(scene)
    f, p0 = compiled(scene, est, spp=1, variance_in_loss=False)
    _, r, g = f(p0)
    _check(name, r, g, variance="nan or finite")
    if name.startswith("MCV LS random"):
        assert np.asarray(r.stats["fitted_clusters"]).sum() > 0
    if name.startswith("MCV"):
        _check_weight_extremes(name, f, p0, variance="nan or finite")


@pytest.mark.parametrize("allocation", ["stratified", "random"])
def test_empty_cluster_of_tiny_weight_has_finite_gradients(allocation):
    """The per-pixel kernel with a cluster of weight V = 1e-10 … 1e-40 and no samples: its Horvitz–
    Thompson terms (stratified) or 1/P(n ≥ 1) factors (random) are 0 for every V, so the gradient in
    V must be finite (it was NaN from 1e-20 on, stratified, and 1e-30, random, in float32: the
    quotient rule's x / V² overflowed, times x = 0). The other two clusters (V = 1/2) hold every
    sample and their fits leave a residual, so the gradient is not trivially 0."""
    from jaxmcv.estimators._basis import features
    from jaxmcv.sampling import DIM

    S = 16
    u = jax.random.uniform(jax.random.key(0), (S, DIM))
    m = MCV(solver="ls", allocation=allocation, min_samples_factor=1, emission_cv=False, sampler="independent")
    phi = jax.vmap(features, in_axes=(None, 0))(m.basis, u[:, jnp.array([2, 3, 4])])
    y = 1 + u[:, 2] + jnp.sin(20 * u[:, 5])            # u[5] is outside the basis: a residual

    def loss(V):
        o, v, _ = m.pixel(V, 1 + jnp.arange(S, dtype=jnp.int32) % 2, y, y[:, None] * jnp.array([1.0, 0.5, 0.25]), phi)
        return jnp.sum(o) + jnp.sum(v)

    f = jax.jit(jax.value_and_grad(loss))
    for tiny in (1e-10, 1e-20, 1e-30, 1e-40):
        V = jnp.array([tiny, 0.5, 0.5 - tiny], jnp.result_type(float))
        v, g = f(V)
        assert np.isfinite(float(v)) and np.isfinite(np.asarray(g)).all(), (tiny, v, g)
        assert np.any(np.asarray(g) != 0), (tiny, g)


# ------------------------------------------------------------------ 2a. orders 0 and 3, float64 (subprocess)

@pytest.mark.slow
@pytest.mark.parametrize("name,order", SWEEP_64, ids=[f"{n.replace(' ', '-')}-order{o}" for n, o in SWEEP_64])
def test_orders_float64(name, order):
    r = next(s for s in _float64()["sweep"] if s["name"] == name and s["order"] == order)
    _check_sweep(r, "float64")


# ------------------------------------------------------------------ 1. gradient vs finite differences (float64)

def fd_tolerance(fd, L, h):
    """Per key, |pathwise − central difference| may be at most

        1e-6 |fd| + 50 ε₆₄ L / h.

    With common random numbers both sides differentiate the same deterministic function of the
    parameter, so no sampling error enters. The central difference's truncation error is
    h²/6 · L''' (relative (h/x)² ≈ 1e-12 for a function varying on the scale x of the parameter;
    1e-6 |fd| leaves a margin of 1e6), and each float64 loss carries a rounding error of a few ε L,
    which the difference divides by h (measured: at most 2.2 ε L / h over every key, parameter and
    configuration; 50 is 23× that). A gradient off by a factor c differs by |c − 1| |g|, beyond this
    wherever |g| > 50 ε L / (h |c − 1|): in every key here for c = 2 and c = 1/2 (checked)."""
    return 1e-6 * np.abs(fd) + 50 * np.finfo(np.float64).eps * L / h


MEAN_SE = 4.0   # |mean(g − fd)| ≤ 4 SE of the per-key differences (independent over the keys)


@pytest.mark.slow
@pytest.mark.parametrize("param", ["lr", "alpha"])
@pytest.mark.parametrize("config", list(FD_CONFIGS))
def test_pathwise_gradient_matches_central_differences_float64(config, param):
    """Over 64 keys: per key the pathwise d loss / d param and the central difference agree within
    `fd_tolerance`; over the keys the mean difference is within 4 standard errors of its own spread
    (the keys are independent: a normal approximation puts an exact gradient outside with
    probability 6e-5, and the truncation bias, ≈ 1e-12 relative, is far below the standard error).
    Also: the stats that count discrete decisions agree at x and x ± h in every key, every key has
    fitted clusters and a nonzero gradient (so the comparison compares something), the criterion
    rejects 2 g and g / 2, and every differentiated parameter has a finite float64 gradient (floor,
    importance_power and threshold are refused by render: tests/test_gradients.py). Printed: the mean gradient and mean difference with their
    standard errors over the keys."""
    r = _float64()
    assert r["dtype"] == "float64"
    res = r["fd"][config]
    L = np.asarray(res["L"])
    g, fd, h = np.asarray(res["grad"][param]), np.asarray(res["fd"][param]), res["h"][param]
    counts = np.asarray(res["counts"])
    assert g.size >= 64 and res["finite"] and np.isfinite(L).all()
    assert res["same_counts"][param], "a discrete decision moved between x - h and x + h"
    assert all(np.isfinite(np.asarray(v)).all() for v in res["grad"].values())
    if config.startswith("MCV"):
        assert counts[:, 0].min() > 0, "a key without fitted clusters: lr and alpha would not act there"
    d = g - fd
    se = lambda a: float(np.std(a, ddof=1) / np.sqrt(a.size))  # noqa: E731
    tol = fd_tolerance(fd, L, h)
    print(f"\n{config}, d/d{param} (h = {h:.0e}, {g.size} keys): pathwise {g.mean():+.6e} ± {se(g):.2e} (SE), "
          f"central difference {fd.mean():+.6e} ± {se(fd):.2e}; difference {d.mean():+.2e} ± {se(d):.2e} "
          f"(|z| {abs(d.mean()) / max(se(d), 1e-300):.2f}); per key max |d|/|fd| {np.max(np.abs(d) / np.abs(fd)):.1e}, "
          f"max |d| / (eps L / h) {np.max(np.abs(d) / (np.finfo(np.float64).eps * L / h)):.2f}, "
          f"max |d| / tolerance {np.max(np.abs(d) / tol):.3f}"
          + (f"; fitted clusters per key {counts[:, 0].mean():.1f}" if config.startswith("MCV") else ""))
    assert np.all(g != 0), "a zero gradient: nothing to compare"
    assert np.all(np.abs(d) <= tol), f"{np.sum(np.abs(d) > tol)} keys disagree beyond the tolerance"
    assert abs(d.mean()) <= MEAN_SE * se(d) + 1e-300
    # The test can fail: a gradient off by a factor 2 (or 1/2) breaks the per-key bound in every key.
    assert np.all(np.abs(2 * g - fd) > tol) and np.all(np.abs(0.5 * g - fd) > tol)


if __name__ == "__main__":   # the float64 run (JAX_ENABLE_X64=1, set by `_float64_run`)
    out = dict(dtype=str(jnp.result_type(float)), fd={k: fd_case(k) for k in FD_CONFIGS},
               sweep=[sweep_case(n, o) for n, o in SWEEP_64])
    print(json.dumps(out))
