"""Dev timing of the JAX BVH traversal against Embree (embreex, one thread), side by side.

    python benchmarks/_traverse_dev.py [--sub 6 8] [--rays 50000] [--reps 5] [--batching loop vmap]
                                       [--devices 2]

Scenes: subdivided icospheres (sub 6: 82k triangles, sub 8: 1.3M). Rays: "out" start on a sphere
of radius 3 and aim at a random point of the ball of radius 0.8 (all hit); "in" start in the ball
of radius 0.5 in uniform random directions (all hit). Any-hit uses the same rays with tmax = inf
(early exit at the first hit) and "shadow": rays between two random points of radius 3 (about
half blocked). Rays/s are medians over --reps runs after a warm-up, by wall clock and by this
process's CPU time (the dev machine is shared, CPU time is the steadier of the two); compile time
is measured separately. Results are checked against Embree before timing (hit/miss agreement).
``--devices N`` also times the traversal under `shard_map` over N XLA host devices (it sets
``--xla_force_host_platform_device_count`` before JAX starts).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

if "--devices" in sys.argv:
    _n = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}"

import jax
import jax.numpy as jnp
import numpy as np


def icosphere(sub: int) -> np.ndarray:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub)
    return m.vertices[m.faces].astype(np.float32)


def rays(kind: str, n: int, rng):
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    ball = lambda r: r * unit(rng.standard_normal((n, 3))) * rng.random((n, 1)) ** (1 / 3)  # noqa: E731
    if kind == "out":
        o = 3 * unit(rng.standard_normal((n, 3)))
        return o, unit(ball(0.8) - o), np.full(n, np.inf)
    if kind == "in":
        return ball(0.5), unit(rng.standard_normal((n, 3))), np.full(n, np.inf)
    a, b = 3 * unit(rng.standard_normal((n, 3))), 3 * unit(rng.standard_normal((n, 3)))
    return a, b - a, np.full(n, 1 - 2.0 ** -10)  # "shadow": segment a -> b


def median_time(fn, reps: int):
    fn()
    wall, cpu = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sub", type=int, nargs="+", default=[6, 8])
    ap.add_argument("--rays", type=int, default=50000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batching", nargs="+", default=["loop"])
    ap.add_argument("--devices", type=int, default=1)
    args = ap.parse_args()
    from jaxmcv.geometry._bvh import build_bvh
    from jaxmcv.geometry._traverse import traverse

    import embreex.mesh_construction as emc
    import embreex.rtcore_scene as ers

    print(f"jax {jax.__version__}, device {jax.devices()[0].device_kind}, {args.rays} rays, "
          f"median of {args.reps}; rays/s by wall clock / by CPU time")
    rng = np.random.default_rng(0)
    for sub in args.sub:
        V = icosphere(sub)
        t0 = time.perf_counter()
        bvh = build_bvh(V)
        tb = time.perf_counter() - t0
        print(f"\nicosphere sub {sub}: {V.shape[0]} triangles, build {tb:.2f} s, "
              f"{bvh.boxes.shape[0]} nodes, stack {bvh.stack}")
        es = ers.EmbreeScene()
        emc.TriangleMesh(es, V)
        for kind in ("out", "in", "shadow"):
            o, d, tmax = (np.ascontiguousarray(a, np.float32) for a in rays(kind, args.rays, rng))
            eo = es.run(o, d, output=1)
            ew, ec = median_time(lambda: es.run(o, d, output=1), args.reps)
            occ_e = es.run(o, d, dists=tmax, query="OCCLUDED") >= 0
            aw, ac = median_time(lambda: es.run(o, d, dists=tmax, query="OCCLUDED"), args.reps)
            n = args.rays
            print(f"  {kind:6s} embree 1 thread: closest {n / ew:9.3g} / {n / ec:9.3g}   "
                  f"any {n / aw:9.3g} / {n / ac:9.3g}")
            jo, jd, jt = jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmax)
            for batching in args.batching:
                fc = jax.jit(lambda o, d, b, m=batching: traverse(b, o, d, batching=m))
                fa = jax.jit(lambda o, d, t, b, m=batching: traverse(b, o, d, t, any_hit=True, batching=m))
                t0 = time.perf_counter()
                cc = fc.lower(jo, jd, bvh).compile()
                ca = fa.lower(jo, jd, jt, bvh).compile()
                tcomp = time.perf_counter() - t0
                t, p = cc(jo, jd, bvh)
                agree = np.mean((np.asarray(p) < 2**31 - 1) == (eo["geomID"] >= 0))
                occ = np.asarray(ca(jo, jd, jt, bvh))
                agree_a = np.mean(occ == occ_e)
                cw, cc_ = median_time(lambda: jax.block_until_ready(cc(jo, jd, bvh)), args.reps)
                aw_, ac_ = median_time(lambda: jax.block_until_ready(ca(jo, jd, jt, bvh)), args.reps)
                print(f"  {kind:6s} jax {batching:4s}:        closest {n / cw:9.3g} / {n / cc_:9.3g}   "
                      f"any {n / aw_:9.3g} / {n / ac_:9.3g}   (compile {tcomp:.1f} s, "
                      f"agree with embree {agree:.4f} / {agree_a:.4f})")
            if args.devices > 1:
                from jax.sharding import Mesh, PartitionSpec as P

                mesh = Mesh(np.array(jax.devices()[:args.devices]), ("x",))
                sm = lambda f, k: jax.jit(jax.shard_map(f, mesh=mesh, in_specs=(P("x"),) * k + (P(),),  # noqa: E731
                                                        out_specs=P("x")))
                fc = sm(lambda o, d, b: traverse(b, o, d)[0], 2)
                fa = sm(lambda o, d, t, b: traverse(b, o, d, t, any_hit=True), 3)
                cw, _ = median_time(lambda: jax.block_until_ready(fc(jo, jd, bvh)), args.reps)
                aw_, _ = median_time(lambda: jax.block_until_ready(fa(jo, jd, jt, bvh)), args.reps)
                print(f"  {kind:6s} jax loop x{args.devices} devices: closest {n / cw:9.3g} (wall)"
                      f"        any {n / aw_:9.3g} (wall)")


if __name__ == "__main__":
    main()
