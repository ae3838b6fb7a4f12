"""Renders in passes against one call: do the fits see every sample on the path users take, and
what does a pass cost?

Question (issue 11): `jaxmcv render --spp N` renders in passes (`jaxmcv.progressive.
render_passes`, 32 spp by default). Before the estimator protocol each pass fitted its own CVs, so
the CLI's RMC O1 had 3.2× and MCV 1.31× the relMSE of one N-spp call (lit-plane:lights=4, 1024 spp).
Now the passes accumulate per-pixel statistics. Measured here, side by side in one run:

1. relMSE of `render_passes(spp=N, pass_spp=16)` (the CLI's path, with passes of 16) over the
   relMSE of one `jaxmcv.render(spp=N)`, on the same keys (so the same samples), for MC, RMC O1,
   MCV and MCV strat.: 1.00 means the passes lose nothing;
2. the cost of a pass: ms per spp of `render_passes(spp=S, pass_spp=32)` for MC tree, MCV and
   MCV strat. on cornell-box:lights=1494, this revision against `--old REV` (default the commit
   before the protocol, 253b81e, checked out into a temporary git worktree and timed in a
   subprocess with the same call), medians of `--reps` renders.

    python benchmarks/passes.py           # the run in RESULTS.md
    python benchmarks/passes.py --quick   # smoke run, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv.progressive import render_passes  # noqa: E402

SECTION = "## Renders in passes (benchmarks/passes.py)"
FIT_CASES = [("lit-plane:lights=4", (16, 16), 1024), ("cornell-box:lights=1494", (32, 32), 256)]
FIT_ESTIMATORS = {
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", sampler="independent"),
    "RMC O1": lambda: jaxmcv.RMC(order=1, sampler="independent"),
    "MCV": lambda: jaxmcv.MCV(sampler="independent"),
    "MCV strat.": lambda: jaxmcv.MCV(sampler="stratified"),
}
# The pass-cost timing, run by this file's `_time_passes` in this process and, for the old
# revision, in a subprocess whose sys.path starts at its worktree (the same call in both APIs).
_TIMER = r"""
import json, os, sys, time
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
sys.path.insert(0, sys.argv[1])
import jax, numpy as np, jaxmcv
from jaxmcv.progressive import render_passes
spp, reps, res, tracer = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
scene = jaxmcv.load_scene("cornell-box:lights=1494", resolution=(res, res), tracer=tracer)
ests = {"MC tree": jaxmcv.MC(light_sampler="tree"), "MCV": jaxmcv.MCV().prepare(scene),
        "MCV strat.": jaxmcv.MCV(sampler="stratified").prepare(scene)}
out = {}
for name, est in ests.items():
    render_passes(scene, est, key=jax.random.key(99), spp=32, pass_spp=32, progress=False)  # compile, warm up
    t = []
    for r in range(reps):
        rep = render_passes(scene, est, key=jax.random.key(r), spp=spp, pass_spp=32, progress=False)
        t.append(rep.seconds)
    out[name] = float(np.median(t)) / spp * 1e3
    jax.clear_caches()
print(json.dumps(out))
"""


def fits_over_passes(spec, res, spp, keys, tracer, seed):
    scene = C.load(spec, res, tracer)
    ref = C.reference(spec, scene, 8192, seed, progress=False)
    rows = []
    for name, make in FIT_ESTIMATORS.items():
        est = make().prepare(scene)
        one, passes = [], []
        for k in range(keys):
            key = jax.random.key(1000 + k)
            one.append(C.error(np.asarray(jaxmcv.render(scene, est, spp=spp, key=key).rgb), ref))
            passes.append(C.error(render_passes(scene, est, key=key, spp=spp, pass_spp=16, progress=False).rgb, ref))
        rows.append([C.scene_label(spec), spp, name, C.e3(np.mean(one)), C.e3(np.mean(passes)),
                     f"{np.mean(passes) / np.mean(one):.4f}", f"{ref.floor:.1e}"])
        print(rows[-1], flush=True)
        C.release()
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 keys, small images; nothing written")
    ap.add_argument("--keys", type=int, default=4, help="keys per estimator for the fit comparison (default 4)")
    ap.add_argument("--old", default="253b81e", help="the revision to time against (default 253b81e)")
    ap.add_argument("--reps", type=int, default=5, help="timed renders per estimator (default 5)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    head = C.header([f"- tracer={args.tracer} · references: MC tree, 8192 spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    fit_rows = []
    for spec, res, spp in FIT_CASES:
        if args.quick:
            res, spp = (8, 8), 64
        fit_rows += fits_over_passes(spec, res, spp, 2 if args.quick else args.keys, args.tracer, args.seed)
    res, spp = (16, 64) if args.quick else (48, 256)
    new = C.json_subprocess(_TIMER, C.REPO, spp, args.reps, res, args.tracer)
    with C.worktree(args.old) as wt:
        old = C.json_subprocess(_TIMER, wt, spp, args.reps, res, args.tracer)
    cost_rows = [[name, f"{old[name]:.2f}", f"{new[name]:.2f}", f"{old[name] / new[name]:.2f}×",
                  f"{old[name] / old['MC tree']:.2f}", f"{new[name] / new['MC tree']:.2f}"] for name in new]
    out = ["### Fits over all samples on the CLI's path", "",
           "relMSE against the reference (mean over the keys) of one `jaxmcv.render(spp=N)` call and of "
           "`render_passes(spp=N, pass_spp=16)` on the same keys (the same samples: one stream per pixel); "
           f"{2 if args.quick else args.keys} keys. Ratio 1.00: the passes lose nothing (before the estimator "
           "protocol this ratio was 3.2 for RMC O1 and 1.31 for MCV on lit-plane:lights=4 at 1024 spp).", ""]
    out += C.markdown_table(["scene", "spp", "estimator", "relMSE one call", "relMSE in passes", "passes / one call",
                             "reference floor"], fit_rows)
    out += ["", "### The cost of a pass", "",
            f"ms per spp of `render_passes(spp={spp}, pass_spp=32)` on cornell-box:lights=1494 at {res}x{res}, tracer "
            f"{args.tracer} "
            f"(median of {args.reps} renders, compiled and warmed up), at {args.old} (each pass fitted its own CVs and "
            "MCV recomputed its clusters every pass) and at this revision (the clusters once per render, the "
            "statistics accumulated), each in its own process; and each per-spp cost over MC tree's.", ""]
    out += C.markdown_table(["estimator", f"ms/spp at {args.old}", "ms/spp now", "speed-up",
                             f"÷ MC tree at {args.old}", "÷ MC tree now"], cost_rows)
    C.finish("passes.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
