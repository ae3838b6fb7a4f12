"""Adaptive light-tree splitting against MCV and tree MC (the paper's Fig. 12 comparison; issue 32).

For each scene: equal spp (each estimator compiled ahead through `jaxmcv.compile_render`, `--reps`
keys in rotating order, the median render time beside relMSE) and equal time (`render_passes`,
the path of `jaxmcv render --time`, `--time-reps` seeds). Per estimator: relMSE (mean ± s.e.,
median), the outlier figures (worst pixel's and worst 0.1%'s share, trimmed relMSE), and for the
splitting rows the lights drawn per shading point (`stats["light_samples"]`, the mean over the
image) against the shadow rays each shading point evaluates (max_cut, a fixed shape).

    python benchmarks/tree_split.py                 # the run in RESULTS.md
    python benchmarks/tree_split.py --quick         # smoke run: 16x16, 8 spp, 1 s, 2 seeds, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxmcv  # noqa: E402

SECTION = "## Adaptive tree splitting against MCV (benchmarks/tree_split.py)"
SCENES = ["cornell-box:lights=1494", "lamp-panel:lights=200", str(C.STAIRCASE)]
ESTIMATORS = {
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", sampler="independent"),
    "MC tree strat.": lambda: jaxmcv.MC(light_sampler="tree", sampler="stratified"),
    "split 0.1/4": lambda: jaxmcv.TreeSplit(threshold=0.1, max_cut=4, sampler="independent"),
    "split 0.02/16": lambda: jaxmcv.TreeSplit(threshold=0.02, max_cut=16, sampler="independent"),
    "split 0.02/16 strat.": lambda: jaxmcv.TreeSplit(threshold=0.02, max_cut=16, sampler="stratified"),
    "MCV": lambda: jaxmcv.MCV(order=1, sampler="independent"),
    "MCV strat.": lambda: jaxmcv.MCV(order=1, sampler="stratified"),
}


def lights_drawn(scene, est, spp: int) -> float:
    """A TreeSplit's lights drawn per shading point (`stats["light_samples"]`), the mean over the
    image of one render at min(spp, 8) spp and a fixed key."""
    st = jaxmcv.render(scene, est, spp=min(spp, 8), key=jax.random.key(12345)).stats
    return float(np.mean(np.asarray(st["light_samples"])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scene specs (default: {', '.join(C.scene_label(s) for s in SCENES)})")
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 8 spp, 1 s, 2 seeds, 256-spp references")
    ap.add_argument("--resolution", default="32x32", help="WxH (default 32x32)")
    ap.add_argument("--spp", type=int, default=64, help="equal spp (default 64)")
    ap.add_argument("--reps", type=int, default=3, help="keys per estimator at equal spp (default 3)")
    ap.add_argument("--seconds", type=float, default=10.0, help="equal-time budget per render (default 10; 0: none)")
    ap.add_argument("--time-reps", type=int, default=5, help="seeds per estimator at equal time (default 5)")
    ap.add_argument("--ref-spp", type=int, default=8192, help="reference spp (default 8192)")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS), help="comma list of estimator names")
    ap.add_argument("--section", default=SECTION, help=f"the RESULTS.md heading to write (default {SECTION!r})")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    names = args.estimators.split(",")
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown:
        raise SystemExit(f"--estimators: unknown {unknown}; expected names from {list(ESTIMATORS)}")
    res = (16, 16) if args.quick else tuple(int(v) for v in args.resolution.split("x"))
    spp, reps = (8, 2) if args.quick else (args.spp, args.reps)
    seconds, time_reps = (1.0, 2) if args.quick else (args.seconds, args.time_reps)
    ref_spp = 256 if args.quick else args.ref_spp
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · every estimator's default mis='auto' · {res[0]}x{res[1]} · equal "
                     f"{spp} spp ({reps} keys, `compile_render`) and equal {seconds:g} s (`render_passes`, "
                     f"{time_reps} seeds, passes of {min(spp, 32)} spp) · references MC tree, independent (+ MIS "
                     f"on {', '.join(C.MIS_REFERENCE)}), {ref_spp} spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    rows, floors, refs, drawn = [], {}, [], []
    for spec, label, scene, free, ref, _ in C.scenes_with_references(
            args.scenes or SCENES, lambda spec: res, args.tracer, ref_spp, args.seed, floors=floors, notes=refs,
            reuse_stale=args.reuse_stale_reference, progress=not args.quick):
        ests = {n: ESTIMATORS[n]().prepare(scene) for n in names}
        for n, est in ests.items():
            if isinstance(est, jaxmcv.TreeSplit):
                drawn.append([label, n, f"{lights_drawn(scene, est, spp):.2f}", str(est.max_cut)])
                print(f"  {n}: {drawn[-1][2]} lights per shading point (of {est.max_cut} evaluated)", flush=True)
        rows += C.compare(label, scene, ests, ref, spps=[spp], reps=reps, seconds=seconds, time_reps=time_reps,
                          seed=args.seed, free=free, pass_spp=min(spp, 32))
        C.release()

    base = [b for b in ("MC tree strat.", "MCV strat.") if b in names]
    base += [n for n in names if n not in base]
    spp_tab, time_tab = C.error_tables(rows, floors, tuple((base * 2)[:2]))
    drawn_tab = C.markdown_table(["scene", "estimator", "lights drawn per shading point (mean)",
                                  "light samples and shadow rays evaluated per shading point"], drawn, "llrr")
    out = refs + ["", f"Equal {spp} spp, {reps} keys per estimator (time: the median render):", ""] + spp_tab
    if time_tab:
        out += ["", f"Equal {seconds:g} s, {time_reps} seeds per estimator:", ""] + time_tab
    out += ["", "What the splitting estimators spend:", ""] + drawn_tab
    C.finish("tree_split.py", argv, args.section, head, out, t_start, write)


if __name__ == "__main__":
    main()
