"""Models sized to the budget: MCV with its cluster cap from the scene (`prepare(scene)`) against
the same MCV sized to the spp (`prepare(scene, spp=S)`: at most ⌊S / (min_samples · halves)⌋
clusters, merged by the cap's rule, and a per-light scene with more lights than that moved to the
light-tree regime).

Question: at research-scale spp most of the default MCV's clusters get fewer samples than a fit
needs (3 K), so it runs as cluster-stratified MC; sizing the clusters to the budget fits them, with
coarser strata. Which wins, at equal spp and at equal time, by scene, order and spp? The answer
decides where sizing is the default.

For each scene, order and spp S: the fitted share of the clusters in use (stats.fitted_clusters /
stats.num_clusters, one render), then `_common.compare` at S spp (`--reps` renders each, interleaved)
and at equal time (`render_passes(seconds=T)`, T = the default's median time at S spp, passes of
S / 4, `--time-reps` renders each). References as in benchmarks/_common.py (MC tree), cached.

    python benchmarks/budget.py            # the run in RESULTS.md
    python benchmarks/budget.py --quick    # smoke run: 16x16, one scene, small references, nothing written
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax
import numpy as np

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402

SECTION = "## Models sized to the budget (benchmarks/budget.py)"
SCENES = ("cornell-box:lights=1494", "cornell-box:lights=32", "lit-plane:lights=4")
NAMES = ("MCV", "MCV sized")


def fitted_share(scene, est, spp: int, seed: int) -> float:
    """Σ fitted clusters / Σ clusters in use over the image of one render."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedWarning)
        r = jaxmcv.render(scene, est, spp=spp, key=jax.random.key(seed + 7))
    n = np.minimum(np.asarray(r.stats["num_clusters"]), est.num_slots(scene))
    return float(np.sum(np.asarray(r.stats["fitted_clusters"])) / max(np.sum(n), 1))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, one scene, 256-spp references")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs")
    ap.add_argument("--resolution", type=int, default=32, help="width = height (default 32)")
    ap.add_argument("--spps", default="64,256,1024", help="comma list of spp (default 64,256,1024)")
    ap.add_argument("--orders", default="1,2", help="comma list of MCV orders (default 1,2)")
    ap.add_argument("--reps", type=int, default=None, help="renders per estimator at equal spp (default 6)")
    ap.add_argument("--time-reps", type=int, default=None, help="equal-time renders per estimator (default 4)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 8192)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res = 16 if args.quick else args.resolution
    scenes = SCENES[:1] if args.quick and args.scenes == ",".join(SCENES) else args.scenes.split(",")
    spps = [int(s) for s in args.spps.split(",")]
    orders = [int(k) for k in args.orders.split(",")]
    reps = args.reps or (2 if args.quick else 6)
    time_reps = args.time_reps or (2 if args.quick else 4)
    ref_spp = args.ref_spp or (256 if args.quick else 8192)
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · light sampling only · {res}x{res} · references: MC tree, "
                     f"{ref_spp} spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    rows, floors, refs, summary = [], {}, [], []
    for spec in scenes:
        scene = C.load(spec, (res, res), args.tracer)
        if scene is None:
            refs.append(f"- {spec}: skipped, not there")
            continue
        label = C.scene_label(spec)
        ref = C.reference(spec, scene, ref_spp, args.seed, reuse_stale=args.reuse_stale_reference,
                          progress=not args.quick)
        floors[label] = (ref.floor, ref.floor)
        refs.append(ref.describe(f"{label} ({scene.num_lights} lights)"))
        print(refs[-1], flush=True)
        for order in orders:
            base = jaxmcv.MCV(order=order, sampler="independent")
            for spp in spps:
                ests = dict(zip(NAMES, (base.prepare(scene), base.prepare(scene, spp=spp))))
                caps = {n: ("per light" if e.per_light(scene) else f"{e.max_clusters}") for n, e in ests.items()}
                shares = {n: fitted_share(scene, e, spp, args.seed) for n, e in ests.items()}
                tag = f"{label} order {order}"
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UnfittedWarning)
                    got = C.compare(tag, scene, ests, ref, spps=[spp], reps=reps, seconds=0, time_reps=0,
                                    seed=args.seed)
                    t_budget = float(f"{np.median([r['s'].time for r in got if r['name'] == NAMES[0]]):.2g}")
                    got += C.compare(tag, scene, ests, ref, spps=[], reps=0, seconds=t_budget, time_reps=time_reps,
                                     seed=args.seed, pass_spp=max(spp // 4, 16))
                rows += [{**r, "scene": tag} for r in got]
                floors[tag] = floors[label]
                C.release()
                g = {(r["mode"], r["name"]): r["s"] for r in got}
                gain = lambda mode: C.above_floor(g[mode, NAMES[0]].mean, ref.floor) / C.above_floor(  # noqa: E731
                    g[mode, NAMES[1]].mean, ref.floor)
                summary.append([label, order, spp, f"{caps[NAMES[0]]} → {caps[NAMES[1]]}",
                                f"{shares[NAMES[0]]:.1%} → {shares[NAMES[1]]:.1%}",
                                f"{C.e3(g['spp', NAMES[0]].mean)} → {C.e3(g['spp', NAMES[1]].mean)}",
                                f"**{C.ratio(gain('spp'))}**", f"{t_budget:.2f}",
                                f"{C.e3(g['time', NAMES[0]].mean)} → {C.e3(g['time', NAMES[1]].mean)}",
                                f"**{C.ratio(gain('time'))}**"])
                print("  " + " | ".join(map(str, summary[-1])), flush=True)

    spp_tab, time_tab = C.error_tables(rows, floors, NAMES)
    out = ["### Cluster cap from the scene against the cap sized to the spp", ""] + refs + [
        "",
        "`MCV(order=k).prepare(scene)` against `.prepare(scene, spp=S)`. cap: max_clusters (per light: one cluster "
        "per light). fitted: the share of the clusters in use whose CV was fitted, one render. Gains: default ÷ "
        "sized relMSE above the reference's noise floor, > 1: sizing helped. Equal time: the default's median "
        f"time at S spp, `render_passes` in passes of S / 4; {reps} renders each at equal spp, {time_reps} at "
        "equal time.", ""] + C.markdown_table(
        ["scene", "order", "spp", "cap", "fitted", "relMSE, equal spp", "gain", "time (s)", "relMSE, equal time",
         "gain"], summary) + ["", "Equal spp:", ""] + spp_tab + ["", "Equal time:", ""] + time_tab + [""]
    C.finish("budget.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
