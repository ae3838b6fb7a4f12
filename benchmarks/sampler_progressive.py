"""The progressive stratified sampler against the one it replaced, at equal spp and equal time.

Question (issue 11): the stratified sampler is now progressive (Owen-scrambled Sobol' pairs, every
power-of-two prefix of a pixel's stream a (0,k,2)-net) instead of jittered strata placed per call
with hashed permutations (which stratified only the samples of one call, i.e. one pass). Does it
stratify as well? MC tree with `sampler="stratified"` and `"independent"` on
cornell-box:lights=1494, one `jaxmcv.render(spp=n)` call per key (the old sampler's best case: all
n samples in one call), at this revision and at `--old REV` (a temporary git worktree, timed in a
subprocess with the same call); relMSE against one shared reference (this revision's MC tree,
8192 spp), mean over `--keys` keys, and the median render time; efficiency = 1 / (relMSE · time).

    python benchmarks/sampler_progressive.py           # the run in RESULTS.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

SECTION = "## The progressive stratified sampler (benchmarks/sampler_progressive.py)"
SPEC = "cornell-box:lights=1494"
_RUN = r"""
import json, os, sys, time
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
sys.path.insert(0, sys.argv[1])
import jax, numpy as np, jaxmcv
from jaxmcv.metrics import relmse
from jaxmcv._rendering import compile_render
ref = np.load(sys.argv[2])["rgb"]
res, keys, tracer = int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
scene = jaxmcv.load_scene("cornell-box:lights=1494", resolution=(res, res), tracer=tracer)
out = {}
for spp in (16, 64, 256):
    for sampler in ("independent", "stratified"):
        run, _ = compile_render(scene, jaxmcv.MC(light_sampler="tree", sampler=sampler), spp=spp)
        jax.block_until_ready(run(jax.random.key(999)).rgb)
        err, t = [], []
        for k in range(keys):
            t0 = time.perf_counter()
            img = np.asarray(run(jax.random.key(k)).rgb)
            t.append(time.perf_counter() - t0)
            err.append(float(relmse(img, ref)))
        out[f"{spp} {sampler}"] = [float(np.mean(err)), float(np.std(err, ddof=1) / np.sqrt(keys)), float(np.median(t))]
    jax.clear_caches()
print(json.dumps(out))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", default="253b81e", help="the revision to compare with (default 253b81e)")
    ap.add_argument("--keys", type=int, default=8)
    ap.add_argument("--res", type=int, default=32)
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    head = C.header([f"- tracer={args.tracer} · reference: MC tree, independent, 8192 spp, key({args.seed})"])
    scene = C.load(SPEC, (args.res, args.res), args.tracer)
    ref = C.reference(SPEC, scene, 8192, args.seed, progress=False)
    new = C.json_subprocess(_RUN, C.REPO, ref.path, args.res, args.keys, args.tracer)
    with C.worktree(args.old) as wt:
        old = C.json_subprocess(_RUN, wt, ref.path, args.res, args.keys, args.tracer)
    rows = []
    for key in new:
        spp, sampler = key.split()
        (eo, so, to), (en, sn, tn) = old[key], new[key]
        rows.append([spp, sampler, C.pm(eo, so), f"{to * 1e3:.0f}", C.pm(en, sn), f"{tn * 1e3:.0f}",
                     f"{(eo * to) / (en * tn):.2f}×"])
    out = [f"MC tree on {SPEC} at {args.res}x{args.res}: relMSE (mean ± s.e. over {args.keys} keys, each one "
           "`jaxmcv.render` call) and median ms per render, at "
           f"{args.old} (stratified: jittered strata per call, hashed permutations) and now (stratified: progressive "
           "Owen-scrambled Sobol'; independent: the hashed counter stream instead of threefry). Reference noise floor "
           f"{ref.floor:.1e}. Last column: the efficiency ratio now / then, 1 / (relMSE · time).", ""]
    out += C.markdown_table(["spp", "sampler", f"relMSE at {args.old}", "ms", "relMSE now", "ms",
                             "efficiency now / then"], rows)
    C.finish("sampler_progressive.py", argv, SECTION, head, out, t_start,
             args.write if args.write is not None else True)


if __name__ == "__main__":
    main()
