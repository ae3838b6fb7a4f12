"""The paper's Fig. 2 and Fig. 8 (Xu & Wang 2025), reproduced with jaxmcv.

Fig. 2 (error ratio against the number of lights): `lit-plane:lights=N`, a diffuse plane under N
small lights of equal area and radiance, none in view, for N = 1, 2, 4, ..., 1024, at 1024 spp.
Every estimator's relMSE (its mean over `--keys` keys, the reference's noise floor taken off) is
divided by plain MC's at the same spp and keys. The baseline is MC with *uniform* light selection
(`MC(light_sampler="uniform")`; with equal lights power selection is the same distribution), the
selection RMC uses too. Estimators, all through `jaxmcv.sweep` (one compiled program per estimator
and N, over the keys):

- RMC O1, RMC O3: Salaün et al. (least squares, the 2-D basis of their paper), uniform selection;
- MCV per light: the paper's setting for this scene ("one control variate per light without
  Lightcuts"): `MCV(order=1, per_light_max=1024)`, jaxmcv's defaults otherwise (stratified
  allocation over the lights, SGD from the running mean);
- MCV O0 per light: the same at order 0 (each light's plain mean: the stratification over the
  lights without any CV), which splits MCV's gain into its two sources;
- MCV default: `MCV().prepare(scene)`, per light up to 8 lights and light-tree clusters above.

The reference is MC tree with the progressive stratified sampler, two independent halves (keys
fold_in(key(seed), 0 | 1)), cached under `_common.CACHE`; the floor is relMSE(half A, half B) / 4,
which `jaxmcv.sweep` takes off every relMSE. The table also gives the variance over keys (the
sweep's emp_relvar), an error measure that needs no reference, as a check on the ratios.

Fig. 8 (equal-time convergence): `jaxmcv.compare.compare` with MC tree, RMC O1 (tree selection,
least squares: the CV is its only difference from MC tree) and MCV (defaults, prepared), light
sampling only as in the paper, on cornell-box:lights=1494 and, where the shared scenes are
present, staircase2 (`_common.STAIRCASE`; skipped with a message otherwise), relMSE against
seconds spent (compilation excluded), log-log. References as `_common.reference_estimator` (MC
tree, with MIS on staircase2, whose light-only renders are heavy-tailed), two halves, cached.
compare's own output folder (tables, images, the HTML viewer) goes to the cache, not the repository.

Resolution: 16x16 for Fig. 2 and 32x32 for Fig. 8 by default, small because the run is mostly
compilation (one program per estimator and light count) and must stay short on 2 CPU cores; the
section in RESULTS.md records how long it took.

    python benchmarks/paper_figures.py            # the run in RESULTS.md, figures in benchmarks/figures/
    python benchmarks/paper_figures.py --quick    # smoke run: tiny images, few lights, nothing written
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv import compare as jcompare  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402
from jaxmcv.metrics import relmse  # noqa: E402

SECTION = "## Paper figures: Fig. 2 and Fig. 8 (benchmarks/paper_figures.py)"
FIGURES = C.HERE / "figures"
BASELINE = "MC uniform"
FIG2 = {  # label -> estimator factory(scene); None: the same as another row at this N (skipped)
    "MC uniform": lambda sc: jaxmcv.MC(light_sampler="uniform", sampler="independent"),
    # the paper's comparator: Salaün et al.'s same-sample fit (RMC's default is cross-fitted, issue 30)
    "RMC O1": lambda sc: jaxmcv.RMC(order=1, solver="ls", light_sampler="uniform", cross_fit=False, sampler="independent"),
    "RMC O3": lambda sc: jaxmcv.RMC(order=3, solver="ls", light_sampler="uniform", cross_fit=False, sampler="independent"),
    "MCV per light": lambda sc: jaxmcv.MCV(order=1, per_light_max=max(sc.num_lights, 8), sampler="independent"),
    "MCV O0 per light": lambda sc: jaxmcv.MCV(order=0, per_light_max=max(sc.num_lights, 8), sampler="independent"),
    "MCV default": lambda sc: None if jaxmcv.MCV(sampler="independent").per_light(sc) else jaxmcv.MCV(sampler="independent").prepare(sc),
}
FIG8 = {
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", sampler="independent"),
    "RMC O1": lambda: jaxmcv.RMC(order=1, solver="ls", light_sampler="tree", cross_fit=False, sampler="independent"),
    "MCV": lambda: jaxmcv.MCV(sampler="independent"),
}
COLOURS = {"MC uniform": "0.4", "RMC O1": "tab:orange", "RMC O3": "tab:red", "MCV per light": "tab:blue",
           "MCV O0 per light": "tab:cyan", "MCV default": "tab:green", "MC tree": "0.4", "MCV": "tab:blue"}


# --------------------------------------------------------------------------------------------
# references: two independent halves, cached


def halves(name: str, scene, estimator, spp: int, seed: int, pass_spp: int = 256, progress: bool = False):
    """Two independent renders of spp / 2 each (keys fold_in(key(seed), 0 | 1)), from the cache or
    rendered now: (a, b, variance_a, variance_b, seconds, cached)."""
    from jaxmcv.progressive import Passes, render_passes

    W, H = scene.resolution
    path = C.CACHE / f"paper-{C._slug(name)}-{W}x{H}-{spp}spp-seed{seed}-{scene.tracer}.npz"
    src = C.source_hash()
    if path.exists():
        with np.load(path) as z:
            if str(z["source"]) == src and str(z["estimator"]) == repr(estimator):
                return z["a"], z["b"], z["va"], z["vb"], float(z["seconds"]), True
    t0 = time.perf_counter()
    half = spp // 2
    size = min(half, pass_spp)
    prog = Passes(scene, estimator, pass_spp=estimator.stream_block * -(-size // estimator.stream_block))
    reps = [render_passes(scene, estimator, key=jax.random.fold_in(jax.random.key(seed), h), spp=half,
                          pass_spp=prog.pass_spp, progress=progress, programs=prog) for h in range(2)]
    seconds = time.perf_counter() - t0
    a, b = (np.asarray(r.rgb, np.float32) for r in reps)
    va, vb = (np.asarray(r.variance, np.float32) for r in reps)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise SystemExit(f"{name}: the reference has non-finite pixels")
    C.CACHE.mkdir(parents=True, exist_ok=True)
    from jaxmcv import io

    with io.atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, a=a, b=b, va=va, vb=vb, seconds=seconds, source=src, estimator=repr(estimator))
    return a, b, va, vb, seconds, False


# --------------------------------------------------------------------------------------------
# Fig. 2


def fig2(args, res: int, lights: list[int], spp: int, keys: int, ref_spp: int, labels: list[str]):
    """Rows {N, label, relmse, relmse_se, emp_relvar, fitted, ms_per_spp, compile_s} and notes."""
    rows, notes = [], []
    ks = jax.random.split(jax.random.key(args.seed + 1), keys)
    ref_est = jaxmcv.MC(light_sampler="tree", sampler="stratified")
    for N in lights:
        C.release()
        scene = jaxmcv.load_scene(f"lit-plane:lights={N}", resolution=(res, res), tracer=args.tracer)
        a, b, _, _, secs, cached = halves(f"lit-plane-lights{N}", scene, ref_est, ref_spp, args.seed)
        floor = float(relmse(a, b)) / 4
        notes.append(f"N={N}: reference {'cached' if cached else 'rendered'} ({secs:.0f} s), floor {floor:.1e}")
        print(f"lit-plane:lights={N}: {notes[-1]}", flush=True)
        for label in labels:
            est = FIG2[label](scene)
            if est is None:
                continue
            same = [r for r in rows if r["N"] == N and r["label"] == "MCV per light"]
            if label == "MCV O0 per light" and same and same[0]["fitted"] == 0:
                # No order-1 CV was fitted: MCV per light is each light's plain mean, which is what
                # order 0 computes too (the same estimate): not rendered again.
                rows.append({**same[0], "label": label, "same_as": "MCV per light"})
                print(f"  {label:17s} = MCV per light (no CV fitted at {spp} spp)", flush=True)
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UnfittedWarning)  # the fitted share is in the table
                t = jaxmcv.sweep(scene, est, spp=spp, keys=ks, reference=(a, b), progress=False)
            r = t.rows[0]
            rows.append(dict(N=N, label=label, relmse=r.relmse, relmse_se=r.relmse_se, emp_relvar=r.emp_relvar,
                             fitted=r.fitted, ms_per_spp=r.ms_per_spp, compile_s=r.compile_s, floor=floor))
            print(f"  {label:17s} relMSE {C.pm(r.relmse, r.relmse_se)}  var over keys {C.e3(r.emp_relvar)}  "
                  f"fitted {r.fitted:.2f}  {r.ms_per_spp:.3f} ms/spp  (compile {r.compile_s:.1f} s)", flush=True)
    by = {(r["N"], r["label"]): r for r in rows}
    for r in rows:
        b = by[r["N"], BASELINE]
        x, xb = r["relmse"], b["relmse"]
        ok = x > 0 and xb > 0 and r["relmse"] > r["floor"] and b["relmse"] > b["floor"]
        r["ratio"] = x / xb if ok else math.nan
        rel = math.sqrt((r["relmse_se"] / x) ** 2 + (b["relmse_se"] / xb) ** 2) if ok else math.nan
        r["ratio_se"] = 0.0 if r is b else r["ratio"] * rel
        r["var_ratio"] = r["emp_relvar"] / b["emp_relvar"]
    return rows, notes


def plot_fig2(rows, labels, res: int, spp: int, path: Path) -> None:
    fig = jcompare._figure()
    ax = fig.add_subplot()
    for label in labels:
        if label == BASELINE:
            continue
        pts = [r for r in rows if r["label"] == label and math.isfinite(r["ratio"])]
        if not pts:
            continue
        ax.errorbar([r["N"] for r in pts], [r["ratio"] for r in pts], yerr=[r["ratio_se"] for r in pts],
                    marker="o", ms=4, capsize=3, label=label, color=COLOURS.get(label),
                    ls="--" if "O0" in label else "-")
    ax.axhline(1.0, color="0.4", ls=":", lw=1, label=f"{BASELINE} (= 1)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("number of lights N (lit-plane:lights=N)")
    ax.set_ylabel(f"relMSE / relMSE of {BASELINE}, equal spp")
    ax.set_title(f"Fig. 2: error ratio vs number of lights, {spp} spp, {res}x{res}", fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8)
    path.write_bytes(jcompare._png_bytes(fig))


# --------------------------------------------------------------------------------------------
# Fig. 8


def fig8_reference(spec, scene, spp: int, seed: int):
    est, label = C.reference_estimator(spec)
    a, b, va, vb, secs, cached = halves(C.scene_label(spec) + "-" + label, scene, est, spp, seed, pass_spp=64)
    ref = jcompare.Reference.from_halves(a, b, spp=spp, variances=(va, vb), reused=cached,
                                         seconds=0.0 if cached else secs)
    return ref, label


def fig8(args, spec, res: int, budgets: list[float], reps: int, ref_spp: int, write: bool):
    C.release()
    scene = C.load(spec, (res, res), args.tracer)
    if scene is None:
        return None
    ref, ref_label = fig8_reference(spec, scene, ref_spp, args.seed)
    print(f"{C.scene_label(spec)}: reference {ref_label}, {ref.spp} spp "
          f"({'cached' if ref.reused else f'rendered in {ref.seconds:.0f} s'}), floor {ref.noise_floor:.2e}", flush=True)
    ests = {label: f() for label, f in FIG8.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfittedWarning)
        result = jcompare.compare(scene, ests, budgets=budgets, reps=reps, seed=args.seed, reference=ref,
                                  baseline="MC tree", progress=False)
    result.scene = C.scene_label(spec) if "/" in str(spec) else str(spec)
    if write:
        jcompare.write(result, C.CACHE / f"paper-fig8-{C._slug(C.scene_label(spec))}-{res}x{res}")
    print(result.table(), flush=True)
    return result, ref_label


def fig8_table(result) -> list[str]:
    cells = []
    for s in sorted(result.summary, key=lambda s: (s["budget"], result.labels.index(s["label"]))):
        ratio = s["efficiency_ratio"]
        cells.append([f"{s['budget']:g} s", s["label"], f"{s['spp']:.0f}", f"{s['seconds']:.2f}",
                      C.pm(s["relmse_mean"], s["relmse_se"]), C.e3(s["relmse_median"]), C.e3(s["relmse_minus_floor"]),
                      C.ratio(ratio) + (f" ± {s['efficiency_ratio_se']:.2g}" if math.isfinite(ratio)
                                        and s["label"] != result.baseline else "")])
    return C.markdown_table(["budget", "estimator", "spp (median)", "seconds spent", "relMSE (mean ± s.e.)",
                             "median", "mean − floor", f"vs {result.baseline} at equal time"], cells, "llrrrrrr")


def _span(values) -> str:
    v = [x for x in values if math.isfinite(x)]
    return f"{min(v):.3g}–{max(v):.3g}" if v else "—"


def fig2_findings(rows, lights) -> list[str]:
    """The paper's Fig. 2 findings, each set against the measured ratios (generated from the rows)."""
    by = {(r["N"], r["label"]): r for r in rows}
    out = []

    def series(label):
        return [(N, by[N, label]) for N in lights if (N, label) in by]

    for label in ("RMC O1", "RMC O3"):
        s = series(label)
        if not s:
            continue
        best = min(s, key=lambda t: t[1]["ratio"] if math.isfinite(t[1]["ratio"]) else math.inf)
        many = [r for N, r in s if N >= 128]
        at_one = [r for r in many if math.isfinite(r["ratio"]) and abs(r["ratio"] - 1) <= 2 * max(r["ratio_se"], 1e-9)]
        out.append(f"- {label}: the paper has RMC well below MC with few lights and converging to MC as N grows. "
                   f"Measured: its lowest ratio is {best[1]['ratio']:.3g} (N = {best[0]}); for N ≥ 128 the ratio "
                   f"is {_span([r['ratio'] for r in many])}, within 2 s.e. of 1 at {len(at_one)} of {len(many)} N.")
    mcv, o0 = series("MCV per light"), dict(series("MCV O0 per light"))
    if mcv:
        first, last = mcv[0], mcv[-1]
        rmc = {N: r for N, r in series("RMC O3")}
        below = sum(1 for N, r in mcv if N in rmc and r["ratio"] < rmc[N]["ratio"])
        out.append(f"- MCV per light: the paper has it consistently well below MC (one CV per light, order 1). "
                   f"Measured: {first[1]['ratio']:.3g} at N = {first[0]}, {last[1]['ratio']:.3g} at N = {last[0]} "
                   f"({_span([r['ratio'] for N, r in mcv if N >= 16])} for N ≥ 16); below RMC O3 at {below} of "
                   f"{len(mcv)} N.")
        split = [(N, o0[N]["ratio"] / r["ratio"]) for N, r in mcv if N in o0 and "same_as" not in o0[N]]
        none = [N for N, r in mcv if r["fitted"] == 0]
        if split:
            out.append(f"- Where MCV's gain comes from: order 0 (each light's plain mean, stratified over the lights, no "
                       f"CV) has the ratio {_span([o0[N]['ratio'] for N, _ in split])} where it was rendered; the order-1 "
                       f"CVs lower the error by a further {_span([x for _, x in split])}× (N = {split[0][0]}–{split[-1][0]})"
                       + (f", and by nothing for N ≥ {none[0]}, where 1024 spp leave fewer than the 12 samples per light "
                          f"a fit needs (no CV fitted)." if none else "."))
    dflt = series("MCV default")
    if dflt:
        out.append(f"- MCV default (light-tree clusters above 8 lights): ratio {_span([r['ratio'] for _, r in dflt])} "
                   f"for N = {dflt[0][0]}–{dflt[-1][0]}.")
    return out


def fig8_findings(result) -> list[str]:
    by = {(s["label"], s["budget"]): s for s in result.summary}
    out = []
    for label in result.labels:
        if label == result.baseline:
            continue
        r = [by[label, b]["efficiency_ratio"] for b in result.budgets]
        se = [by[label, b]["efficiency_ratio_se"] for b in result.budgets]
        above = sum(1 for x, e in zip(r, se) if math.isfinite(x) and x - 2 * e > 1)
        below = sum(1 for x, e in zip(r, se) if math.isfinite(x) and x + 2 * e < 1)
        out.append(f"{label} vs {result.baseline} at equal time: {', '.join(C.ratio(x) for x in r)} at "
                   f"{', '.join(f'{b:g}' for b in result.budgets)} s (more than 2 s.e. above 1 at {above}, below at "
                   f"{below} of {len(r)} budgets)")
    return out


# --------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 8x8 Fig. 2 with N = 1, 16, 256 at 256 spp, "
                    "16x16 Fig. 8 with two short budgets; nothing written")
    ap.add_argument("--fig2-resolution", type=int, default=16, help="Fig. 2 width = height (default 16)")
    ap.add_argument("--fig8-resolution", type=int, default=32, help="Fig. 8 width = height (default 32)")
    ap.add_argument("--max-lights", type=int, default=1024, help="Fig. 2: N = 1, 2, 4, ... up to this (default 1024)")
    ap.add_argument("--spp", type=int, default=1024, help="Fig. 2 samples per pixel (default 1024, the paper's)")
    ap.add_argument("--keys", type=int, default=None, help="Fig. 2 renders per estimator and N (default 4)")
    ap.add_argument("--fig2-ref-spp", type=int, default=None, help="Fig. 2 reference spp (default 8192)")
    ap.add_argument("--estimators", default=",".join(FIG2), help="Fig. 2 estimators, comma list (MC uniform is "
                    "always included: the baseline)")
    ap.add_argument("--budgets", default=None, help="Fig. 8 time budgets in seconds (default 0.25,0.5,1,2,4)")
    ap.add_argument("--reps", type=int, default=None, help="Fig. 8 renders per estimator and budget (default 3)")
    ap.add_argument("--fig8-ref-spp", type=int, default=None, help="Fig. 8 reference spp (default 16384)")
    ap.add_argument("--scenes", default=f"cornell-box:lights=1494,{C.STAIRCASE}", help="Fig. 8 scenes")
    ap.add_argument("--skip", choices=("fig2", "fig8"), default=None, help="run only the other figure")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    q = args.quick
    write = args.write if args.write is not None else not q
    r2, r8 = (8, 16) if q else (args.fig2_resolution, args.fig8_resolution)
    lights = [1, 16, 256] if q else [2**k for k in range(int(math.log2(args.max_lights)) + 1)]
    spp = 256 if q else args.spp
    keys = args.keys or (2 if q else 4)
    ref2 = args.fig2_ref_spp or (2048 if q else 8192)
    budgets = jcompare.parse_budgets(args.budgets) if args.budgets else ([0.25, 0.5] if q else [0.25, 0.5, 1, 2, 4])
    reps = args.reps or (2 if q else 3)
    ref8 = args.fig8_ref_spp or (512 if q else 16384)
    labels = [BASELINE] + [x.strip() for x in args.estimators.split(",") if x.strip() and x.strip() != BASELINE]
    for x in labels:
        if x not in FIG2:
            raise SystemExit(f"--estimators: unknown {x!r}; choose from {', '.join(FIG2)}")
    head = C.header([f"- tracer={args.tracer} · light sampling only (no MIS) · Fig. 2 at {r2}x{r2}, Fig. 8 at "
                     f"{r8}x{r8}"])
    print("\n".join(head), flush=True)
    if write:
        FIGURES.mkdir(parents=True, exist_ok=True)
    out = []

    if args.skip != "fig2":
        t0 = time.perf_counter()
        rows, notes = fig2(args, r2, lights, spp, keys, ref2, labels)
        f2_s = time.perf_counter() - t0
        png = FIGURES / "fig2_error_ratio.png"
        if write:
            plot_fig2(rows, labels, r2, spp, png)
        by = {(r["N"], r["label"]): r for r in rows}
        cols = [x for x in labels if x != BASELINE]
        cells = []
        for N in lights:
            b = by[N, BASELINE]
            line = [str(N), C.pm(b["relmse"], b["relmse_se"])]
            for x in cols:
                r = by.get((N, x))
                line.append("(= per light)" if r is None else "= MCV per light (no CV fitted)" if "same_as" in r else
                            f"{r['ratio']:.3g} ± {r['ratio_se']:.2g} ({r['var_ratio']:.3g}; fitted {r['fitted']:.2f})"
                            if math.isfinite(r["ratio"]) else f"— (floor) ({r['var_ratio']:.3g})")
            cells.append(line)
        cost = []
        for x in labels:
            pts = [r for r in rows if r["label"] == x]
            cost.append([x, f"{np.median([r['ms_per_spp'] for r in pts]):.3f}",
                         f"{np.median([r['compile_s'] for r in pts]):.1f}"])
        out += ["### Fig. 2: error ratio against the number of lights", "",
                f"`lit-plane:lights=N` at {r2}x{r2}, {spp} spp, {keys} keys per estimator and N (the same keys for "
                f"all), `jaxmcv.sweep`. Each cell: relMSE ÷ {BASELINE}'s relMSE at equal spp (means over the keys, "
                "the reference's floor taken off both) ± first-order standard error; in brackets the same ratio of "
                "the variances over keys (no reference involved) and the share of the clusters whose CV was fitted "
                "(MCV: a cluster's fit needs 3 × K samples, K = 4 coefficients at order 1). Below 1: better than "
                f"MC. Reference: MC tree with the progressive stratified sampler, {ref2} spp in two halves "
                f"(floors {min(r['floor'] for r in rows):.1e} .. {max(r['floor'] for r in rows):.1e}). Fig. 2 took "
                f"{f2_s:.0f} s.", ""]
        if write:
            out += [f"![Fig. 2: error ratio vs number of lights](figures/{png.name})", ""]
        out += C.markdown_table(["N", f"{BASELINE} relMSE"] + [f"{x} ÷ MC" for x in cols], cells) + [""]
        out += ["Cost (median over N): ms per spp of one render inside the sweep's batch, and compile seconds:", ""]
        out += C.markdown_table(["estimator", "ms / spp", "compile (s)"], cost) + [""]
        out += ["References: " + "; ".join(notes) + ".", ""]
        out += ["Against the paper's Fig. 2 (its text; its plotted values are not in the text we have):", ""]
        out += fig2_findings(rows, lights) + [""]

    if args.skip != "fig8":
        for spec in args.scenes.split(","):
            got = fig8(args, spec, r8, budgets, reps, ref8, write)
            label = C.scene_label(spec)
            if got is None:
                out += [f"### Fig. 8: {label}", "", f"Skipped: {spec} is not there.", ""]
                continue
            result, ref_label = got
            png = FIGURES / f"fig8_{C._slug(label)}.png"
            if write:
                png.write_bytes(jcompare.plot_convergence(result))
            ref = result.reference
            out += [f"### Fig. 8: {label} ({result.lights} lights)", "",
                    f"`jaxmcv.compare.compare` at {r8}x{r8}, budgets {', '.join(f'{b:g}' for b in budgets)} s, "
                    f"{reps} renders each (rotating order, compilation off the clock, passes of {result.pass_spp} spp). "
                    f"Reference: {ref_label}, {ref.spp} spp in two halves, noise floor {ref.noise_floor:.2e} "
                    f"(half-split; {ref.noise_floor_variance:.2e} from its variance). RMC O1 uses tree selection, so "
                    "its CV is its only difference from MC tree. Ratio: efficiency against MC tree at equal time, "
                    "(relMSE_MC − floor) s_MC / ((relMSE − floor) s), > 1 better; '— (floor)' within twice the floor.",
                    ""]
            if write:
                out += [f"![Fig. 8: {label}](figures/{png.name})", ""]
            out += fig8_table(result) + [""]
            out += ["Against the paper's Fig. 8 (MCV converges faster than MC and RMC on every scene): "
                    + "; ".join(fig8_findings(result)) + ".", ""]
    C.finish("paper_figures.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
