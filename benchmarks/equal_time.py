"""Equal time with the outlier-aware metrics (issue 30): does a firefly still decide a comparison?

For each scene, every estimator renders through `jaxmcv.progressive.render_passes(seconds=)` in
passes of 32 spp, the path of `jaxmcv render --time` (compiled once before; `--reps` seeds each,
interleaved in rotating order). Per estimator: relMSE (mean ± s.e. and median over the seeds), the
worst pixel's and the worst 0.1%'s share of relMSE, relMSE without the worst 0.1% (medians over
the seeds), and the spread of the seeds (largest relMSE over the median, median over smallest).

The issue's goals are checked per scene and printed as a table: (a) no estimator's worst pixel
holds more than 10% of its relMSE (median over seeds); (b) MCV's median relMSE is not above MC tree
strat.'s; (c) every seed's relMSE is within 2× of its estimator's median.

    python benchmarks/equal_time.py                      # the run in RESULTS.md (20 s, 5 seeds)
    python benchmarks/equal_time.py --quick              # smoke run: 16x16, 1 s, 2 seeds, nothing written
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402

SECTION = "## Equal time with outlier-aware metrics (benchmarks/equal_time.py)"
SCENES = ["cornell-box:lights=1494", str(C.STAIRCASE),
          str(C.REPO.parent / "shared" / "scenes" / "corpus" / "coffee" / "pbrt-v4" / "scene-v4.pbrt"),
          "lamp-panel:lights=200"]
ESTIMATORS = {
    "MC uniform": lambda: jaxmcv.MC(light_sampler="uniform", sampler="independent"),
    "MC tree strat.": lambda: jaxmcv.MC(light_sampler="tree", sampler="stratified"),
    "RMC O1": lambda: jaxmcv.RMC(order=1, solver="ls", sampler="independent"),
    "MCV": lambda: jaxmcv.MCV(order=1, sampler="independent"),
    "MCV strat.": lambda: jaxmcv.MCV(order=1, sampler="stratified"),
    # issue 31: clusters per 4x4 block, each pixel's CVs fitted on its block's samples but its own
    "MCV pooled strat.": lambda: jaxmcv.MCV(order=1, sampler="stratified", block=4, solver="ls"),
}
PASS_SPP = 32
WORST_PIXEL_GOAL, SPREAD_GOAL = 0.10, 2.0


def spread(errors: list[float]) -> float:
    """max(largest / median, median / smallest) of the seeds' relMSE (1: every seed alike)."""
    m = statistics.median(errors)
    return max(max(errors) / m, m / min(errors))


def goals(rows: list[dict]) -> list[list[str]]:
    """One row per scene: the issue's three goals, each "yes" or "no" with the figures behind it."""
    out = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        g = {r["name"]: r["s"] for r in rows if r["scene"] == scene}
        worst = max(g, key=lambda n: g[n].worst_pixel_share)
        w = g[worst].worst_pixel_share
        a = f"{'yes' if w <= WORST_PIXEL_GOAL else 'no'} (largest: {worst}, {C.pct(w)})"
        if "MCV" in g and "MC tree strat." in g:
            q = g["MCV"].median / g["MC tree strat."].median
            b = f"{'yes' if q <= 1 else 'no'} ({q:.2f}×)"
        else:
            b = "—"
        sp = {n: spread(s.errors) for n, s in g.items()}
        n_sp = max(sp, key=sp.get)
        c = f"{'yes' if sp[n_sp] <= SPREAD_GOAL else 'no'} (largest: {n_sp}, {sp[n_sp]:.2f}×)"
        out.append([scene, a, b, c])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scene specs (default: {', '.join(C.scene_label(s) for s in SCENES)})")
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 1 s, 2 seeds, 256-spp references")
    ap.add_argument("--resolution", default="48x48", help="WxH (default 48x48)")
    ap.add_argument("--seconds", type=float, default=20.0, help="the budget per render (default 20)")
    ap.add_argument("--reps", type=int, default=5, help="seeds per estimator (default 5)")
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
    seconds, reps = (1.0, 2) if args.quick else (args.seconds, args.reps)
    ref_spp = 256 if args.quick else args.ref_spp
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · every estimator's default mis='auto' (MIS power on scenes with glossy "
                     f"materials, light sampling alone elsewhere) · {res[0]}x{res[1]} · equal "
                     f"{seconds:g} s through `render_passes(pass_spp={PASS_SPP})`, {reps} seeds · references MC tree, "
                     f"independent (+ MIS with BSDF sampling on {', '.join(C.MIS_REFERENCE)}), {ref_spp} spp, "
                     f"key({args.seed})"])
    print("\n".join(head), flush=True)
    rows, floors, refs = [], {}, []
    for spec, label, scene, free, ref, _ in C.scenes_with_references(
            args.scenes or SCENES, lambda spec: res, args.tracer, ref_spp, args.seed, floors=floors, notes=refs,
            reuse_stale=args.reuse_stale_reference, progress=not args.quick):
        ests = {}
        for n in names:
            est = ESTIMATORS[n]()
            ests[n] = est.prepare(scene) if hasattr(est, "prepare") else est
        # the budget counts rendering only: render_passes compiles before its clock starts
        rows += C.compare(label, scene, ests, ref, spps=[], reps=0, seconds=seconds, time_reps=reps,
                          seed=args.seed, free=free, pass_spp=PASS_SPP)
        C.release()

    _, time_tab = C.error_tables(rows, floors, ("MC uniform", "MC tree strat."))
    spreads = C.markdown_table(["scene", "estimator", "relMSE per seed", "spread"],
                               [[r["scene"], r["name"], " · ".join(C.e3(e) for e in r["s"].errors),
                                 f"{spread(r['s'].errors):.2f}×"] for r in rows], "llll")
    goal_tab = C.markdown_table(["scene", f"worst pixel ≤ {WORST_PIXEL_GOAL:.0%} for every estimator",
                                 "MCV median ≤ MC tree strat.'s", f"every seed within {SPREAD_GOAL:g}× of its median"],
                                goals(rows), "llll")
    out = refs + ["", f"Equal {seconds:g} s, {reps} seeds per estimator:", ""] + time_tab + [
        "", "The seeds (spread: the largest of largest / median and median / smallest):", ""] + spreads + [
        "", "The issue's goals (medians over the seeds; relMSE with the reference's floor in it):", ""] + goal_tab
    C.finish("equal_time.py", argv, args.section, head, out, t_start, write)


if __name__ == "__main__":
    main()
