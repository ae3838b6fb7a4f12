"""What a study costs through `jaxmcv.sweep`: MCV over static and traced choices, at this revision
and at an older one, side by side.

Question (issue 15, on the path of a learning-rate and order study): what does one MCV sample cost
inside `jaxmcv.sweep`, against MC tree's in the same kind of sweep? A prepared MCV (`prepare`, as
the CLI does) is swept over ``static={"order": [0, 1]}`` and ``params={"lr": [0.005, 0.01, 0.02]}``
with 4 keys; MC tree over ``static={"sampler": ["independent", "stratified"]}``, the same keys.
Each static combination is one compiled program (its rows share a ms per spp).

Each revision runs in its own process (tracer=embree, 48x48, 64 spp), the two sweeps in rotating
order `--rounds` times; medians of the sweep's own ``ms_per_spp`` and of the whole call's wall
time (the pre-passes and compiles included).

    python benchmarks/sweep_cost.py            # the run in RESULTS.md
    python benchmarks/sweep_cost.py --quick    # smoke run: 16x16, 1 round, nothing written
"""

from __future__ import annotations

import argparse
import time

import _common as C  # noqa: E402  (puts the repository on sys.path)

SECTION = "## The cost of a study through jaxmcv.sweep (benchmarks/sweep_cost.py)"
SCENES = ("cornell-box:lights=1494", str(C.STAIRCASE))

_RUN = r"""
import json, statistics, sys, time, warnings
sys.path.insert(0, sys.argv[1])
import jax, jaxmcv
spec, res, spp, rounds = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
scene = jaxmcv.load_scene(spec, resolution=(res, res), tracer="embree")
keys = jax.random.split(jax.random.key(3), 4)
sweeps = {
    "MCV": lambda: jaxmcv.sweep(scene, jaxmcv.MCV().prepare(scene), spp=spp, keys=keys, static={"order": [0, 1]},
                                params={"lr": [0.005, 0.01, 0.02]}, progress=False),
    "MC tree": lambda: jaxmcv.sweep(scene, jaxmcv.MC(light_sampler="tree"), spp=spp, keys=keys,
                                    static={"sampler": ["independent", "stratified"]}, progress=False),
}
out = {k: {"wall": [], "ms": {}} for k in sweeps}
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    items = list(sweeps)
    for r in range(rounds):
        for k in items[r % len(items):] + items[:r % len(items)]:
            t = time.perf_counter()
            table = sweeps[k]()
            out[k]["wall"].append(time.perf_counter() - t)
            for row in table:
                out[k]["ms"].setdefault(json.dumps(row.static), []).append(row.ms_per_spp)
print(json.dumps({k: dict(wall=statistics.median(v["wall"]), ms={s: statistics.median(x) for s, x in v["ms"].items()})
                  for k, v in out.items()}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: cornell-box:lights=1494 at 16x16, 1 round")
    ap.add_argument("--old", default="8976976", help="the older revision (default 8976976)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the two sweeps (default 3)")
    ap.add_argument("--spp", type=int, default=64, help="spp of every render (default 64)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, rounds = (16, 1) if args.quick else (48, args.rounds)
    scenes = SCENES[:1] if args.quick else SCENES
    head = C.header([f"- {res}x{res}, {args.spp} spp, tracer=embree, 4 keys, {rounds} rounds per revision, medians"])
    print("\n".join(head), flush=True)
    rows = []
    for spec in scenes:
        label = C.scene_label(spec)
        for rev in (args.old, "now"):
            t = C.at_revision(_RUN, rev, spec, res, args.spp, rounds)
            mc = t["MC tree"]["ms"]
            base = min(mc.values())
            for name in ("MC tree", "MCV"):
                for static, ms in t[name]["ms"].items():
                    rows.append([label, rev, name, static.strip("{}").replace('"', ""), f"{1e3 * ms:.1f}",
                                 f"{ms / base:.2f}", f"{t[name]['wall']:.1f}"])
                    print("  " + " | ".join(rows[-1]), flush=True)
    out = ["### ms per spp inside a sweep", "",
           "µs per spp: the sweep's `ms_per_spp` (its program's wall time over grid points × keys × spp, after "
           "compiling) in µs, median over rounds; ÷ MC tree: over the faster MC tree row of the same revision and "
           "process; sweep s: the whole `jaxmcv.sweep` call (pre-passes, compiles, renders), median.", ""]
    out += C.markdown_table(["scene", "revision", "estimator", "static", "µs per spp", "÷ MC tree", "sweep s"], rows)
    C.finish("sweep_cost.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
