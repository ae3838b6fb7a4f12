"""Light tree: host build time and device time per sample vs the number of lights.

Question: does the SAOH build stay in seconds at 10^5 lights, and does the time per tree sample grow
like log(#lights)? Scenes: the built-in ``lit-plane:lights=N`` (the paper's Fig. 2) when it loads,
else N random small triangles in the unit cube. Shading points: uniform on the lit plane (y = 0,
normal +y), one light sample per point, all points vmapped in one jitted call.

    python benchmarks/light_tree.py [--points 16384] [--repeats 7] [--max-lights 100000]

Correctness is checked before timing (the sampled pmf equals `pmf`; pmf sums to 1 for N ≤ 10^3).
Compilation is timed separately; timings are medians over repeats after a warm-up call.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxmcv.lights import build_light_tree, pmf, sample
from jaxmcv.scene._model import TRIANGLE, Lights


def lights_from_triangles(tri: np.ndarray, L: np.ndarray) -> Lights:
    """One-sided triangle lights with scene._build's conventions (only what the tree reads matters)."""
    N = len(tri)
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nn = np.linalg.norm(cr, axis=1)
    area = 0.5 * nn
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Lights(kind=jnp.full(N, TRIANGLE, jnp.int32), p=f(tri), radius=f(np.zeros(N)), area=f(area), L=f(L),
                  power=f(np.pi * L.mean(axis=1) * area), axis=f(cr / np.where(nn > 0, nn, 1)[:, None]),
                  theta_o=f(np.zeros(N)), theta_e=f(np.full(N, np.pi / 2)), two_sided=jnp.zeros(N, bool),
                  lo=f(tri.min(axis=1)), hi=f(tri.max(axis=1)), primitive=jnp.arange(N, dtype=jnp.int32))


def scene_lights(n: int) -> tuple[Lights, str]:
    """The lit-plane's lights (through load_scene, or its raw triangles), else random triangles."""
    spec = f"lit-plane:lights={n}"
    try:
        from jaxmcv import load_scene

        return load_scene(spec).lights, spec
    except Exception:  # noqa: BLE001 - the built-ins or the BVH may not be there yet
        pass
    try:
        from jaxmcv.scene import load_raw

        raw = load_raw(spec)
        tris, Ls = [], []
        for m in raw.meshes:
            if m.emission is not None and max(m.emission) > 0:
                t = np.asarray(m.positions, np.float64)[np.asarray(m.indices)]
                tris.append(t)
                Ls.append(np.broadcast_to(np.asarray(m.emission, np.float64), (len(t), 3)))
        return lights_from_triangles(np.concatenate(tris), np.concatenate(Ls)), spec + " (raw)"
    except Exception:  # noqa: BLE001
        rng = np.random.default_rng(0)
        tri = rng.uniform(-1, 1, (n, 1, 3)) * [1, 0, 1] + [0, 2, 0] + 0.02 * rng.normal(size=(n, 3, 3))
        return lights_from_triangles(tri, np.ones((n, 3))), f"random triangles ({n})"


@jax.jit
def sample_all(tree, P, Nn, U):
    return jax.vmap(lambda p, n, u: sample(tree, p, n, u))(P, Nn, U)


@jax.jit
def pmf_all(tree, P, Nn, L):
    return jax.vmap(lambda p, n, l: pmf(tree, p, n, l))(P, Nn, L)


def timed(f, *args, repeats):
    out = f(*args)
    jax.block_until_ready(out)  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=16384)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--max-lights", type=int, default=100_000)
    args = ap.parse_args()
    M = args.points
    key = jax.random.PRNGKey(0)
    kp, ku = jax.random.split(key)
    xz = jax.random.uniform(kp, (M, 2), minval=-1.0, maxval=1.0)
    P = jnp.stack([xz[:, 0], jnp.zeros(M), xz[:, 1]], axis=1)
    Nn = jnp.tile(jnp.array([0.0, 1.0, 0.0]), (M, 1))
    U = jax.random.uniform(ku, (M,))

    print(f"# light tree: build and sampling vs #lights — devices {jax.devices()}, JAX {jax.__version__}")
    print(f"# {M} shading points per call, 1 sample each; median of {args.repeats} after warm-up")
    print("| lights | scene | build (s) | max depth | compile (s) | sample (ns/sample) | pmf (ns/eval) |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for n in [1, 10, 100, 1_000, 10_000, 100_000]:
        if n > args.max_lights:
            break
        lights, source = scene_lights(n)
        builds = []
        for _ in range(3 if n <= 10_000 else 1):
            t0 = time.perf_counter()
            tree = build_light_tree(lights)
            builds.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sample_all.lower(tree, P, Nn, U).compile()
        pmf_all.lower(tree, P, Nn, jnp.zeros(M, jnp.int32)).compile()
        compile_s = time.perf_counter() - t0
        # Correctness before timing.
        ls, ps = sample_all(tree, P, Nn, U)
        ref = pmf_all(tree, P, Nn, ls)
        np.testing.assert_allclose(np.asarray(ps), np.asarray(ref), rtol=1e-5)
        assert np.isfinite(np.asarray(ps)).all() and (np.asarray(ps) > 0).all()
        if tree.num_lights <= 1000:
            allp = jax.vmap(lambda l: pmf_all(tree, P[:8], Nn[:8], jnp.full(8, l)))(jnp.arange(tree.num_lights))
            np.testing.assert_allclose(np.asarray(allp.sum(0)), 1.0, atol=1e-5)
        t_s = timed(sample_all, tree, P, Nn, U, repeats=args.repeats)
        t_p = timed(pmf_all, tree, P, Nn, ls, repeats=args.repeats)
        print(f"| {tree.num_lights} | {source} | {statistics.median(builds):.3f} | {int(tree.depth.max())} "
              f"| {compile_s:.2f} | {t_s / M * 1e9:.0f} | {t_p / M * 1e9:.0f} |", flush=True)


if __name__ == "__main__":
    main()
