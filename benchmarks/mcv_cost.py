"""What an MCV sample costs against MC tree's, through the call users make, at this revision and
at an older one, side by side.

Question (issue 15): is MCV's time per spp at most 1.25× MC tree's? MCV pays once per render for
its clusters (16 rep-point primary rays and light cuts per pixel, their merge and weights: the
fixed cost) and per sample for the allocation and its statistics; MC tree pays per sample for a
descent from the root where MCV descends from its cluster. The fixed and per-spp parts are the
intercept and slope through the two spp.

Each revision runs in its own process: `jaxmcv.compile_render` (the program `jaxmcv.render` runs),
MCV prepared for the scene as the CLI does, tracer=embree, renders interleaved in rotating order,
medians.

    python benchmarks/mcv_cost.py            # the run in RESULTS.md
    python benchmarks/mcv_cost.py --quick    # smoke run: one scene at 16x16, nothing written
"""

from __future__ import annotations

import argparse
import time

import _common as C  # noqa: E402  (puts the repository on sys.path)

SECTION = "## The cost of an MCV sample (benchmarks/mcv_cost.py)"
SCENES = ("cornell-box:lights=1494", str(C.STAIRCASE))
ESTIMATORS = ("MC tree", "MC tree strat.", "MCV", "MCV strat.")

_RUN = r"""
import json, statistics, sys, time, warnings
sys.path.insert(0, sys.argv[1])
import jax, jaxmcv
spec, res, spps, rounds = sys.argv[2], int(sys.argv[3]), [int(s) for s in sys.argv[4].split(",")], int(sys.argv[5])
scene = jaxmcv.load_scene(spec, resolution=(res, res), tracer="embree")
make = {"MC tree": lambda: jaxmcv.MC(light_sampler="tree"),
        "MC tree strat.": lambda: jaxmcv.MC(light_sampler="tree", sampler="stratified"),
        "MCV": lambda: jaxmcv.MCV().prepare(scene),
        "MCV strat.": lambda: jaxmcv.MCV(sampler="stratified").prepare(scene)}
runs, compile_s = {}, {}
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for name, f in make.items():
        for spp in spps:
            fn, cs = jaxmcv.compile_render(scene, f(), spp=spp)
            jax.block_until_ready(fn(jax.random.key(0)).rgb)
            runs[f"{name}@{spp}"], compile_s[f"{name}@{spp}"] = fn, cs
times = {k: [] for k in runs}
items = list(runs)
for r in range(rounds):
    for k in items[r % len(items):] + items[:r % len(items)]:
        t = time.perf_counter()
        jax.block_until_ready(runs[k](jax.random.key(r + 1)).rgb)
        times[k].append(time.perf_counter() - t)
print(json.dumps({k: dict(ms=1e3 * statistics.median(v), compile=compile_s[k]) for k, v in times.items()}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: cornell-box:lights=1494 at 16x16, 2 rounds")
    ap.add_argument("--old", default="7fc44b4", help="the older revision (default 7fc44b4)")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    ap.add_argument("--spps", default="64,256", help="two spp, comma-separated (default 64,256)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, rounds = (16, 2) if args.quick else (48, args.rounds)
    scenes = SCENES[:1] if args.quick else SCENES
    lo, hi = (int(s) for s in args.spps.split(","))
    head = C.header([f"- {res}x{res}, tracer=embree, {rounds} interleaved rounds per revision, medians; "
                     f"`jaxmcv.compile_render` at {lo} and {hi} spp"])
    print("\n".join(head), flush=True)
    rows = []
    for spec in scenes:
        label = C.scene_label(spec)
        for rev in (args.old, "now"):
            t = C.at_revision(_RUN, rev, spec, res, args.spps, rounds)
            base = {s: t[f"MC tree@{s}"]["ms"] for s in (lo, hi)}
            for name in ESTIMATORS:
                a, b = t[f"{name}@{lo}"]["ms"], t[f"{name}@{hi}"]["ms"]
                slope = (b - a) / (hi - lo)
                rows.append([label, rev, name, f"{a:.0f}", f"{b:.0f}", f"{a / base[lo]:.2f}", f"{b / base[hi]:.2f}",
                             f"{a - lo * slope:.0f}", f"{slope * 1e3 / res**2:.2f}",
                             f"{t[f'{name}@{lo}']['compile']:.1f}"])
                print("  " + " | ".join(rows[-1]), flush=True)
    out = ["### Time per render, and per spp against MC tree", "",
           f"ms: median time of one render ({res}x{res}); ÷ MC tree: that time over MC tree's at the same spp, "
           "the same revision and process (the issue's goal: MCV ≤ 1.25); fixed: the intercept through the two spp "
           "(MCV's cluster pass, the finalize); per sample: the slope, in µs per pixel sample; compile: seconds "
           f"to compile the {lo}-spp program (no persistent cache).", ""]
    out += C.markdown_table(["scene", "revision", "estimator", f"ms at {lo} spp", f"ms at {hi} spp",
                             f"÷ MC tree at {lo}", f"÷ MC tree at {hi}", "fixed ms", "µs per sample",
                             "compile s"], rows)
    C.finish("mcv_cost.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
