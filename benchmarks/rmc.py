"""Regression MC (Salaün et al. 2022) against plain MC: relMSE at equal spp and equal time, and bias.

Question (issue 5 "Measured"): does one polynomial control variate per pixel (`jaxmcv.RMC`) lower
the error of MC, and by how much, with few lights and with many? The paper (Xu & Wang 2025, Fig. 2
and §6.1) reports that RMC helps with few lights and falls to MC's level or below with many.

1. Error: on veach-mis (5 sphere lights, 48x32), cornell-box (the classic quad = 2 lights, 48x48)
   and cornell-box:lights=1494 (48x48), the estimators
     MC power · MC tree · RMC O1 ls · RMC O3 ls · RMC O1 sgd (lr 0.01, one pass, batch 1)
   (RMC: Salaün's 2-D basis over (light-choice u, light u), alpha = 1, power light selection, the
   same samples and integrand as MC power; light sampling only, no MIS), and, beyond the paper,
   RMC O1 ls over all five dimensions of u (jitter and both light coordinates). relMSE (the
   paper's metric) against a high-spp reference (MC tree, independent samples, cached by
   benchmarks/_common.py; on veach-mis with MIS of BSDF sampling too: light sampling alone is
   heavy-tailed on its glossy plates), at equal spp and at equal time, measured as in
   benchmarks/light_tree.py (`_common.compare`):
   compiled ahead of time, warmed up, checked finite, renders interleaved in rotating order,
   relMSE mean ± s.e. and median, median time; equal time = `render_passes(seconds=T)` in passes
   of the spp level (RMC fits per pass). Gains are ratios of relMSE after the reference's noise
   floor is taken off.
2. Bias: RMC fits and evaluates on the same samples, which biases it. On veach-mis and
   cornell-box at 16x16 and 16 spp, one compiled render per estimator is called with 256 keys;
   the mean of the 256 images minus a 32768-spp reference, in standard errors
   SE² = Var_keys / 256 + Var_ref: per channel for the image mean, and per pixel and channel (the
   share beyond 3 SE; 0.27% if unbiased and normal). MC power is the control: it is unbiased, so
   its figures show what noise alone gives. And paired: the same keys give RMC the samples of
   MC power, so mean_k(RMC_k − MC_k) measures RMC's bias with MC's noise cancelled.

3. Optional (--only ...,fig2): the paper's Fig. 2 analogue, relMSE_RMC / relMSE_MC on
   lit-plane:lights=N for N = 1, 16, 256 at 1024 spp (16x16).

    python benchmarks/rmc.py                           # the default run: parts 1 and 2
    python benchmarks/rmc.py --only error,bias,fig2    # the run in RESULTS.md: all three
    python benchmarks/rmc.py --quick                   # smoke run: 16x16, small references, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv._rendering import compile_render  # noqa: E402

SECTION = "## Regression MC (benchmarks/rmc.py)"
SCENES = {"veach-mis": (48, 32), "cornell-box": (48, 48), "cornell-box:lights=1494": (48, 48)}
BIAS_SCENES = ("veach-mis", "cornell-box")
ESTIMATORS = {
    "MC power": lambda: jaxmcv.MC(light_sampler="power", sampler="independent"),
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", sampler="independent"),
    "RMC O1 ls": lambda: jaxmcv.RMC(order=1, solver="ls", sampler="independent"),
    "RMC O3 ls": lambda: jaxmcv.RMC(order=3, solver="ls", sampler="independent"),
    "RMC O1 sgd": lambda: jaxmcv.RMC(order=1, solver="sgd", lr=0.01, passes=1, sampler="independent"),
    # not in the paper: the same O1 fit over all five dimensions of u (jitter too), to show what the
    # 2-D basis leaves out
    "RMC O1 ls 5-D": lambda: jaxmcv.RMC(order=1, solver="ls", basis_dims="full", sampler="independent"),
}
BIAS_ESTIMATORS = ("MC power", "RMC O1 ls", "RMC O3 ls")


# --------------------------------------------------------------------------------------------
# bias


def _z_stats(diff, var_mean):
    """diff (H, W, 3): a mean minus what it should be; var_mean: its variance. -> (z, live mask)."""
    se = np.sqrt(var_mean)
    live = se > 0
    return np.where(live, diff / np.where(live, se, 1.0), 0.0), live


def bias_scene(spec, args):
    """Mean over `args.keys` renders minus the reference, in standard errors: rows for the table.

    Also the paired test: the same keys give RMC and MC power the same samples, and MC power is
    unbiased, so mean_k(RMC_k − MC_k) estimates RMC's bias with MC's noise cancelled.
    """
    res = (args.bias_res, args.bias_res)
    scene = C.load(spec, res, args.tracer)
    label = C.scene_label(spec)
    ref = C.reference(spec, scene, args.bias_ref_spp, args.seed, reuse_stale=args.reuse_stale_reference,
                      progress=not args.quick)
    refs = [ref.describe(f"bias, {label} at {res[0]}x{res[1]}")]
    print(refs[-1], flush=True)
    truth = ref.rgb.astype(np.float64)
    K = args.keys
    key = jax.random.key(args.seed + 7)
    images, rows = {}, []
    for name in BIAS_ESTIMATORS:
        run, cs = compile_render(scene, ESTIMATORS[name](), spp=args.bias_spp)
        t0 = time.perf_counter()
        imgs = np.stack([np.asarray(run(jax.random.fold_in(key, k)).rgb, np.float64) for k in range(K)])
        seconds = time.perf_counter() - t0
        if not np.all(np.isfinite(imgs)):
            raise SystemExit(f"bias, {label}: {name} gave non-finite pixels")
        images[name] = imgs
        mean = imgs.mean(0)
        # against the reference
        z, live = _z_stats(mean - truth, imgs.var(0, ddof=1) / K + ref.variance)
        m = imgs.reshape(K, -1, 3).mean(1)  # (K, 3) image means
        n_pix = truth.shape[0] * truth.shape[1]
        t_mean = truth.reshape(-1, 3).mean(0)
        b = m.mean(0) - t_mean
        b_z = b / np.sqrt(m.var(0, ddof=1) / K + ref.variance.reshape(-1, 3).sum(0) / n_pix**2)
        row = dict(scene=label, name=name, z=b_z, rel=b / t_mean, sd1=np.sqrt(m.var(0, ddof=1)) / t_mean,
                   beyond=float(np.mean(np.abs(z[live]) > 3)), zmax=float(np.abs(z[live]).max()),
                   live=int(live.sum()), total=int(live.size), relmse1=float(np.mean([C.error(x, ref) for x in imgs])),
                   relmse_mean=C.error(mean, ref), seconds=seconds, compile=cs)
        # paired with MC power (same keys, same samples)
        if name != "MC power":
            d = imgs - images["MC power"]
            zp, livep = _z_stats(d.mean(0), d.var(0, ddof=1) / K)
            dm = d.reshape(K, -1, 3).mean(1)
            row.update(pz=dm.mean(0) / np.sqrt(dm.var(0, ddof=1) / K), prel=dm.mean(0) / t_mean,
                       pbeyond=float(np.mean(np.abs(zp[livep]) > 3)), plive=int(livep.sum()))
        rows.append(row)
        print(f"  bias {label:12s} {name:10s} image mean − ref: {', '.join(f'{x:+.2f}' for x in b_z)} SE "
              f"({', '.join(f'{x:+.3%}' for x in row['rel'])}); beyond 3 SE {row['beyond']:.2%} of {row['live']} "
              f"pixel-channels, max |z| {row['zmax']:.1f}"
              + (f"; paired with MC power: {', '.join(f'{x:+.2f}' for x in row['pz'])} SE "
                 f"({', '.join(f'{x:+.3%}' for x in row['prel'])}), beyond 3 SE {row['pbeyond']:.2%}"
                 if "pz" in row else "") + f"; {K} renders in {seconds:.1f} s", flush=True)
    return rows, refs


def bias_table(rows) -> list[str]:
    trip = lambda v, f: " / ".join(f.format(x) for x in v)  # noqa: E731
    out = []
    for r in rows:
        paired = [trip(r["pz"], "{:+.2f}"), trip(r["prel"], "{:+.2%}"), f"{r['pbeyond']:.2%}"] if "pz" in r else \
            ["—", "—", "—"]
        out.append([r["scene"], r["name"], trip(r["z"], "{:+.2f}"), trip(r["rel"], "{:+.2%}"), trip(r["sd1"], "{:.2%}"),
                    f"{r['beyond']:.2%}", f"{r['zmax']:.1f}", f"{r['live']}/{r['total']}"] + paired +
                   [C.e3(r["relmse1"]), C.e3(r["relmse_mean"])])
    return C.markdown_table(["scene", "estimator", "image mean − ref, R / G / B (SE)", "same, relative",
                             "one render's image-mean s.d., relative", "pixel-channels beyond 3 SE", "max \\|z\\|",
                             "pixel-channels with an SE", "paired: mean − MC power (SE)", "paired, relative",
                             "paired: pixel-channels beyond 3 SE", "relMSE of one render", "relMSE of the mean"],
                            out, "llrrrrrrrrrrr")


# --------------------------------------------------------------------------------------------
# Fig. 2 analogue


FIG2_ESTIMATORS = ("MC power", "RMC O1 ls", "RMC O3 ls", "RMC O1 ls 5-D")


def fig2(args) -> list[str]:
    """relMSE of RMC / relMSE of MC power on lit-plane:lights=N (the paper's Fig. 2 scene)."""
    res = (args.fig2_res, args.fig2_res)
    lights = [int(x) for x in args.fig2_lights.split(",")]
    rows, refs = [], []
    for n in lights:
        spec = f"lit-plane:lights={n}"
        scene = C.load(spec, res, args.tracer)
        ref = C.reference(spec, scene, args.fig2_ref_spp, args.seed, reuse_stale=args.reuse_stale_reference,
                          progress=not args.quick)
        refs.append(ref.describe(f"{spec} at {res[0]}x{res[1]}"))
        print(refs[-1], flush=True)
        ests = {name: ESTIMATORS[name]() for name in FIG2_ESTIMATORS}
        got = C.compare(spec, scene, ests, ref, spps=[args.fig2_spp], reps=args.fig2_reps, seconds=0, time_reps=0,
                        seed=args.seed)
        mc = C.above_floor(next(r for r in got if r["name"] == "MC power")["s"].mean, ref.floor)
        row = [n]
        for r in got:
            x = C.above_floor(r["s"].mean, ref.floor)
            if r["name"] == "MC power":
                row.append(C.pm(r["s"].mean, r["s"].se))
            elif x == x and mc == mc:
                row.append(f"{x / mc:.3g}")
            else:  # within 2x the reference's floor: only a bound
                row.append(f"≤ {2 * ref.floor / mc:.2g} (at the reference's floor)" if mc == mc else "— (floor)")
        rows.append(row + [f"{ref.floor / got[0]['s'].mean:.1%}"])
    return [f"`lit-plane:lights=N` (a diffuse square under N equal small lights, no occluders) at {res[0]}x{res[1]}, "
            f"{args.fig2_spp} spp (the paper's budget: 1024), {args.fig2_reps} renders per estimator; the RMC columns "
            "are "
            "relMSE_RMC / relMSE_MC power (the paper's y axis: < 1 is better than MC), floor taken off. RMC O1 ls 5-D "
            "is not in the paper: the same fit over all five dimensions of u (the sub-pixel jitter moves the shading "
            "point, which the 2-D basis cannot see).", ""] + refs + [""] + C.markdown_table(
        ["lights", "MC power relMSE", "RMC O1 ls / MC", "RMC O3 ls / MC", "RMC O1 ls 5-D / MC", "reference noise share "
         "(of MC)"], rows)


# --------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="error,bias", help="comma list of parts: error, bias, fig2 (the paper's "
                    "Fig. 2 analogue on lit-plane; not in the default run)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, small references, 2 rounds, "
                    "32 keys; nothing written")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs (error tables)")
    ap.add_argument("--spp", default="64", help="comma list of spp levels (equal-spp table; the largest is the "
                    "pass size of the equal-time renders)")
    ap.add_argument("--reps", type=int, default=None, help="renders per estimator and spp (default 8)")
    ap.add_argument("--seconds", type=float, default=None, help="equal-time budget per render (default 2; 0: skip)")
    ap.add_argument("--time-reps", type=int, default=None, help="equal-time renders per estimator (default 4)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 8192)")
    ap.add_argument("--keys", type=int, default=None, help="bias: renders (keys) per estimator (default 256)")
    ap.add_argument("--bias-res", type=int, default=16, help="bias: image width = height (default 16)")
    ap.add_argument("--bias-spp", type=int, default=16, help="bias: spp of each render (default 16)")
    ap.add_argument("--bias-ref-spp", type=int, default=None, help="bias: reference spp (default 32768)")
    ap.add_argument("--fig2-lights", default="1,16,256", help="fig2: comma list of light counts")
    ap.add_argument("--fig2-res", type=int, default=16, help="fig2: image width = height (default 16)")
    ap.add_argument("--fig2-spp", type=int, default=1024, help="fig2: spp (default 1024, the paper's)")
    ap.add_argument("--fig2-reps", type=int, default=3, help="fig2: renders per estimator (default 3)")
    ap.add_argument("--fig2-ref-spp", type=int, default=16384, help="fig2: reference spp (default 16384)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    parts = set(args.only.split(","))
    spps = [int(x) for x in args.spp.split(",")]
    args.reps = args.reps or (2 if args.quick else 8)
    args.time_reps = args.time_reps or (2 if args.quick else 4)
    args.seconds = args.seconds if args.seconds is not None else (0.5 if args.quick else 2.0)
    args.ref_spp = args.ref_spp or (256 if args.quick else 8192)
    args.keys = args.keys or (32 if args.quick else 256)
    args.bias_ref_spp = args.bias_ref_spp or (1024 if args.quick else 32768)
    if args.quick:
        spps = [16]
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · light sampling only (no MIS) · references: MC tree, independent "
                     f"(+ MIS with BSDF sampling on {', '.join(C.MIS_REFERENCE)}), key({args.seed}): {args.ref_spp} "
                     f"spp (error), {args.bias_ref_spp} spp (bias)"])
    print("\n".join(head), flush=True)
    out = []
    verdict = []
    if "error" in parts:
        rows, floors, refs = [], {}, []
        for spec, label, scene, free, ref, res in C.scenes_with_references(
                args.scenes.split(","), lambda spec: (16, 16) if args.quick else SCENES.get(spec, (48, 48)),
                args.tracer, args.ref_spp, args.seed, floors=floors, notes=refs,
                reuse_stale=args.reuse_stale_reference, progress=not args.quick):
            ests = {n: f() for n, f in ESTIMATORS.items()}
            rows += C.compare(label, scene, ests, ref, spps=spps, reps=args.reps, seconds=args.seconds,
                              time_reps=args.time_reps, seed=args.seed, free=free, pass_spp=max(spps))
        spp_tab, time_tab = C.error_tables(rows, floors, ("MC power", "MC tree"))
        for r in rows:
            if r["name"].startswith("RMC"):
                base = next(b for b in rows if (b["scene"], b["mode"], b["level"], b["name"]) ==
                            (r["scene"], r["mode"], r["level"], "MC power"))
                f = floors[r["scene"]][0]
                r["gain"] = C.above_floor(base["s"].mean, f) / C.above_floor(r["s"].mean, f)
                r["gain_median"] = C.above_floor(base["s"].median, f) / C.above_floor(r["s"].median, f)
        for scene in dict.fromkeys(r["scene"] for r in rows):
            cells = []
            for mode in ("spp", "time"):
                g = {r["name"]: (r["gain"], r["gain_median"]) for r in rows
                     if r["scene"] == scene and r["mode"] == mode and "gain" in r}
                if g:
                    what = "equal spp" if mode == "spp" else "equal time"
                    cells.append(f"{what}: " + ", ".join(f"{n[4:]} {C.ratio(x)} ({C.ratio(m)})"
                                                         for n, (x, m) in g.items()))
            verdict.append(f"- {scene}: RMC vs MC power — " + "; ".join(cells))
        out += ["### Error at equal spp and equal time", ""] + refs + [
            "",
            f"Equal spp: {args.reps} renders per estimator and spp, interleaved (relMSE: mean ± s.e. over the "
            "renders, "
            f"and the median; time: median, compilation apart). Equal time: `render_passes(seconds={args.seconds:g})` "
            f"in passes of {max(spps)} spp (RMC fits each pass on its own samples), {args.time_reps} renders per "
            "estimator, interleaved; whole passes, so the seconds spent overshoot the budget by under a pass. relMSE "
            "= mean over pixels and channels of (test − ref)² / (ref² + 1e-2), including the reference's noise "
            "floor (its share of the relMSE is a column); gain vs X = (relMSE_X − floor) / (relMSE − floor), > 1: "
            "better than X. Emitter-free pixels: none of 64 random sub-pixel camera rays hits an emitter. RMC uses "
            "power light selection (like MC power, its like-for-like baseline).",
            "", "Equal spp:", ""] + spp_tab + ["", "Equal time:", ""] + time_tab + [
            "", "RMC's gain over MC power (ratio of mean relMSE, floor taken off; in brackets: of the median relMSE, "
            "which a rare firefly does not move):", ""] + verdict + [""]
    if "bias" in parts:
        rows, refs = [], []
        for spec in BIAS_SCENES:
            r, rf = bias_scene(spec, args)
            rows += r
            refs += rf
        out += ["### Bias of the same-sample fit", ""] + refs + [
            "",
            f"{args.bias_res}x{args.bias_res}, {args.bias_spp} spp per render; one compiled render per estimator, "
            f"called with {args.keys} keys. SE² = Var over the keys / {args.keys} + the reference's variance; "
            "'image mean − ref' is the per-channel image mean of the key-averaged image minus the reference's, in "
            "SE of that difference, and as a fraction of the reference's mean; 'one render's image-mean s.d.' is "
            "the spread of a single render's image mean, for scale. Pixel-channels beyond 3 SE: |mean − ref| > 3 SE "
            "per pixel and channel, 0.27% expected without bias for normal errors (heavier tails raise it: MC power "
            "is the unbiased control). Pixel-channels without an SE (constant in every render and in the "
            "reference, e.g. the black background) are left out. Paired: the same keys give RMC and MC power "
            "the same samples (RMC = MC + a CV correction), and MC power is unbiased, so the mean over the keys of "
            "RMC − MC power estimates RMC's bias with MC's noise cancelled; its SE is from the paired differences.",
            ""] + bias_table(rows) + [""]
    if "fig2" in parts:
        if args.quick:
            args.fig2_spp, args.fig2_ref_spp, args.fig2_reps, args.fig2_lights = 64, 1024, 2, "1,16"
        out += ["### The paper's Fig. 2 analogue: RMC's error ratio to MC vs the number of lights", ""] + \
            fig2(args) + [""]
    C.finish("rmc.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
