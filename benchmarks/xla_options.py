"""jaxmcv's XLA options (jaxmcv.compiler_options: YNNPACK fusions off on the CPU) against XLA's
defaults, the same render programs side by side in one process.

Question: what does turning YNNPACK fusions off change in a render's time? Each estimator's
64-spp program (the one `jaxmcv.render` runs) is compiled twice, with and without the options,
and the renders are interleaved in rotating order; medians.

    python benchmarks/xla_options.py            # the run in RESULTS.md
    python benchmarks/xla_options.py --quick    # smoke run: 8x8, 2 rounds, nothing written
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.model import for_jit as _for_jit
from jaxmcv._rendering import _render  # noqa: E402

SECTION = "## XLA options against XLA's defaults (benchmarks/xla_options.py)"
SCENES = {"cornell-box (pbrt-v4 file), tracer=embree": (str(C.SCENES_DIR / "cornell-box" / "pbrt-v4" / "scene-v4.pbrt"),
                                                         "embree"),
          "cornell-box:lights=1494, tracer=jax": ("cornell-box:lights=1494", "jax")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 8x8, 2 rounds, nothing written")
    ap.add_argument("--rounds", type=int, default=9, help="interleaved rounds (default 9)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, rounds, spp = (8, 2, 64) if args.quick else (48, args.rounds, 64)
    options = jaxmcv.compiler_options()
    head = C.header([f"- {res}x{res}, {spp} spp, {rounds} interleaved rounds, medians; options {options}"])
    print("\n".join(head), flush=True)
    rows = []
    for label, (spec, tracer) in SCENES.items():
        if C.load(spec, (res, res), tracer) is None:
            continue
        sc = _for_jit(jaxmcv.load_scene(spec, resolution=(res, res), tracer=tracer))
        est = {"MC uniform": jaxmcv.MC(light_sampler="uniform", sampler="independent"), "MC power": jaxmcv.MC(light_sampler="power", sampler="independent"),
               "MC tree": jaxmcv.MC(light_sampler="tree", sampler="independent"), "MCV": jaxmcv.MCV(sampler="independent").prepare(sc)}
        tile = min(res * res, 768)
        runs = {}
        plain = jax.jit(_render.__wrapped__, static_argnames=("spp", "tile"))   # XLA's defaults
        for name, e in est.items():
            for on in (False, True):
                c = (_render if on else plain).lower(sc, e, jax.random.key(0), spp, tile).compile()
                jax.block_until_ready(c(sc, e, jax.random.key(0)).rgb)
                runs[(name, on)] = (c, e)
        times = {k: [] for k in runs}
        for r, order in C.rotations(list(runs), rounds):
            for k in order:
                c, e = runs[k]
                t = time.perf_counter()
                jax.block_until_ready(c(sc, e, jax.random.key(r + 1)).rgb)
                times[k].append(time.perf_counter() - t)
        for name in est:
            a, b = (1e3 * statistics.median(times[(name, on)]) for on in (False, True))
            rows.append([label, name, f"{a:.1f}", f"{b:.1f}", f"{b / a:.2f}"])
            print("  " + " | ".join(rows[-1]), flush=True)
        C.release()
    out = ["### Render time with and without the options", "",
           "ms: median time of one render; ratio: with jaxmcv's options over XLA's defaults (< 1: faster).", ""]
    out += C.markdown_table(["scene", "estimator", "XLA defaults (ms)", "jaxmcv's options (ms)", "ratio"], rows)
    C.finish("xla_options.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
