"""float64 end to end (docs/design.md §4): every estimator renders under jax_enable_x64, in the per-light
regime (cornell-box: 2 lights) and the light-tree regime (cornell-box:lights=32), and agrees with
its float32 render of the same key.

jax_enable_x64 is global, so the renders run in two subprocesses started with the module, one with
JAX_ENABLE_X64=1 and one without, which compile side by side on two cores. Compilation dominates
(5-18 CPU-seconds per configuration on the 2-core dev box), so the configurations are a covering
set, not the full product (24 configurations, about 4 minutes): every estimator in each regime it
has (MC's sample values run in the per-light scene inside RMC, which takes them from
`MC.sample_values`), every light sampler (tree, uniform, power), MIS none, balance (MCV's, through
the light tree's pmf) and power (MC's), RMC's LS and SGD, and MCV's LS with stratified allocation
in the tree regime and SGD with random allocation in the per-light regime. The solver and
allocation code is the same in both regimes (only how the clusters are formed differs), so every
code path of the issue's configurations runs here in float64. (tests/test_mcv.py renders MCV
under x64 once more, for its d/d lr.)

Tolerance. Both renders use the same samples up to the uniforms' resolution (float32 keeps 24 bits
of each hash, float64 32: a difference below 2^-24), so where no discrete choice flips the
difference is float32 rounding: ε32 ≈ 6e-8 per operation over a few hundred operations per
sample, amplified by at most the basis' conditioning (cond ≈ 20, docs/design.md §4) in the fits; measured
≤ 6e-6 relative. A pixel-channel agrees when |x64 − x32| ≤ 1e-4 (|x32| + 1e-2 m), m the float32
image's mean (the floor covers black pixels): 15× the worst measured difference, and 1e3× the
rounding estimate. A discrete choice (a light or cluster choice within 2^-24 of a CDF boundary, a
primary or shadow ray grazing an edge, a cut or merge decision between equal importances) changes
a sample by up to its whole value, so up to 2% of the pixel-channels (3 of 192) may disagree, and
the image means must then still agree within 3 standard errors of the float32 render's mean (its
own variance estimate): each flip moves one sample of 512 per channel of the image.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import fast_compile_env

RES, SPP = (8, 8), 8
PER_LIGHT, TREE = "cornell-box", "cornell-box:lights=32"   # 2 lights ≤ per_light_max = 8 < 32
CONFIGS = [   # (scene, estimator, keyword arguments): a covering set, see the module docstring
    (TREE, "MC", dict(light_sampler="tree")),                                  # the failure
    (TREE, "RMC", dict(solver="sgd", lr=0.05, light_sampler="uniform")),
    (PER_LIGHT, "RMC", dict(solver="ls", light_sampler="power", mis="power")),
    (TREE, "MCV", dict(solver="ls", allocation="stratified", mis="balance")),
    (PER_LIGHT, "MCV", dict(solver="sgd", allocation="random")),
]
IDS = [f"{e}-{'tree' if s == TREE else 'per_light'}-" + "-".join(f"{k}={v}" for k, v in kw.items())
       for s, e, kw in CONFIGS]
ROUNDING, FLOOR, FLIPS, SE = 1e-4, 1e-2, 0.02, 3.0

_SCRIPT = r"""
import json, sys, time
import jax, numpy as np
import jaxmcv
from jaxmcv import MC, MCV, RMC, render
configs, (W, H), spp = json.loads(sys.argv[1]), json.loads(sys.argv[2]), int(sys.argv[3])
scenes = {}
out = []
for scene, name, kw in configs:
    t0 = time.perf_counter()
    if scene not in scenes:
        scenes[scene] = jaxmcv.load_scene(scene, resolution=(W, H))
    s = scenes[scene]
    r = render(s, dict(MC=MC, RMC=RMC, MCV=MCV)[name](**kw), spp=spp, key=jax.random.key(7))
    out.append(dict(rgb=np.asarray(r.rgb).tolist(), var=np.asarray(r.variance).tolist(),
                    dtypes=sorted({str(x.dtype) for x in (r.rgb, r.variance, s.vertices, s.lights.p,
                                                          s.light_tree.phi, s.camera.camera_to_world)}),
                    seconds=time.perf_counter() - t0))
print(json.dumps(out))
"""
_PROCS = {}


@pytest.fixture(scope="module", autouse=True)
def _renders():
    """Start both renders as the module begins (float64 and float32 side by side)."""
    args = [json.dumps(CONFIGS), json.dumps(RES), str(SPP)]
    for name, x64 in (("float64", "1"), ("float32", "0")):
        # compile-bound: XLA's faster-compiling legacy emitters (conftest.fast_compile_env), in both
        # processes; the comparison is to a tolerance, not bit for bit
        env = fast_compile_env(JAX_ENABLE_X64=x64, JAX_PLATFORMS="cpu")
        _PROCS[name] = (subprocess.Popen([sys.executable, "-c", _SCRIPT, *args], stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True, env=env), time.perf_counter())
    yield
    for proc, _ in _PROCS.values():
        if proc.poll() is None:
            proc.kill()
        proc.wait()


_RESULTS = {}


def _result(name):
    if name not in _RESULTS:
        proc, t0 = _PROCS[name]
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        _RESULTS[name] = json.loads(out.strip().splitlines()[-1])
        print(f"\n{name} renders: {time.perf_counter() - t0:.0f} s in all, per configuration "
              + ", ".join(f"{r['seconds']:.1f}" for r in _RESULTS[name]))
    return _RESULTS[name]


@pytest.mark.parametrize("i", range(len(CONFIGS)), ids=IDS)
def test_float64_renders_and_agrees_with_float32(i):
    r64, r32 = _result("float64")[i], _result("float32")[i]
    assert r64["dtypes"] == ["float64"] and r32["dtypes"] == ["float32"], (r64["dtypes"], r32["dtypes"])
    x64, x32 = np.asarray(r64["rgb"]), np.asarray(r32["rgb"])
    v64, v32 = np.asarray(r64["var"]), np.asarray(r32["var"])
    assert np.isfinite(x64).all() and np.isfinite(v64).all() and (v64 >= 0).all()
    assert x32.mean() > 0   # the comparison is not between two black images
    m = np.abs(x32).mean()
    bad = np.abs(x64 - x32) > ROUNDING * (np.abs(x32) + FLOOR * m)
    rel = np.max(np.abs(x64 - x32) / (np.abs(x32) + FLOOR * m))
    print(f"\n{IDS[i]}: max rel. difference {rel:.1e}, {bad.sum()} of {bad.size} pixel-channels beyond {ROUNDING}")
    assert bad.mean() <= FLIPS, f"{bad.sum()} pixel-channels differ by more than float32 rounding (max {rel:.2e})"
    n = x32.shape[0] * x32.shape[1]
    se = np.sqrt(v32.sum(axis=(0, 1))) / n                       # per channel, of the image mean
    np.testing.assert_array_less(np.abs(x64.mean(axis=(0, 1)) - x32.mean(axis=(0, 1))), SE * se + 1e-12)
