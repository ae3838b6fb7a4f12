"""The paper's evaluation in one command (Xu & Wang 2025, §6; issue 32): Table 1, Figs. 1/6/7, 8, 10, 11, 12.

Per scene (a `jaxmcv.load_scene` spec; default `SCENES`, the shared ones skipped with a message
where absent), at one resolution:

- Figs. 1, 6, 7 (equal time) and Fig. 8 (convergence): one `jaxmcv.compare.compare` run of MC with
  uniform selection, Salaün et al.'s RMC at orders 1 and 3 (same-sample least squares, uniform
  selection: paper_figures.FIG2), MCV at order 1, adaptive tree splitting (CEK18,
  `jaxmcv.TreeSplit`) and optimal MIS (KVG19, `jaxmcv.OptimalMIS`, the light strategy against the
  BSDF), every estimator with its default MIS. Compilation is off the clock; `--reps` seeds per
  budget, in rotating order. The largest budget is the equal-time figure: relMSE, the speed-up
  against MC (compare's floor-corrected efficiency ratio) and the outlier-aware figures (the worst
  pixel's and the worst 0.1%'s share of relMSE, relMSE without that 0.1%; medians over the seeds).
  All budgets give the convergence plot. `jaxmcv.compare.write` puts the images and the offline
  HTML viewer in OUT/<scene>/.
- Fig. 10: the balance heuristic, optimal MIS and MCV with one CV per light (omis.ESTIMATORS), at
  equal samples per technique: `--fig10-spp-per-light` × N spp (the paper: 24), N capped at 16
  (`OptimalMIS(techniques="per-light")` takes at most 16 lights; above that, only the light-vs-BSDF
  rows). `_common.compare` at equal spp.
- Fig. 12: adaptive tree splitting against MCV at equal spp, with the render time
  (tree_split.ESTIMATORS, and the lights each shading point draws).
- Table 1: lights, mean cut size and CVs per pixel (`jaxmcv.estimators.cut_stats` of the prepared
  MCV), and the CVs fitted in the equal-time MCV render, beside the paper's numbers.

Each of the paper's statements (`STATEMENTS`, paraphrased from §6) stands beside our numbers with a
verdict: "holds" or "does not hold" (with ", within 2 s.e." where the deciding difference is within
twice its standard error over the seeds), or "not resolved by the reference" where a relMSE is within
twice the reference's noise floor. Fig. 11: uniform and light-tree selection combined by
`OptimalMIS(techniques="uniform+tree")` (the tree in place of the paper's trained selection, which
jaxmcv does not have), at Fig. 12's spp. Fig. 2 is benchmarks/paper_figures.py's.

Reference: `_common.reference_estimator` (MC tree, + MIS on `_common.MIS_REFERENCE`), two halves
cached under `_common.CACHE` (paper_figures.halves, shared with its Fig. 8). Output: OUT/report.md,
OUT/verdicts.json, OUT/index.html (links to the scenes' viewers and the report), OUT/<scene>/; and,
unless --quick, the RESULTS.md section with the convergence plots in benchmarks/figures/.

    python benchmarks/paper.py                      # the run in RESULTS.md
    python benchmarks/paper.py --quick              # smoke run: one 8x8 built-in, nothing in RESULTS.md
    python benchmarks/paper.py veach-mis scene.pbrt --out DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import html
import json
import math
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)
import omis as OM  # noqa: E402
import paper_figures as PF  # noqa: E402
import tree_split as TS  # noqa: E402

import numpy as np  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv import compare as jcompare  # noqa: E402
from jaxmcv.errors import RenderError, UnfittedWarning  # noqa: E402
from jaxmcv.estimators import cut_stats  # noqa: E402
from jaxmcv.metrics import relmse  # noqa: E402

SECTION = "## The paper's evaluation (benchmarks/paper.py)"
CORPUS = C.SCENES_DIR / "corpus"
# The corpus scenes lit by the most emitters (area lights only, 4 and 6: corpus.py's table); the
# shared veach-mis file has 3 lights, the built-in the paper's 5.
SCENES = ["cornell-box:lights=1494", str(C.STAIRCASE), "veach-mis",
          *[str(CORPUS / n / "pbrt-v4" / "scene-v4.pbrt") for n in ("coffee", "veach-bidir")]]
QUICK_SCENE = "cornell-box:lights=8"
BASELINE = "MC uniform"
FIG1 = {  # label -> estimator factory(scene)
    BASELINE: PF.FIG2["MC uniform"],
    "RMC O1": PF.FIG2["RMC O1"],
    "RMC O3": PF.FIG2["RMC O3"],
    "MCV": lambda sc: jaxmcv.MCV(order=1, sampler="independent"),
    "split 0.02/16": lambda sc: TS.ESTIMATORS["split 0.02/16"](),
    "OMIS light+bsdf": lambda sc: OM.ESTIMATORS["OMIS light+bsdf"](),
}
PER_LIGHT_MAX = 16   # OptimalMIS(techniques="per-light")'s limit, as omis.py
FIG10_FULL = ["MC balance uniform", "MC balance power", "OMIS light+bsdf", *OM.PER_LIGHT]
FIG12_FULL = ["MC tree", "split 0.1/4", "split 0.02/16", "MCV"]
FIG12_QUICK = ["split 0.02/16", "MCV"]
FIG11_QUICK = ["MC uniform", "OMIS uniform+tree"]
FIG1_QUICK = [BASELINE, "RMC O1", "MCV"]   # --quick: a smoke test of every figure, not every row
MANY_LIGHTS = 100   # the paper's line between "fewer than 100 lights" and "many lights" (§6.1)
# The paper's Table 1: lights, average cut size (None: "/"), CVs per pixel.
PAPER_TABLE1 = {"staircase1": (2, None, "2"), "veach-mis": (5, None, "5"), "staircase2": (21, 7.9, "0–12"),
                "bathroom": (32, 5.1, "0–10"), "classroom": (162, 7.6, "0–31"),
                "cornell-box": (1494, 10.28, "4–33")}
STATEMENTS = {  # key -> (figure, the paper's statement, paraphrased from §6)
    "fig1": ("Figs. 1, 6, 7", "at equal time MCV (order 1) has the lowest error, below MC (uniform selection) and "
             "Salaün et al.'s RMC at orders 1 and 3, with few lights (veach-mis) and many (§6.1)"),
    "fig7": ("Fig. 7", "with many lights (classroom, cornell-box) RMC becomes less efficient than MC (§6.1)"),
    "fig8": ("Fig. 8", "MCV converges faster than both MC and RMC, in all scenes (§6.1)"),
    "fig8rmc": ("Fig. 8", "below 100 lights (bathroom, staircase2) RMC outperforms MC; with many more (classroom, "
                "cornell-box) it fails to surpass MC (§6.1)"),
    "fig10omis": ("Fig. 10", "optimal MIS weights (b) improve on the balance heuristic (a), light against BSDF "
                  "sampling at equal samples per technique (the figure's ordering; the issue's goal)"),
    "fig10": ("Fig. 10", "one CV per light gives \"a slight improvement\" over Kondapaneni et al.'s optimal weights "
              "(veach-mis, 24 samples per light per technique; §6.2)"),
    "fig12": ("Fig. 12", "at equal spp MCV yields \"a modest improvement\" in image quality over Conty Estevez et "
              "al.'s adaptive tree splitting (the figure reports the time too; §6.3)"),
}
HOLDS, FAILS, OPEN = "holds", "does not hold", "not resolved by the reference"


# --------------------------------------------------------------------------------------------
# verdicts


def lower(a, b, floor: float, strict: bool = True):
    """Whether a's error is below b's (strict) or not above it: a, b = (label, relMSE mean, its s.e.,
    seconds spent) (at equal spp: seconds 1); the floor-corrected relMSE × seconds is compared (at
    equal time, the efficiency). Returns (verdict, text, tie): tie where the difference is within
    2 s.e. (or none: the same estimate, e.g. optimal MIS that fitted no weight)."""
    (na, ma, sa, ta), (nb, mb, sb, tb) = a, b
    xa, xb = C.above_floor(ma, floor), C.above_floor(mb, floor)
    if not (math.isfinite(xa) and math.isfinite(xb)):
        return OPEN, f"{nb} → {na}: relMSE {C.e3(mb)} → {C.e3(ma)}, within 2× the floor {floor:.1e}", False
    se = math.hypot(sa * ta, sb * tb)
    z = (xb * tb - xa * ta) / se if se > 0 and math.isfinite(se) else math.nan
    tie = not (math.isfinite(z) and abs(z) >= 2)
    text = f"{nb} → {na}: {C.ratio(xb * tb / (xa * ta))}"
    if ma == mb:
        return (FAILS if strict else HOLDS), text + " (the same relMSE)", True
    return (HOLDS if xa * ta < xb * tb else FAILS), text, tie


def combine(parts, how: str = "all"):
    """One (verdict, text, tie) of several: "all" must hold, or "any" (the best one decides)."""
    vs = [p[0] for p in parts]
    good, bad = (HOLDS, FAILS) if how == "all" else (FAILS, HOLDS)
    if bad in vs:
        v = bad
        tie = all(p[2] for p in parts if p[0] == bad)
    elif OPEN in vs:
        v, tie = OPEN, False
    else:
        v, tie = good, any(p[2] for p in parts)
    return v, "; ".join(p[1] for p in parts), tie


def verdict_cell(v: str, tie: bool) -> str:
    return f"**{v}**" + (", within 2 s.e." if tie and v != OPEN else "")


def fig1_verdicts(scene: str, result) -> list[dict]:
    """The Figs. 1/6/7 and Fig. 8 statements on one `compare` result."""
    f = result.reference.noise_floor
    by = {(s["label"], s["budget"]): s for s in result.summary}

    def arg(label, budget):
        s = by[label, budget]
        return label, s["relmse_mean"], s["relmse_se"], s["seconds"]

    top, out = result.budgets[-1], []
    have = [n for n in (BASELINE, "RMC O1", "RMC O3") if (n, top) in by]
    if ("MCV", top) in by and have:
        out.append(("fig1", combine([lower(arg("MCV", top), arg(n, top), f) for n in have])))
    rmc = [n for n in ("RMC O1", "RMC O3") if (n, top) in by]
    many = result.lights >= MANY_LIGHTS
    if many and rmc and (BASELINE, top) in by:
        out.append(("fig7", combine([lower(arg(BASELINE, top), arg(n, top), f, strict=False) for n in rmc])))
    if ("MCV", top) in by and have:
        per = [combine([lower(arg("MCV", b), arg(n, b), f) for n in have]) for b in result.budgets]
        out.append(("fig8", combine([(v, f"{b:g} s: {t}", tie) for b, (v, t, tie) in zip(result.budgets, per)])))
    if rmc and (BASELINE, top) in by:
        per = []
        for b in result.budgets:
            if many:   # RMC fails to surpass MC: MC at or below every order
                per.append(combine([lower(arg(BASELINE, b), arg(n, b), f, strict=False) for n in rmc]))
            else:      # RMC outperforms MC: the better order decides
                per.append(combine([lower(arg(n, b), arg(BASELINE, b), f) for n in rmc], "any"))
        v, t, tie = combine([(v, f"{b:g} s: {t}", tie) for b, (v, t, tie) in zip(result.budgets, per)])
        want = "MC at or below both RMC orders" if many else "the better RMC order below MC"
        out.append(("fig8rmc", (v, f"{result.lights} lights, so {want}: {t}", tie)))
    return [dict(key=k, scene=scene, verdict=v, text=t, tie=tie) for k, (v, t, tie) in out]


def spp_verdicts(rows: list[dict], floors: dict, pairs: dict) -> list[dict]:
    """Statements on `_common.compare` rows at equal spp: pairs {key: [(better, than), ...]}; the
    time of each render in the text (Fig. 12 reports it)."""
    out = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        g = {r["name"]: r["s"] for r in rows if r["scene"] == scene and r["mode"] == "spp"}
        for key, want in pairs.items():
            parts = []
            for a, b in want:
                if a in g and b in g:
                    v, t, tie = lower((a, g[a].mean, g[a].se, 1.0), (b, g[b].mean, g[b].se, 1.0), floors[scene][0])
                    parts.append((v, f"{t} (time {1e3 * g[b].time:.0f} → {1e3 * g[a].time:.0f} ms)", tie))
            if parts:
                v, t, tie = combine(parts)
                out.append(dict(key=key, scene=scene, verdict=v, text=t, tie=tie))
    return out


def verdict_lines(verdicts: list[dict], keys) -> list[str]:
    """For each statement of `keys`: the paper's words, then a table scene | measured | verdict."""
    out = []
    for key in keys:
        vs = [v for v in verdicts if v["key"] == key]
        if not vs:
            continue
        fig, says = STATEMENTS[key]
        out += [f"The paper ({fig}): {says}. Ours: \"A → B: g\" is relMSE_A / relMSE_B, the floor taken off (at "
                "equal time, × the seconds spent); g > 1 is the claim's way.", ""]
        out += C.markdown_table(["scene", "measured", "verdict"],
                                [[v["scene"], v["text"], verdict_cell(v["verdict"], v["tie"])] for v in vs], "lll")
        out.append("")
    return out


def glance(verdicts: list[dict]) -> list[str]:
    rows = []
    for key, (fig, says) in STATEMENTS.items():
        vs = [v for v in verdicts if v["key"] == key]
        if vs:
            count = {w: [v["scene"] + (" (within 2 s.e.)" if v["tie"] and w != OPEN else "") for v in vs
                         if v["verdict"] == w] for w in (HOLDS, FAILS, OPEN)}
            rows.append([fig, says] + [", ".join(count[w]) or "—" for w in (HOLDS, FAILS, OPEN)])
    return C.markdown_table(["figure", "the paper (paraphrased)", "holds on", "does not hold on",
                             "not resolved by the reference on"], rows, "lllll")


# --------------------------------------------------------------------------------------------
# measuring


def fast_compile() -> None:
    """--quick's numbers are a smoke test, and its time is compilation: XLA:CPU's legacy emitters
    and LLVM optimisation level 0 (tests/conftest.py: the same programs, compiled faster). Effective
    only before JAX starts its backend (the header's jax.devices()); recorded in the header."""
    flags = os.environ.get("XLA_FLAGS", "")
    for f in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"):
        if f.split("=")[0] not in flags:
            flags = f"{flags} {f}".strip()
    os.environ["XLA_FLAGS"] = flags


def references(spec, scene, spp: int, seed: int):
    """The scene's reference as `jaxmcv.compare.Reference` and as `_common.Reference`, from the
    same two cached halves (paper_figures.halves, the files of its Fig. 8)."""
    est, label = C.reference_estimator(spec)
    a, b, va, vb, secs, cached = PF.halves(C.scene_label(spec) + "-" + label, scene, est, spp, seed, pass_spp=64)
    jref = jcompare.Reference.from_halves(a, b, spp=spp, variances=(va, vb), reused=cached,
                                          seconds=0.0 if cached else secs)
    cref = C.Reference(jref.rgb, ((np.asarray(va, np.float64) + vb) / 4).astype(np.float32), spp, secs, cached, False,
                       C.CACHE, label, float(relmse(a, b)))
    return jref, cref


def usable(scene, factories: dict, notes: list, label: str) -> dict:
    """{name: prepared estimator} of those `scene` takes; a refusal is noted and the row left out."""
    out = {}
    for name, make in factories.items():
        est = make()
        try:
            est.check(scene)
            out[name] = est.prepare(scene)
        except RenderError as e:
            notes.append(f"- {label}: {name} left out: {e}")
            print(notes[-1], flush=True)
    return out


def table1_row(label: str, scene, mcv, result) -> list[str]:
    st = cut_stats(scene, mcv)
    st.pop("maps")
    paper = PAPER_TABLE1.get(label.split(":")[0])
    paper = paper if paper and paper[0] == st["lights"] else None   # the paper's scene: the same name and lights
    per = st["regime"] == "per-light"
    cut = "/" if per else f"{st['mean_cut_size']:.2f} ({st['cut_size_range'][0]:.1f}–{st['cut_size_range'][1]:.1f})"
    rep = result.images.get("MCV") if result else None
    fitted = (f"{float(np.mean(np.asarray(rep.stats['fitted_clusters']))):.2f}"
              if rep is not None and "fitted_clusters" in rep.stats else "—")
    return [label, str(st["lights"]), str(paper[0]) if paper else "—", st["regime"], cut,
            ("/" if paper[1] is None else f"{paper[1]:g}") if paper else "—",
            f"{st['mean_cvs']:.2f} ({st['cv_range'][0]}–{st['cv_range'][1]})", paper[2] if paper else "—", fitted]


def fig1_cells(label: str, result) -> list[list[str]]:
    top = result.budgets[-1]
    cells = []
    for s in (s for s in result.summary if s["budget"] == top):
        r = s["efficiency_ratio"]
        sp = C.ratio(r) + (f" ± {s['efficiency_ratio_se']:.2g}" if math.isfinite(r) and s["label"] != BASELINE else "")
        cells.append([label, s["label"], f"{s['spp']:.0f}", f"{s['seconds']:.2f}",
                      C.pm(s["relmse_mean"], s["relmse_se"]), C.e3(s["relmse_median"]),
                      C.pct(s["worst_pixel_share_median"]), C.pct(s["worst_share_median"]),
                      C.e3(s["trimmed_relmse_median"]), f"**{sp}**"])
    return cells


# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Run:
    """The settings of one run and what it measured."""

    args: argparse.Namespace
    res: tuple
    budgets: list
    reps: int
    per_light: int   # Fig. 10: spp per light
    spp12: int
    ref_spp: int
    out_dir: Path
    write: bool
    results: dict = dataclasses.field(default_factory=dict)   # scene -> CompareResult
    links: dict = dataclasses.field(default_factory=dict)     # scene -> (folder, compare.write's JSON)
    notes: list = dataclasses.field(default_factory=list)
    table1: list = dataclasses.field(default_factory=list)
    verdicts: list = dataclasses.field(default_factory=list)
    rows10: list = dataclasses.field(default_factory=list)
    rows11: list = dataclasses.field(default_factory=list)
    rows12: list = dataclasses.field(default_factory=list)
    floors: dict = dataclasses.field(default_factory=dict)
    drawn: list = dataclasses.field(default_factory=list)
    t_start: float = dataclasses.field(default_factory=time.perf_counter)

    def log(self, text: str) -> None:
        print(f"{text} ({time.perf_counter() - self.t_start:.0f} s)", flush=True)


def fig10_names(N: int, quick: bool) -> list[str]:
    """Fig. 10's rows for N lights: the per-light ones only up to PER_LIGHT_MAX; --quick, the figure's
    three (or the light-vs-BSDF pair above PER_LIGHT_MAX)."""
    if N <= PER_LIGHT_MAX:
        return ["MC balance uniform", *OM.PER_LIGHT] if quick else FIG10_FULL
    return [n for n in (["MC balance power", "OMIS light+bsdf"] if quick else FIG10_FULL) if n not in OM.PER_LIGHT]


def measure(run: Run, spec) -> None:
    """Every figure on one scene (skipped with a note where its file is absent)."""
    a, q = run.args, run.args.quick
    scene = C.load(spec, run.res, a.tracer)
    label = C.scene_label(spec)
    if scene is None:
        run.notes.append(f"- {label}: skipped, {spec} is not there")
        return
    jref, cref = references(spec, scene, run.ref_spp, a.seed)
    free = ~C.emitter_pixels(scene)
    run.floors[label] = (cref.floor, cref.floor_on(free))
    run.notes.append(cref.describe(f"{label} at {run.res[0]}x{run.res[1]} ({scene.num_lights} lights, "
                                   f"{scene.num_triangles} triangles; {1 - free.mean():.0%} of the pixels see an "
                                   "emitter)"))
    print(run.notes[-1], flush=True)

    run.log(f"{label}: Figs. 1/6/7 and 8, equal time")
    ests = usable(scene, {n: (lambda f=f: f(scene)) for n, f in FIG1.items() if not q or n in FIG1_QUICK},
                  run.notes, label)
    result = jcompare.compare(scene, ests, budgets=run.budgets, reps=run.reps, seed=a.seed, reference=jref,
                              baseline=BASELINE, progress=False)
    result.scene = label
    print(result.table(), flush=True)
    slug = C._slug(label)
    run.log(f"{label}: writing {run.out_dir / slug}")
    run.links[label] = (slug, jcompare.write(result, run.out_dir / slug))
    run.results[label] = result
    run.verdicts += fig1_verdicts(label, result)
    run.log(f"{label}: Table 1")
    run.table1.append(table1_row(label, scene, ests.get("MCV") or jaxmcv.MCV(order=1, sampler="independent").prepare(scene), result))
    C.release()

    spp10 = run.per_light * min(scene.num_lights, PER_LIGHT_MAX)
    run.log(f"{label}: Fig. 10 at {spp10} spp")
    e10 = usable(scene, {n: OM.ESTIMATORS[n] for n in fig10_names(scene.num_lights, q)}, run.notes, label)
    if e10:
        run.rows10 += C.compare(label, scene, e10, cref, spps=[spp10], reps=run.reps, seconds=0, time_reps=run.reps,
                                seed=a.seed, free=free)
    C.release()

    run.log(f"{label}: Fig. 11 at {run.spp12} spp")
    e11 = usable(scene, {n: f for n, f in OM.FIG11.items() if not q or n in FIG11_QUICK}, run.notes, label)
    if e11:
        run.rows11 += C.compare(label, scene, e11, cref, spps=[run.spp12], reps=run.reps, seconds=0,
                                time_reps=run.reps, seed=a.seed, free=free)
    C.release()

    run.log(f"{label}: Fig. 12 at {run.spp12} spp")
    e12 = usable(scene, {n: TS.ESTIMATORS[n] for n in (FIG12_QUICK if q else FIG12_FULL)}, run.notes, label)
    for n, est in e12.items():   # from the equal-time render where it has one
        if isinstance(est, jaxmcv.TreeSplit):
            rep = result.images.get(n)
            d = (float(np.mean(np.asarray(rep.stats["light_samples"]))) if rep is not None
                 else TS.lights_drawn(scene, est, run.spp12))
            run.drawn.append([label, n, f"{d:.2f}", str(est.max_cut)])
    run.rows12 += C.compare(label, scene, e12, cref, spps=[run.spp12], reps=run.reps, seconds=0, time_reps=run.reps,
                            seed=a.seed, free=free)
    C.release()


def body(run: Run, report: bool) -> list[str]:
    """The report's lines; report: OUT/report.md (links into OUT), else the RESULTS.md section
    (the convergence plots in benchmarks/figures/)."""
    budgets, per_light, spp12, reps = run.budgets, run.per_light, run.spp12, run.reps
    out = ["### The paper's statements at a glance", "",
           "Each statement of §6 (paraphrased) and the scenes where our numbers bear it out; the tables below give "
           "the numbers. \"within 2 s.e.\": the deciding difference is within twice its standard error.",
           ""] + glance(run.verdicts) + [""] + run.notes + [""]
    if report:
        out += ["Viewers (jaxmcv compare's offline HTML, the equal-time renders at the largest budget): "
                + " · ".join(f"[{lb}]({s}/index.html)" for lb, (s, _) in run.links.items()), ""]
    else:
        out += [f"Images and the offline HTML viewers: {run.out_dir}/<scene>/index.html (not in the repository).", ""]

    out += ["### Table 1: lights, cut size and CVs per scene", "",
            "`jaxmcv.estimators.cut_stats` of `MCV(order=1).prepare(scene)` (16 rep points, max_cut 16, threshold "
            "0.02) at this resolution: the cut size over the rep points that hit, mean (range of the per-pixel "
            "means; \"/\": one CV per light, as the paper marks it); CVs per pixel, mean (range); CVs fitted: the "
            "mean per pixel in the equal-time MCV render at the largest budget. \"(paper)\": its Table 1 for the "
            "scene of that name and number of lights.", ""]
    out += C.markdown_table(["scene", "lights", "(paper)", "regime", "avg. cut size", "(paper)", "CVs per pixel",
                             "(paper)", "CVs fitted"], run.table1, "lrrlrrrrr") + [""]

    out += ["### Figs. 1, 6, 7: equal time", "",
            f"`jaxmcv.compare.compare` at {budgets[-1]:g} s, {reps} seeds (rotating order, compilation off the "
            "clock). MC: uniform light selection (the paper's); RMC O1, O3: Salaün et al.'s same-sample least "
            "squares, uniform selection; MCV: order 1, jaxmcv's defaults; split 0.02/16: `TreeSplit` (CEK18); "
            "OMIS light+bsdf: `OptimalMIS` (KVG19, one light and one BSDF sample per sample). Speed-up: "
            f"(relMSE_MC − floor) s_MC / ((relMSE − floor) s), compare's efficiency ratio against {BASELINE}, "
            "the paper's \"speed-up relative to MC\"; '— (floor)' within twice the reference's floor. The outlier "
            "figures are medians over the seeds, the floor not taken off.", ""]
    cells = [c for lb, r in run.results.items() for c in fig1_cells(lb, r)]
    out += C.markdown_table(["scene", "estimator", "spp", "seconds", "relMSE (mean ± s.e.)", "median relMSE",
                             *C.OUTLIER_HEAD, f"speed-up vs {BASELINE}"], cells, "llrrrrrrrr") + [""]
    if report:
        for lb, (s, data) in run.links.items():
            imgs = [f"[reference]({s}/{data['reference']['png']})"] + [
                f"[{n}]({s}/{e['png']})" for n, e in data["images"].items()]
            out.append(f"- {lb}: " + " · ".join(imgs) + f" · [viewer]({s}/index.html)")
        out.append("")
    out += verdict_lines(run.verdicts, ("fig1", "fig7"))

    out += ["### Fig. 8: convergence over time", "",
            f"The same runs at every budget ({', '.join(f'{b:g}' for b in budgets)} s): relMSE against the seconds "
            "spent, log-log (compare's convergence plot).", ""]
    for lb, r in run.results.items():
        s = run.links[lb][0]
        out += [f"#### {lb} ({r.lights} lights)", ""]
        if report:
            out += [f"![Fig. 8: {lb}]({s}/convergence.png)", ""]
        elif run.write:
            out += [f"![Fig. 8: {lb}](figures/paper_fig8_{s}.png)", ""]
        out += PF.fig8_table(r) + ["", "; ".join(PF.fig8_findings(r)) + ".", ""]
    out += verdict_lines(run.verdicts, ("fig8", "fig8rmc"))

    out += ["### Fig. 10: balance heuristic, optimal MIS and MCV per light", "",
            f"Equal samples per technique: {per_light} × N spp (N lights, at most {PER_LIGHT_MAX}), each sample "
            "one light and one BSDF sample; `_common.compare` at equal spp, time the median render. MC balance: "
            "the balance heuristic (uniform or power selection); OMIS: `OptimalMIS` light against BSDF "
            "(light+bsdf) or one technique per light (per light, the figure's (b)); MCV per light balance: one "
            "CV per light with MIS (the figure's (c)). The per-light rows only with at most "
            f"{PER_LIGHT_MAX} lights.", ""]
    for lb in dict.fromkeys(r["scene"] for r in run.rows10):
        rs = [r for r in run.rows10 if r["scene"] == lb]
        names = [r["name"] for r in rs]
        a = "MC balance uniform" if "MC balance uniform" in names else names[0]
        b = next((n for n in ("OMIS per light uniform", "OMIS light+bsdf") if n in names), a)
        out += [f"#### {lb}", ""] + C.error_tables(rs, run.floors, (a, b))[0] + [""]
    out += verdict_lines(run.verdicts, ("fig10omis", "fig10"))
    out += ["### Fig. 11: two light selections combined by optimal weights", "",
            f"Light sampling only, `_common.compare` at {spp12} spp, {reps} keys (benchmarks/omis.py's Fig. 11 "
            "rows): MC with uniform and with light-tree selection, `OptimalMIS(techniques=\"uniform+tree\")` (one "
            "light sample by each per primary sample, so twice the MC rows' light samples; the tree stands in for "
            "the paper's trained selection, which jaxmcv does not have) and MCV order 1.", ""]
    for lb in dict.fromkeys(r["scene"] for r in run.rows11):
        rs = [r for r in run.rows11 if r["scene"] == lb]
        out += [f"#### {lb}", ""] + C.error_tables(rs, run.floors, ("MC uniform", "OMIS uniform+tree"))[0] + [""]

    out += ["### Fig. 12: adaptive tree splitting against MCV at equal spp", "",
            f"`_common.compare` at {spp12} spp, {reps} keys; time: the median render (compilation apart). split "
            "T/K: `TreeSplit(threshold=T, max_cut=K)`, each shading point drawing one light per node of its cut "
            "(the lights drawn below) and evaluating K light samples and shadow rays.", ""]
    if run.rows12:
        scenes = {r["scene"] for r in run.rows12}
        names = [n for n in dict.fromkeys(r["name"] for r in run.rows12)   # the baselines: rows every scene has
                 if scenes == {r["scene"] for r in run.rows12 if r["name"] == n}]
        base = [n for n in ("split 0.02/16", "MCV") if n in names] or names
        out += C.error_tables(run.rows12, run.floors, tuple((base * 2)[:2]))[0] + [
            "", "Lights drawn per shading point:", ""] + C.markdown_table(
            ["scene", "estimator", "lights drawn (mean)", "light samples and shadow rays evaluated"], run.drawn,
            "llrr") + [""]
    out += verdict_lines(run.verdicts, ("fig12",))
    return out


def write_outputs(run: Run, report: list[str]) -> None:
    """OUT/report.md, OUT/verdicts.json and OUT/index.html (the scenes' viewers and the report)."""
    out = run.out_dir
    (out / "report.md").write_text("\n".join(report).rstrip() + "\n")
    (out / "verdicts.json").write_text(json.dumps(
        [dict(v, figure=STATEMENTS[v["key"]][0], paper=STATEMENTS[v["key"]][1]) for v in run.verdicts], indent=1))
    title = html.escape(SECTION[3:])
    viewers = "".join(f'<li><a href="{s}/index.html">{html.escape(lb)}</a></li>' for lb, (s, _) in run.links.items())
    (out / "index.html").write_text(
        f"<!doctype html><meta charset='utf-8'><title>{title}</title><h1>{title}</h1><p>The scenes' viewers "
        f"(equal time, the largest budget):</p><ul>{viewers}</ul><pre>{html.escape(chr(10).join(report))}</pre>\n")
    print(f"report: {out / 'report.md'} · viewers: {out / 'index.html'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scene specs (default: {', '.join(C.scene_label(s) for s in SCENES)}; "
                    f"--quick: {QUICK_SCENE})")
    ap.add_argument("--quick", action="store_true", help=f"smoke run: {QUICK_SCENE} at 8x8, budgets 0.05 and 0.1 s, "
                    "2 seeds, few spp, a 256-spp reference, fast compilation; nothing written into RESULTS.md")
    ap.add_argument("--out", default=None, help="the report's folder (default: _common.CACHE/paper, or paper-quick)")
    ap.add_argument("--resolution", default="32x32", help="WxH (default 32x32)")
    ap.add_argument("--budgets", default="1,2,4,8", help="Figs. 1/6/7 and 8: time budgets in s; the largest is the "
                    "equal-time figure (default 1,2,4,8)")
    ap.add_argument("--reps", type=int, default=3, help="seeds per estimator and budget or spp (default 3)")
    ap.add_argument("--fig10-spp-per-light", type=int, default=24, help="Fig. 10: spp per light (default 24, the "
                    "paper's samples per light per technique)")
    ap.add_argument("--fig12-spp", type=int, default=64, help="Fig. 12: equal spp (default 64)")
    ap.add_argument("--ref-spp", type=int, default=8192, help="reference spp (default 8192)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    q = args.quick
    if q:
        fast_compile()
    run = Run(args, res=(8, 8) if q else tuple(int(v) for v in args.resolution.split("x")),
              budgets=[0.05, 0.1] if q else jcompare.parse_budgets(args.budgets), reps=2 if q else args.reps,
              per_light=2 if q else args.fig10_spp_per_light, spp12=8 if q else args.fig12_spp,
              ref_spp=256 if q else args.ref_spp, write=args.write if args.write is not None else not q,
              out_dir=Path(args.out) if args.out else C.CACHE / ("paper-quick" if q else "paper"))
    jcompare.check_out_dir(run.out_dir)

    head = C.header([f"- tracer={args.tracer} · {run.res[0]}x{run.res[1]} · every estimator's default mis='auto' "
                     "(MIS power on glossy scenes; OptimalMIS and the Fig. 10 rows always one light and one BSDF "
                     f"sample) · equal time: budgets {', '.join(f'{b:g}' for b in run.budgets)} s, {run.reps} seeds "
                     f"each (`jaxmcv.compare`) · Fig. 10: {run.per_light} spp per light · Fig. 12: {run.spp12} spp, "
                     f"{run.reps} keys · references `_common.reference_estimator`, {run.ref_spp} spp in two halves, "
                     f"key({args.seed}) · output {run.out_dir}"])
    print("\n".join(head), flush=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedWarning)   # the CVs fitted are in Table 1
        for spec in args.scenes or ([QUICK_SCENE] if q else SCENES):
            C.release()
            measure(run, spec)
    run.verdicts += spp_verdicts(run.rows10, run.floors, {
        "fig10omis": [("OMIS per light uniform", "MC balance uniform"), ("OMIS light+bsdf", "MC balance power")],
        "fig10": [("MCV per light balance", "OMIS per light uniform")]})
    run.verdicts += spp_verdicts(run.rows12, run.floors,
                                 {"fig12": [("MCV", n) for n in TS.ESTIMATORS if n.startswith("split")]})

    if run.write:
        PF.FIGURES.mkdir(parents=True, exist_ok=True)
        for s, _ in run.links.values():
            shutil.copyfile(run.out_dir / s / "convergence.png", PF.FIGURES / f"paper_fig8_{s}.png")
    C.finish("paper.py", argv, SECTION, head, body(run, report=False), run.t_start, run.write)
    write_outputs(run, [f"# {SECTION[3:]}", "", f"Command: `{C.command('paper.py', argv)}`", ""] + head + [""]
                  + body(run, report=True))


if __name__ == "__main__":
    main()
