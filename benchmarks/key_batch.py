"""Batches of keys: do K renders batched in one program cost about K renders in a loop?

Question (issue 14): `jax.vmap` of a render over 5 keys took 5064 ms against 181 ms for a Python
loop of the jitted render (MC). The cause was the CPU BVH traversal's one while loop over all rays
(`jaxmcv.geometry._traverse`): vmap's generic rule for a while loop with a batched carry steps
every lane until the longest is done and turns every carry update into a select over the whole
carried array, here the (N + 1,) outputs at every node visit. The traversal now carries a
`custom_vmap` rule that traverses the batch as one flat batch of rays. Measured here, side by side
in interleaved rounds (median ms per key over ``--reps`` rounds, each round all K keys):

- loop: `jaxmcv.compile_render` once, then a Python loop over the keys;
- vmap: ``jax.jit(jax.vmap(render over keys))``;
- vmap, generic traversal rule: the same with the batching rule switched off (the issue's case);
- lax.map: ``jax.jit(lax.map(render over keys))``;
- sweep: `jaxmcv.sweep`'s program for the keys alone (`lax.map` over keys with its reductions).

on MC tree and MCV on cornell-box:lights=32 (tracer jax), with the largest difference of each
method's images from the loop's (relative to the image maximum).

    python benchmarks/key_batch.py           # the run in RESULTS.md
    python benchmarks/key_batch.py --quick   # smoke run, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv._sweeping import _program as sweep_program  # noqa: E402  (jaxmcv.sweep is the function)
from jaxmcv.geometry import _traverse  # noqa: E402
from jaxmcv.model import for_jit as _for_jit
from jaxmcv._rendering import _render, compile_render, default_tile  # noqa: E402

SECTION = "## Batches of keys (benchmarks/key_batch.py)"
ESTIMATORS = {"MC tree": lambda scene: jaxmcv.MC(light_sampler="tree", sampler="independent"),
              "MCV": lambda scene: jaxmcv.MCV(sampler="independent").prepare(scene)}
TARGET = 2.0  # batched keys within this factor of a loop


def _generic_rule():
    """A context in which the traversal has no batching rule (the issue's vmap)."""
    import contextlib

    @contextlib.contextmanager
    def ctx():
        saved = _traverse._loop_flat
        jax.clear_caches()  # `_render`'s traced program holds the rule: trace it again without
        _traverse._loop_flat = {a: (lambda b, r, a=a: _traverse._loop(b, r, a)) for a in (False, True)}
        try:
            yield
        finally:
            _traverse._loop_flat = saved
            jax.clear_caches()
    return ctx()


def programs(scene, est, keys, spp: int, with_generic: bool):
    """{method: (fn(keys) -> rgb (K, H, W, 3), compile seconds)}."""
    W, H = scene.resolution
    tile = min(default_tile(W * H, spp), W * H)
    sc = _for_jit(scene)
    out = {}
    run, cs = compile_render(scene, est, spp=spp)
    out["loop"] = (lambda ks: np.stack([np.asarray(e.rgb) for e in jax.block_until_ready([run(k) for k in ks])]), cs)

    def aot(f, ctx=None):
        t0 = time.perf_counter()
        if ctx is None:
            prog = jax.jit(f).lower(sc, est, keys).compile()
        else:
            with ctx:
                prog = jax.jit(f).lower(sc, est, keys).compile()
        return (lambda ks: np.asarray(jax.block_until_ready(prog(sc, est, ks)))), time.perf_counter() - t0

    vm = lambda s, e, ks: jax.vmap(lambda k: _render(s, e, k, spp, tile).rgb)(ks)  # noqa: E731
    out["vmap"] = aot(vm)
    if with_generic:
        out["vmap, generic traversal rule"] = aot(lambda s, e, ks: vm(s, e, ks), _generic_rule())  # a new function:
        # not jit's cached trace of `vm`
    out["lax.map"] = aot(lambda s, e, ks: jax.lax.map(lambda k: _render(s, e, k, spp, tile).rgb, ks))
    values = jax.numpy.zeros((1, 0))
    t0 = time.perf_counter()
    prog = sweep_program.lower(sc, est, values, keys, None, names=(), spp=spp, tile=tile).compile()
    out["jaxmcv.sweep"] = ((lambda ks: (jax.block_until_ready(prog(sc, est, values, ks, None)), None)[1]),
                           time.perf_counter() - t0)
    return out


def measure(name, scene, est, keys, spp, reps, with_generic):
    progs = programs(scene, est, keys, spp, with_generic)
    ref = progs["loop"][0](keys)
    diffs = {}
    for m, (f, _) in progs.items():
        img = f(keys)  # warm-up, and the images to compare
        diffs[m] = float(np.max(np.abs(img - ref)) / np.max(np.abs(ref))) if img is not None else None
    times = {m: [] for m in progs}
    for _, order in C.rotations(list(progs), reps):
        for m in order:
            t0 = time.perf_counter()
            progs[m][0](keys)
            times[m].append(time.perf_counter() - t0)
    K = int(keys.shape[0])
    ms = {m: float(np.median(t)) * 1e3 / K for m, t in times.items()}
    rows = []
    for m in progs:
        d = diffs[m]
        rows.append([name, m, f"{ms[m]:.1f}", f"{ms[m] / ms['loop']:.2f}", f"{progs[m][1]:.1f}",
                     "—" if d is None else ("0" if d == 0 else f"{d:.1e}")])
        print(f"  {name:8s} {m:30s} {ms[m]:8.1f} ms/key  {ms[m] / ms['loop']:6.2f}x loop  "
              f"(compile {progs[m][1]:.1f} s)", flush=True)
    return rows, ms


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 8x8, 2 rounds; nothing written")
    ap.add_argument("--keys", type=int, default=5, help="keys per batch (default 5, the issue's)")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", type=int, default=16, help="square image side (default 16)")
    ap.add_argument("--reps", type=int, default=7, help="interleaved rounds (default 7)")
    ap.add_argument("--tracer", default="jax", help="jaxmcv tracer (default jax: the vmapped BVH loop)")
    ap.add_argument("--no-generic", action="store_true", help="skip the vmap without the batching rule (slow)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the section into benchmarks/RESULTS.md (default: yes unless --quick)")
    ap.add_argument("--section-out", type=Path, default=None, help="also write the section's text to this file")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, reps = (8, 2) if args.quick else (args.resolution, args.reps)
    spec = "cornell-box:lights=32"
    head = C.header([f"- {spec} at {res}x{res}, {args.spp} spp, tracer={args.tracer}, {args.keys} keys per "
                     f"batch, median of {reps} interleaved rounds"])
    print("\n".join(head), flush=True)
    scene = jaxmcv.load_scene(spec, resolution=(res, res), tracer=args.tracer)
    keys = jax.random.split(jax.random.key(7), args.keys)
    rows, worst = [], {}
    for name, make in ESTIMATORS.items():
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="MCV order")  # fits at 16 spp: not the question here
            r, ms = measure(name, scene, make(scene), keys, args.spp, reps, not args.no_generic)
        rows += r
        worst[name] = max(ms[m] / ms["loop"] for m in ("vmap", "lax.map", "jaxmcv.sweep"))
        C.release()
    ok = all(w <= TARGET for w in worst.values())
    verdict = [f"{name} {w:.2f}×" for name, w in worst.items()]
    out = ["ms per key of a batch of K keys rendered by each method (compiled ahead of time and warmed up; "
           "median over interleaved rounds, each round all K keys), its ratio to the loop's, its compile time, "
           "and the largest difference of its images from the loop's relative to the image maximum (the sweep "
           "returns scores, not images: —). `vmap, generic traversal rule` is the vmap with the BVH traversal's "
           "batching rule switched off, the issue's case (5064 ms vmapped against 181 ms looped for MC, 5 keys).",
           ""]
    out += C.markdown_table(["estimator", "method", "ms per key", "÷ loop", "compile (s)", "max |Δ| / max"], rows)
    out += ["", f"Batched keys within {TARGET:g}× a loop (the worst of vmap, lax.map and the sweep): "
            f"{'yes' if ok else '**no**'} ({', '.join(verdict)}). Below 1×: the loop recomputes the key-independent "
            "work (MCV's clusters, `init`) for every key, which the batched programs compute once per batch (vmap "
            "does not batch what does not depend on the key; XLA hoists it out of lax.map's loop)."]
    head.append(f"- load average at end: {C.loadavg()} · whole run {time.perf_counter() - t_start:.0f} s")
    lines = [f"Command: `{C.command('key_batch.py', argv)}`", ""] + head + [""] + out
    print()
    print("\n".join(lines))
    if args.section_out:
        args.section_out.parent.mkdir(parents=True, exist_ok=True)
        args.section_out.write_text(SECTION + "\n\n" + "\n".join(lines).rstrip() + "\n")
        print(f"wrote {args.section_out}")
    if write:
        C.write_section(SECTION, lines)


if __name__ == "__main__":
    main()
