"""Adaptive multiple control variates (Xu & Wang 2025) against every baseline: relMSE at equal spp
and equal time, the gain split into its sources, and the clusters per scene.

Question (issue 6 "Measured"): does `jaxmcv.MCV` beat MC (uniform, power, tree, and tree with the
stratified sampler), RMC O1 and RMC O3, and by how much? Where does the gain come from:
stratifying the samples over the clusters (MCV order 0: each cluster's plain mean), or the CVs on
top (order 1)? Which allocation (random, the paper's; stratified) and which fit (same-sample, the
paper's; cross-fit) win?

Scenes: veach-mis (5 lights: the per-light regime), staircase2 (21), cornell-box:lights=40 (a
generated tens-of-lights scene) and cornell-box:lights=1494 (the paper's count), at 48x48 (veach-mis
48x32). Light sampling only, no MIS, for every estimator (the same integrand) except `MC tree MIS` and
`MCV MIS` (one BSDF sample per sample too, power heuristic), on the MIS-reference scenes only; RMC uses power
selection, as in benchmarks/rmc.py. References: as in benchmarks/_common.py (MC tree, 8192 spp,
with MIS on staircase2 and veach-mis), cached.

Equal spp: `_common.compare` (compiled ahead of time, warmed up, checked finite, renders
interleaved in rotating order; relMSE mean ± s.e. and median; median time). Equal time: the path
`jaxmcv render --time` takes, `render_passes(seconds=)` in passes of 32 spp (the CLI's default),
every CV fitted on all the samples of the render; `time_reps` renders per estimator, interleaved;
the table shows the spp reached and the seconds spent.

    python benchmarks/mcv.py            # the run in RESULTS.md
    python benchmarks/mcv.py --quick    # smoke run: 16x16, small references, nothing written
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.estimators import cut_stats  # noqa: E402
from jaxmcv._rendering import compile_render  # noqa: E402

SECTION = "## Multiple control variates (benchmarks/mcv.py)"
SCENES = {"veach-mis": (48, 32), str(C.STAIRCASE): (48, 48), "cornell-box:lights=40": (48, 48),
          "cornell-box:lights=1494": (48, 48)}
ESTIMATORS = {
    "MC uniform": lambda: jaxmcv.MC(light_sampler="uniform", mis="none", sampler="independent"),
    "MC power": lambda: jaxmcv.MC(light_sampler="power", mis="none", sampler="independent"),
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", mis="none", sampler="independent"),
    "MC tree strat.": lambda: jaxmcv.MC(light_sampler="tree", sampler="stratified", mis="none"),
    "RMC O1": lambda: jaxmcv.RMC(order=1, solver="ls", mis="none", sampler="independent"),
    "RMC O3": lambda: jaxmcv.RMC(order=3, solver="ls", mis="none", sampler="independent"),
    # the gain split: order 0 is each cluster's plain mean (stratification over clusters, no CV)
    "MCV O0": lambda: jaxmcv.MCV(order=0, emission_cv=False, mis="none", sampler="independent"),
    # the paper's estimator: one SGD pass at lr 0.01 from zero, same-sample fit, random allocation
    "MCV paper": lambda: jaxmcv.MCV(order=1, allocation="random", sgd_init="zero", emission_cv=False, mis="none", sampler="independent"),
    # the paper's, from zero, with stratified allocation
    "MCV zero": lambda: jaxmcv.MCV(order=1, sgd_init="zero", emission_cv=False, mis="none", sampler="independent"),
    # the defaults without the emission CV (beyond the paper), then the defaults: stratified
    # allocation, SGD from the cluster mean, same-sample fit, the rep points' emission as a CV
    "MCV no em. CV": lambda: jaxmcv.MCV(order=1, emission_cv=False, mis="none", sampler="independent"),
    "MCV": lambda: jaxmcv.MCV(order=1, mis="none", sampler="independent"),
    "MCV cross-fit": lambda: jaxmcv.MCV(order=1, cross_fit=True, mis="none", sampler="independent"),
    # the direct solve in place of the single SGD pass
    "MCV ls": lambda: jaxmcv.MCV(order=1, solver="ls", mis="none", sampler="independent"),
    "MCV ls cross-fit": lambda: jaxmcv.MCV(order=1, solver="ls", cross_fit=True, mis="none", sampler="independent"),
    "MCV strat.": lambda: jaxmcv.MCV(order=1, sampler="stratified", mis="none"),
    # 4 rep points (2x2) instead of the paper's 16: a quarter of the cluster pass
    "MCV M=4": lambda: jaxmcv.MCV(order=1, rep_points=4, mis="none", sampler="independent"),
    # MIS with one BSDF sample per sample (power heuristic), only on the glossy scenes (MIS_ONLY)
    "MC tree MIS": lambda: jaxmcv.MC(light_sampler="tree", mis="power", sampler="independent"),
    "MCV MIS": lambda: jaxmcv.MCV(order=1, mis="power", sampler="independent"),
    "MC power MIS": lambda: jaxmcv.MC(light_sampler="power", mis="power", sampler="independent"),
    "RMC O1 MIS": lambda: jaxmcv.RMC(order=1, solver="ls", mis="power", sampler="independent"),
}
# Equal time runs the CLI's path: `render_passes(seconds=)` in passes of the CLI's default size.
PASS_SPP = 32
MIS_ONLY = ("MC tree MIS", "MCV MIS", "MC power MIS", "RMC O1 MIS")   # rendered only on the scenes in _common.MIS_REFERENCE
BASELINES = ("MC uniform", "MC tree strat.")


def mcv_stats(scene, est, spp: int, seed: int) -> dict:
    """Per-pixel MCV stats of one render (means over the image)."""
    run, _ = compile_render(scene, est, spp=spp)
    st = run(jax.random.key(seed + 5)).stats
    return {k: float(np.mean(np.asarray(v))) for k, v in st.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, small references, 2 rounds; "
                    "nothing written")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS), help="comma list of estimator names")
    ap.add_argument("--spp", type=int, default=64, help="the equal-spp level (default 64)")
    ap.add_argument("--reps", type=int, default=None, help="renders per estimator at equal spp (default 6)")
    ap.add_argument("--seconds", type=float, default=None, help="equal-time budget per render (default 2; 0: skip)")
    ap.add_argument("--time-reps", type=int, default=None, help="equal-time renders per estimator (default 4)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 8192)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    reps = args.reps or (2 if args.quick else 6)
    time_reps = args.time_reps or (2 if args.quick else 4)
    seconds = args.seconds if args.seconds is not None else (0.5 if args.quick else 2.0)
    ref_spp = args.ref_spp or (256 if args.quick else 8192)
    spp = 16 if args.quick else args.spp
    names = args.estimators.split(",")
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown:
        raise SystemExit(f"--estimators: unknown {unknown}; expected names from {list(ESTIMATORS)}")
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · light sampling only (no MIS) except the rows named MIS · references: MC tree, independent "
                     f"(+ MIS with BSDF sampling on {', '.join(C.MIS_REFERENCE)}), {ref_spp} spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    rows, floors, refs, clusters = [], {}, [], []
    for spec, label, scene, free, ref, res in C.scenes_with_references(
            args.scenes.split(","), lambda spec: (16, 16) if args.quick else SCENES.get(spec, (48, 48)), args.tracer,
            ref_spp, args.seed, floors=floors, notes=refs, reuse_stale=args.reuse_stale_reference,
            progress=not args.quick):
        ests = {}
        for n in names:
            if n in MIS_ONLY and label not in C.MIS_REFERENCE:
                continue
            est = ESTIMATORS[n]()
            ests[n] = est.prepare(scene) if hasattr(est, "prepare") else est
        rows += C.compare(label, scene, ests, ref, spps=[spp], reps=reps, seconds=seconds, time_reps=time_reps,
                          seed=args.seed, free=free, pass_spp=PASS_SPP)
        mcv_name = next((n for n in names if n == "MCV"), next((n for n in names if n.startswith("MCV")), None))
        C.release()
        if mcv_name:
            st = cut_stats(scene, ests[mcv_name])
            st.pop("maps")
            rs = mcv_stats(scene, ests[mcv_name], spp, args.seed)
            clusters.append([label, st["lights"], st["regime"], f"{st['mean_cut_size']:.2f}"
                             f" ({st['cut_size_range'][0]:.1f}–{st['cut_size_range'][1]:.1f})"
                             if st["regime"] != "per-light" else "—",
                             f"{st['mean_cvs']:.2f} ({st['cv_range'][0]}–{st['cv_range'][1]})",
                             f"{st['max_clusters']} / {st['max_clusters_bound']}",
                             f"{st['coefficient_bytes_per_pixel']} / {st['worst_case_bytes_per_pixel']}",
                             f"{rs.get('fitted_clusters', math.nan):.2f}", f"{rs.get('empty_clusters', math.nan):.2f}"])

    spp_tab, time_tab = C.error_tables(rows, floors, BASELINES)

    def gain(scene, mode, a, b):
        """relMSE_a / relMSE_b (floor off), at equal time times seconds_a / seconds_b (the efficiency
        ratio: the spp is set from a one-level timing, so the seconds spent differ): > 1: b is better."""
        f = floors[scene][0]
        g = {r["name"]: r for r in rows if r["scene"] == scene and r["mode"] == mode}
        if a not in g or b not in g:
            return "—"
        t = g[a]["s"].time / g[b]["s"].time if mode == "time" else 1.0
        return C.ratio(C.above_floor(g[a]["s"].mean, f) / C.above_floor(g[b]["s"].mean, f) * t)

    split = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        for mode, what in (("spp", f"{spp} spp"), ("time", f"{seconds:g} s")):
            if not any(r["scene"] == scene and r["mode"] == mode for r in rows):
                continue
            split.append([scene, what, gain(scene, mode, "MC uniform", "MCV"), gain(scene, mode, "RMC O1", "MCV"),
                          gain(scene, mode, "MC tree strat.", "MCV"), gain(scene, mode, "MC tree", "MCV O0"),
                          gain(scene, mode, "MCV O0", "MCV no em. CV"), gain(scene, mode, "MCV no em. CV", "MCV"),
                          gain(scene, mode, "MCV paper", "MCV zero"), gain(scene, mode, "MCV zero", "MCV no em. CV"),
                          gain(scene, mode, "MCV", "MCV cross-fit"), gain(scene, mode, "MCV", "MCV ls"),
                          gain(scene, mode, "MC tree strat.", "MCV strat."), gain(scene, mode, "MC uniform", "MCV strat."),
                          gain(scene, mode, "MCV", "MCV M=4"), gain(scene, mode, "MC tree MIS", "MCV MIS"),
                          gain(scene, mode, "MCV", "MCV MIS"), gain(scene, mode, "MC power MIS", "RMC O1 MIS")])
    out = ["### Error at equal spp and equal time", ""] + refs + [
        "",
        "Estimators: MC with uniform, power, tree selection, and tree with the stratified sampler "
        "(`sampler=\"stratified\"`); RMC O1 and O3 (direct solve, power selection, Salaün's 2-D basis); MCV: "
        "`MCV O0` order 0 (each cluster's plain mean: the stratification over clusters alone), `MCV paper` "
        "(order 1, one SGD pass at lr 0.01 from zero coefficients, same-sample fit, random allocation), `MCV zero` "
        "(the same with stratified allocation), `MCV no em. CV` (the defaults without the emission CV: stratified "
        "allocation, the SGD started at each cluster's mean), `MCV` (the defaults, with the rep points' emission as a "
        "control variate for the emission the camera sees, beyond the paper), `MCV cross-fit` (unbiased), `MCV ls` and `MCV ls cross-fit` (the direct ridge solve in place of the "
        "SGD pass), `MCV strat.` (defaults + the stratified sampler), `MCV M=4` (defaults with 4 rep points); on "
        f"{', '.join(C.MIS_REFERENCE)} only, with one BSDF sample per sample and the power heuristic: `MC tree MIS` "
        "and `MCV MIS` (the defaults + `mis=\"power\"`; the light strategy's pdf is the pixel's cluster mixture). "
        "Every MCV has max_clusters resolved by `prepare` (no pixel merges).",
        "",
        f"Equal spp: {reps} renders per estimator, interleaved (relMSE: mean ± s.e. over the renders, and the median; "
        f"time: median, compilation apart). Equal time: `render_passes(seconds={seconds:g}, pass_spp={PASS_SPP})`, the "
        f"CLI's `--time` path (every CV fitted on all the render's samples), {time_reps} renders each, interleaved; the "
        "spp and seconds are what was reached and spent. relMSE = mean over pixels and channels of (test − ref)² / "
        "(ref² + 1e-2), including the reference's noise floor (its share is a column); gain vs X = "
        "(relMSE_X − floor) / (relMSE − floor), > 1: better than X.",
        "", "Equal spp:", ""] + spp_tab + ["", "Equal time:", ""] + time_tab + [
        "", "### Where the gain comes from", "",
        "Ratios of mean relMSE (floor off; > 1: the second is better); at equal time, of relMSE × seconds spent "
        "(the efficiency ratio, which corrects for what is left of the gap between the budget and the seconds "
        "spent). MCV vs MC uniform, vs RMC O1, vs MC tree "
        "strat. are the issue's targets (≥ 5×, > 1×, ≥ 1.5×). Stratification over clusters: MC tree → MCV O0; "
        "the light CVs on top: MCV O0 → MCV no em. CV; the emission CV: MCV no em. CV → MCV; allocation: MCV paper (random) → "
        "MCV zero (stratified); SGD start: MCV zero → MCV no em. CV; fit: MCV "
        "(same-sample) → MCV cross-fit; solver: MCV (one SGD pass) → MCV ls (direct solve); with the stratified sampler: "
        "MC tree strat. → MCV strat., MC uniform → MCV strat.; rep points: MCV (16) → MCV M=4; with MIS (glossy "
        "scenes only): MC tree MIS → MCV MIS, what MIS adds to MCV: MCV → MCV MIS, and RMC with MIS against MC with the "
        "same (power) selection and MIS: MC power MIS → RMC O1 MIS.",
        ""] + C.markdown_table(["scene", "budget", "uniform → MCV", "RMC O1 → MCV", "tree strat. → MCV",
                                "tree → MCV O0", "MCV O0 → no em. CV", "emission CV", "random → stratified alloc.",
                                "SGD from 0 → from the mean", "same-sample → cross-fit", "sgd → ls",
                                "tree strat. → MCV strat.", "uniform → MCV strat.", "16 → 4 rep points",
                                "MC tree MIS → MCV MIS", "MCV → MCV MIS", "MC power MIS → RMC O1 MIS"], split) + [
        "", "### Clusters (Table 1 analogue)", "",
        "`jaxmcv stats` on each scene at the benchmark's resolution (the MCV defaults: 16 rep points, max_cut 16, "
        "threshold 0.02); cut size over the rep points with a hit, mean (range of the per-pixel means); CVs per "
        "pixel, mean (range); slots = the resolved max_clusters against the worst case min(M (max_cut − 1) + 1, N); "
        f"coefficient bytes per pixel (float32, order 1); fitted / empty = clusters per pixel that got a CV fit / no "
        f"sample, in one {spp}-spp render of `MCV`.", ""] + C.markdown_table(
        ["scene", "lights", "regime", "cut size", "CVs per pixel", "slots / worst", "bytes / worst", "fitted",
         "empty"], clusters) + [""]
    C.finish("mcv.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
