"""Tuning MCV's cluster weights (`jaxmcv.tune`): the default MCV against the tuned one on fresh keys.

Question: does `jaxmcv.tune` (importance_power γ and floor, by gradient descent on the variance
model of jaxmcv.tuning) lower the error of real renders, how far is the tuned model from its Neyman
limit, and does the model's gain carry over to the measured relMSE?

Scenes: cornell-box:lights=1494 (the paper's count; many pixels see an emitter, whose variance no
weight changes: hence the emitter-free column), staircase2 (21 lights, glossy: heavy-tailed without
MIS, hence the medians) and coffee from the corpus (6 lights, the most of the corpus scenes that
load, glossy and glass too; MCV would treat it per light, where the weights do nothing, so it runs
with per_light_max=0: the light-tree regime), at 32x32. Light sampling only, no MIS; references as
in benchmarks/_common.py (MC tree, with MIS on staircase2 only), cached.

Tuning: `jaxmcv.tune(scene, MCV(), params=("importance_power", "floor"), spp=S)` with its defaults
(relvar objective, adam(0.05), pilots of 4 S spp) for `--steps` steps, on 2 pilot keys, the model
judged on 2 held-out keys. Then `_common.compare` on keys neither used: relMSE at S spp (`--reps`
renders each, interleaved; median and mean ± s.e., all pixels and emitter-free ones) and at equal
time (`render_passes(seconds=)` in passes of 32 spp, `--time-reps` renders each). The weights are
traced arrays, so the default and the tuned MCV share their compiled programs.

    python benchmarks/tuning.py            # the run in RESULTS.md
    python benchmarks/tuning.py --quick    # smoke run: 16x16, small references, nothing written
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.errors import TuningWarning  # noqa: E402

SECTION = "## Tuning MCV's cluster weights (benchmarks/tuning.py)"
COFFEE = C.SCENES_DIR / "corpus" / "coffee" / "pbrt-v4" / "scene-v4.pbrt"
# spec: MCV settings besides the defaults (coffee's 6 lights would be the per-light regime)
SCENES = {"cornell-box:lights=1494": {}, str(C.STAIRCASE): {}, str(COFFEE): {"per_light_max": 0}}
PASS_SPP = 32  # equal time: the CLI's default pass size, as in benchmarks/mcv.py
NAMES = ("MCV default", "MCV tuned")


def label_of(spec) -> str:
    """_common.scene_label, but a corpus scene by its own folder (scene_label names them all "corpus")."""
    parts = Path(str(spec)).parts
    return parts[parts.index("corpus") + 1] if "corpus" in parts[:-1] else C.scene_label(spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 256-spp references, 10 steps, "
                    "2 renders each; nothing written")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs")
    ap.add_argument("--resolution", type=int, default=32, help="width = height (default 32)")
    ap.add_argument("--spp", type=int, default=64, help="the equal-spp level, also the spp tuned for (default 64)")
    ap.add_argument("--steps", type=int, default=50, help="optimiser steps (default 50)")
    ap.add_argument("--pilot-spp", type=int, default=None, help="spp of each pilot render (default 4 x spp)")
    ap.add_argument("--reps", type=int, default=None, help="renders per estimator at equal spp (default 12)")
    ap.add_argument("--seconds", type=float, default=None, help="equal-time budget per render (default 1.5; 0: skip)")
    ap.add_argument("--time-reps", type=int, default=None, help="equal-time renders per estimator (default 5)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 8192)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res = 16 if args.quick else args.resolution
    steps = 10 if args.quick else args.steps
    reps = args.reps or (2 if args.quick else 12)
    time_reps = args.time_reps or (2 if args.quick else 5)
    seconds = args.seconds if args.seconds is not None else (0.5 if args.quick else 1.5)
    ref_spp = args.ref_spp or (256 if args.quick else 8192)
    spp = args.spp
    pilot_spp = args.pilot_spp or 4 * spp
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · light sampling only (no MIS) · {res}x{res} · references: MC tree, "
                     f"independent (+ MIS with BSDF sampling on {', '.join(C.MIS_REFERENCE)}), {ref_spp} spp, "
                     f"key({args.seed})"])
    print("\n".join(head), flush=True)
    rows, floors, refs, summary = [], {}, [], []
    train_keys = list(jax.random.split(jax.random.key(args.seed + 100), 2))
    held_keys = list(jax.random.split(jax.random.key(args.seed + 200), 2))
    for spec in args.scenes.split(","):
        scene = C.load(spec, (res, res), args.tracer)
        label = label_of(spec)
        if scene is None:
            refs.append(f"- {label}: skipped, {spec} is not there")
            continue
        settings = SCENES.get(spec, {})
        mcv = jaxmcv.MCV(**{"sampler": "independent", **settings})
        if mcv.per_light(scene):
            refs.append(f"- {label}: skipped, {scene.num_lights} lights is MCV's per-light regime (no weights to tune)")
            print(refs[-1], flush=True)
            continue
        free = ~C.emitter_pixels(scene)
        ref = C.reference(spec, scene, ref_spp, args.seed, reuse_stale=args.reuse_stale_reference,
                          progress=not args.quick)
        floors[label] = (ref.floor, ref.floor_on(free))
        how = "".join(f", {k}={v}" for k, v in settings.items())
        refs.append(ref.describe(f"{label} ({scene.num_lights} lights{how}; "
                                 f"{1 - free.mean():.0%} of the pixels see an emitter)"))
        print(refs[-1], flush=True)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TuningWarning)
            tuned, h = jaxmcv.tune(scene, mcv, params=("importance_power", "floor"), spp=spp, steps=steps,
                                   keys=train_keys, held_out=held_keys, pilot_spp=pilot_spp)
        warned = any(issubclass(w.category, TuningWarning) for w in caught)
        tune_s = time.perf_counter() - t0
        p0, p1 = h.params[0], h.params[-1]
        print(f"  tuned in {tune_s:.0f} s: importance_power {p0['importance_power']:.3f} -> "
              f"{p1['importance_power']:.3f}, floor {p0['floor']:.3f} -> {p1['floor']:.3f}; model (held-out) "
              f"{h.default['held_out']:.3e} -> {h.held_out[-1]:.3e}, Neyman {h.neyman['held_out']:.3e}; check: "
              f"measured gain {h.measured['gain']:.3g} ({h.measured['z']:+.1f} s.e.){', warned' if warned else ''}",
              flush=True)
        ests = dict(zip(NAMES, (mcv.prepare(scene), tuned)))
        got = C.compare(label, scene, ests, ref, spps=[spp], reps=reps, seconds=seconds, time_reps=time_reps,
                        seed=args.seed, free=free, pass_spp=PASS_SPP)
        rows += got
        C.release()
        g = {(r["mode"], r["name"]): r["s"] for r in got}
        d_s, t_s = g["spp", NAMES[0]], g["spp", NAMES[1]]
        lights = f"{scene.num_lights}" + "".join(f" ({k}={v})" for k, v in settings.items())
        cells = [label, lights, f"{p1['importance_power']:.3f} / {p1['floor']:.3f}", f"{tune_s:.0f}",
                 f"{C.e3(h.default['held_out'])} → {C.e3(h.held_out[-1])} ({C.e3(h.neyman['held_out'])})",
                 C.ratio(h.default["held_out"] / h.held_out[-1]), C.ratio(h.default["held_out"] / h.neyman["held_out"]),
                 f"{C.ratio(h.measured['gain'])}, {h.measured['z']:+.1f} s.e.{' **warned**' if warned else ''}",
                 f"{C.e3(d_s.median)} → {C.e3(t_s.median)}", C.ratio(d_s.median / t_s.median),
                 f"{C.e3(d_s.mean)} → {C.e3(t_s.mean)}", C.ratio(d_s.mean / t_s.mean)]
        if d_s.errors_free:
            cells.append(C.ratio(statistics.median(d_s.errors_free) / statistics.median(t_s.errors_free)))
        else:
            cells.append("(none in view)")
        if ("time", NAMES[0]) in g:
            d_t, t_t = g["time", NAMES[0]], g["time", NAMES[1]]
            cells += [f"{C.e3(d_t.median)} ({d_t.spp:.0f} spp) → {C.e3(t_t.median)} ({t_t.spp:.0f} spp)",
                      C.ratio(d_t.median / t_t.median)]
        else:
            cells += ["—", "—"]
        summary.append(cells)

    spp_tab, time_tab = C.error_tables(rows, floors, NAMES)
    out = ["### Default against tuned weights", ""] + refs + [
        "",
        f"Tuning: `jaxmcv.tune(scene, MCV(), params=(\"importance_power\", \"floor\"), spp={spp}, steps={steps}, "
        f"pilot_spp={pilot_spp})`, relvar objective, adam(0.05), from the defaults γ = 1, floor = 0.02; pilots on 2 "
        "keys, the model judged on 2 held-out keys (its objective: the mean over pixels of the modelled Var / "
        "(Î² + 1e-2) of the light estimate, the relMSE a render is expected to reach; Neyman: the least any weights "
        "give, V_c ∝ τ_c). tune's check: its own renders of both weights on 8 fresh keys (`verify=8`, the default), the "
        "measured gain in the mean relative variance across them and the paired difference in standard errors "
        "(z > 2: the tuned render worse, and tune warns). tune (s): pilots, compilation, steps and the check. Measured on keys neither used: relMSE at "
        f"{spp} spp, {reps} renders each, interleaved (median and mean over the renders: the model predicts the "
        "mean, which on the heavy-tailed scenes is set by rare fireflies that the median leaves out); equal time: "
        f"`render_passes(seconds={seconds:g}, pass_spp={PASS_SPP})`, {time_reps} renders each (median, and the median "
        f"spp reached; the weights are the ones tuned for {spp} spp). Gains: default ÷ tuned, > 1: tuning helped.",
        ""] + C.markdown_table(
        ["scene", "lights", "tuned γ / floor", "tune (s)", "model: default → tuned (Neyman)", "model gain",
         "default ÷ Neyman", "tune's check: gain, z", f"relMSE {spp} spp, median", "gain", "mean", "gain", "gain, emitter-free pixels (median)",
         f"equal time {seconds:g} s, median (spp reached)", "gain"], summary) + [
        "",
        "Caveats. Light-only renders of staircase2 and coffee are heavy-tailed (their fireflies: see the references' "
        "half-split check against the floor, and \"staircase2: heavy tails\" under the light-selection benchmark): "
        "compare their medians, and expect the model's level, a mean over pixels and pilots that the fireflies "
        "caught by the pilots dominate, to move with pilot_spp. The equal-time renders reach several times the spp "
        "the weights were tuned for.",
        "",
        "The same renders in the other benchmarks' form (relMSE mean ± s.e. including the reference's noise floor; "
        "gain vs X = (relMSE_X − floor) / (relMSE − floor)):", "", f"Equal spp ({spp}):", ""] + spp_tab + [
        "", f"Equal time ({seconds:g} s):", ""] + time_tab + [""]
    C.finish("tuning.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
