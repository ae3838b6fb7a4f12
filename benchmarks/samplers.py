"""Independent vs stratified primary samples: relMSE at equal spp and at equal time.

Question: how much does `sampler="stratified"` (jaxmcv.sampling: jittered k x k strata for each 2-D
pair, n strata for each 1-D dimension, dimensions paired by random permutations) lower the error
of plain MC against `sampler="independent"`, and which should be the default?

  scenes: `cornell-box:lights=1494` (48x48) and `veach-mis` (the built-in 5-light scene, 48x32);
  estimators: `MC(light_sampler="power")` and `MC(light_sampler="tree")`, light sampling only, and on
    veach-mis also with `mis="balance"` (one light + one BSDF sample);
  spp: 4, 16, 64 (squares, so every 2-D pair gets a full k x k grid);
  reference: `MC(light_sampler="tree")` (veach-mis: with `mis="balance"`, the same expectation with
    far lighter tails), independent, 16384 spp (default), rendered in passes and
    cached on disk (~/.cache/jaxmcv/benchmarks, keyed by scene, resolution, spp, seed, tracer and a
    hash of jaxmcv's source, so a code change re-renders it).

Method: every (estimator, sampler, spp) is compiled ahead of time (timed apart) and warmed up;
then `reps` rounds in which each configuration of one spp level renders once with key
fold_in(key, round), in rotating order. relMSE (jaxmcv.metrics.relmse, the paper's metric) is
averaged over the rounds, with its standard error; time is the median over the rounds. The
reference's own noise adds E[(ref − true)² / (ref² + ε)] to every relMSE; that floor is estimated
from the reference's per-pixel variance and printed; the gains are computed after subtracting it.

Equal time: independent MC's relMSE is exactly ∝ 1/spp, so at the stratified render's time t_s the
independent sampler would reach relMSE_i · t_i / t_s (t_i, t_s: median render times at the same
spp). The equal-time gain is therefore (relMSE_i · t_i) / (relMSE_s · t_s), the efficiency ratio.

    python benchmarks/samplers.py            # the official run; writes its tables into RESULTS.md
    python benchmarks/samplers.py --quick    # smoke run: 16x16, 1024-spp reference, 2 rounds, nothing written
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from _host import cpu_model, loadavg, revision, usable_cores  # noqa: E402
from _common import write_section  # noqa: E402
import jaxmcv  # noqa: E402
from jaxmcv.metrics import EPSILON, relmse  # noqa: E402
from jaxmcv.progressive import render_reference  # noqa: E402
from jaxmcv._rendering import compile_render  # noqa: E402

SECTION = "## Samplers (benchmarks/samplers.py)"
# spec -> (resolution, the reference's MIS mode, the MIS modes tested). veach-mis under light sampling
# alone is heavy-tailed (a sharp plate reflecting a large light: light samples rarely hit the lobe),
# so its reference, and a second set of rows, use MIS (balance heuristic, one light + one BSDF sample).
SCENES = {"cornell-box:lights=1494": ((48, 48), "none", ("none",)),
          "veach-mis": ((48, 32), "balance", ("none", "balance"))}
ESTIMATORS = ("power", "tree")
SAMPLERS = ("independent", "stratified")
RESOLVED = 0.25  # a cell is resolved when both relMSEs have a standard error below this share of the mean
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxmcv" / "benchmarks"


def source_hash() -> str:
    """A hash of jaxmcv's Python sources: a cached reference is only reused for the same code."""
    h = hashlib.sha256()
    for p in sorted((REPO / "jaxmcv").rglob("*.py")):
        h.update(str(p.relative_to(REPO)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def reference(spec, res, spp, tracer, seed, progress, mis="none"):
    """The reference image (H, W, 3) and its per-pixel variance, from the cache or rendered now."""
    src = source_hash()
    name = f"samplers-ref-{spec.replace(':', '_').replace('=', '').replace(',', '_')}-{res[0]}x{res[1]}" \
           f"-{spp}spp-seed{seed}-{tracer}-mis{mis}-{src}"
    path = CACHE / f"{name}.npz"
    if path.exists():
        with np.load(path) as z:
            print(f"  reference from the cache: {path}", flush=True)
            return z["rgb"], z["variance"], float(z["seconds"]), True
    CACHE.mkdir(parents=True, exist_ok=True)
    scene = jaxmcv.load_scene(spec, resolution=res, tracer=tracer)
    config = dict(spec=spec, resolution=res, spp=spp, seed=seed, tracer=tracer, estimator="MC tree independent",
                  mis=mis, source=src)
    t0 = time.perf_counter()
    rep = render_reference(scene, jaxmcv.MC(light_sampler="tree", mis=mis, sampler="independent"), key=jax.random.key(seed), spp=spp,
                           out=path.with_suffix(""), config=config, pass_spp=min(spp, 256), progress=progress)
    seconds = time.perf_counter() - t0
    from jaxmcv import io

    with io.atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, rgb=rep.rgb, variance=rep.variance, seconds=seconds)
    print(f"  reference rendered in {seconds:.0f} s: {path}", flush=True)
    return rep.rgb, rep.variance, seconds, False


def noise_floor(ref, ref_var):
    """E[(ref − true)² / (ref² + ε)] ≈ mean(var_ref / (ref² + ε)): what the reference adds to relMSE."""
    return float(np.mean(ref_var / (ref.astype(np.float64) ** 2 + EPSILON)))


def run_scene(spec, res, spps, reps, tracer, ref, ref_floor, seed, mis="none"):
    scene = jaxmcv.load_scene(spec, resolution=res, tracer=tracer)
    label = spec if mis == "none" else f"{spec}, MIS {mis}"
    print(f"{label} at {res[0]}x{res[1]}: {scene.num_lights} lights, {scene.num_triangles} triangles", flush=True)
    rows = []
    for spp in spps:
        configs = []
        for ls in ESTIMATORS:
            for sm in SAMPLERS:
                run, cs = compile_render(scene, jaxmcv.MC(light_sampler=ls, sampler=sm, mis=mis), spp=spp)
                img = np.asarray(run(jax.random.key(10_000 + spp)).rgb)  # warm-up
                if not np.all(np.isfinite(img)):
                    raise SystemExit(f"{spec} MC {ls} {sm} {spp} spp: non-finite pixels")
                configs.append(dict(ls=ls, sm=sm, run=run, compile=cs, err=[], t=[], mean=[]))
        key = jax.random.key(seed + 1)
        for r in range(reps):
            k = r % len(configs)
            for c in configs[k:] + configs[:k]:
                t0 = time.perf_counter()
                img = np.asarray(c["run"](jax.random.fold_in(key, r)).rgb)
                c["t"].append(time.perf_counter() - t0)
                c["err"].append(float(relmse(img, ref)))
                c["mean"].append(img.mean())
        cost = {sm: sampler_cost(res[0] * res[1], spp, sm) for sm in SAMPLERS}
        for c in configs:
            e = np.array(c["err"])
            rows.append(dict(scene=label, spp=spp, ls=c["ls"], sm=c["sm"], compile=c["compile"],
                             relmse=e.mean(), se=e.std(ddof=1) / math.sqrt(len(e)) if len(e) > 1 else math.nan,
                             median=float(np.median(e)),
                             t=statistics.median(c["t"]), bias=np.mean(c["mean"]) / ref.mean() - 1,
                             sampler_t=cost[c["sm"]]))
            r_ = rows[-1]
            print(f"  {spp:3d} spp  MC {c['ls']:5s} {c['sm']:11s} relMSE {r_['relmse']:.4e} ± {r_['se']:.1e}  "
                  f"{r_['t'] * 1e3:7.1f} ms  (compile {c['compile']:.1f} s)  image mean {r_['bias']:+.2%} vs ref",
                  flush=True)
    for r in rows:
        r["floor"] = ref_floor
    return rows


def sampler_cost(num_pixels: int, spp: int, sampler: str, runs: int = 5) -> float:
    """Median seconds to draw the primary samples of one image alone (jaxmcv.sampling.pixel_samples)."""
    from jaxmcv.sampling import pixel_samples, stream_seed

    pix, index = jax.numpy.arange(num_pixels), jax.numpy.arange(spp)
    f = jax.jit(lambda k: jax.vmap(lambda q: pixel_samples(stream_seed(k), q, index, sampler))(pix))
    jax.block_until_ready(f(jax.random.key(0)))
    ts = []
    for r in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(f(jax.random.key(r + 1)))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _e(x):
    return f"{x:.3e}"


def tables(rows, spps):
    out = ["| scene | spp | MC | relMSE independent | relMSE stratified | median ind. | median strat. "
           "| time ind. ms | time strat. ms (of which sampler: ind. / strat.) | gain at equal spp | gain at equal time "
           "| gain at equal time, medians |",
           "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    gains = {}
    for sc in dict.fromkeys(r["scene"] for r in rows):
        for spp in spps:
            for ls in ESTIMATORS:
                i = next(r for r in rows if r["scene"] == sc and r["spp"] == spp and r["ls"] == ls and
                         r["sm"] == "independent")
                s = next(r for r in rows if r["scene"] == sc and r["spp"] == spp and r["ls"] == ls and
                         r["sm"] == "stratified")
                fi, fs = max(i["relmse"] - i["floor"], 1e-30), max(s["relmse"] - s["floor"], 1e-30)
                g_spp = fi / fs
                g_time = (fi * i["t"]) / (fs * s["t"])
                mi_, ms_ = max(i["median"] - i["floor"], 1e-30), max(s["median"] - s["floor"], 1e-30)
                g_med = (mi_ * i["t"]) / (ms_ * s["t"])
                resolved = all(r["se"] < RESOLVED * r["relmse"] for r in (i, s))
                z = (i["relmse"] - s["relmse"]) / math.sqrt(i["se"] ** 2 + s["se"] ** 2)
                gains[(sc, spp, ls)] = (g_spp, g_time, g_med, resolved, z, i, s)
                out.append(f"| {sc} | {spp} | {ls}{'' if resolved else ' (†)'} | {_e(i['relmse'])} ± {i['se']:.1e} "
                           f"| {_e(s['relmse'])} ± "
                           f"{s['se']:.1e} | {_e(i['median'])} | {_e(s['median'])} | {i['t'] * 1e3:.1f} "
                           f"| {s['t'] * 1e3:.1f} ({i['sampler_t'] * 1e3:.1f} / {s['sampler_t'] * 1e3:.1f}) "
                           f"| **{g_spp:.2f}×** "
                           f"| **{g_time:.2f}×** | {g_med:.2f}× |")
    return out, gains


def summarise(gains, spps) -> list[str]:
    """Per-group geometric means, the resolved cells' ranges, the sampler's cost, and the default it implies."""
    geo = lambda v: math.exp(statistics.fmean(math.log(x) for x in v)) if v else math.nan  # noqa: E731
    out = ["(†) = not resolved: a relMSE's standard error is over "
           f"{RESOLVED:.0%} of its mean (rare fireflies dominate it); such cells are left out of the ranges below.", ""]
    for sc in dict.fromkeys(k[0] for k in gains):
        for ls in ESTIMATORS:
            v = [g for k, g in gains.items() if k[0] == sc and k[2] == ls]
            ok = sum(g[3] for g in v)
            out.append(f"- {sc}, MC {ls}: geometric-mean gain {geo([g[0] for g in v]):.2f}× at equal spp, "
                       f"{geo([g[1] for g in v]):.2f}× at equal time ({geo([g[2] for g in v]):.2f}× on medians); "
                       f"{ok} of {len(v)} cells resolved")
    res = {k: g for k, g in gains.items() if g[3]}
    if not res:
        return out + ["", "No cell is resolved: no recommendation from this run."]
    gs, gt = [g[0] for g in res.values()], [g[1] for g in res.values()]
    worse = [k for k, g in res.items() if g[4] < -2]  # stratified significantly worse at equal spp
    better = [k for k, g in res.items() if g[4] > 2]
    hi = max(spps)
    cost = [(g[5]["sampler_t"], g[6]["sampler_t"], g[6]["t"]) for k, g in gains.items() if k[1] == hi]
    c_ratio = statistics.median(c[1] / c[0] for c in cost)
    c_share = statistics.median(c[1] / c[2] for c in cost)
    out += ["",
            f"Resolved cells ({len(res)} of {len(gains)}): stratified is significantly better (> 2 s.e.) at equal "
            "spp in "
            f"{len(better)}, significantly worse in {len(worse)}; gain at equal spp {min(gs):.2f}–{max(gs):.2f}× "
            f"(geometric mean {geo(gs):.2f}×), at equal time {min(gt):.2f}–{max(gt):.2f}× (geometric mean "
            f"{geo(gt):.2f}×). At {hi} spp the stratified sampler alone costs {c_ratio:.1f}× the independent one, "
            f"{c_share:.0%} of a stratified render's time (median over the {hi}-spp cells).", ""]
    # The default is chosen at equal time (what a user trading speed for accuracy gets): stratified
    # must win there on the geometric mean by more than the spread of the cells, and lose nowhere.
    worse_t = [g for g in gt if g < 1]
    if not worse and geo(gt) > 1.2 and not worse_t:
        verdict = ("**Default: `sampler=\"stratified\"`**: better at equal time in every resolved cell, never "
                   "significantly worse at equal spp, and unbiased like the independent one (every coordinate is "
                   "still uniform). Keep `\"independent\"` where a test needs i.i.d. samples.")
    else:
        tree_t = [g[1] for k, g in res.items() if k[2] == "tree"] or [float("nan")]
        losers = ", ".join(f"{k[0]} {k[2]} at {k[1]} spp ({g[1]:.2f}×)" for k, g in res.items() if g[1] < 1)
        verdict = (f"**Default: keep `sampler=\"independent\"`**: at equal time the stratified sampler's gain is "
                   f"{geo(gt):.2f}× on the geometric mean but below 1 in {len(worse_t)} of {len(gt)} resolved cells "
                   f"({losers}); at equal spp it gains {geo(gs):.2f}×. The sampler's own cost is not the reason "
                   f"(at {hi} spp it costs {c_ratio:.1f}× the independent one). Choose `sampler=\"stratified\"` for "
                   f"light-tree renders: at equal time it gains {min(tree_t):.2f}–{max(tree_t):.2f}× (geometric "
                   f"mean {geo(tree_t):.2f}×) in the resolved tree cells here.")
    return out + [verdict, "", "For comparison, Mitsuba's `multijitter` sampler reportedly gave about 13× lower "
                  "relMSE "
                  "than `independent` at equal time on a many-light scene (not measured here); jaxmcv's stratified "
                  f"sampler gains at most {max(gt):.2f}× at equal time, {max(gs):.2f}× at equal spp, in the resolved "
                  "cells here."]


def padding_notes(args, spps) -> list[str]:
    """Where jaxmcv.render's last tile is padded (the padded pixels are rendered too, for both samplers)."""
    from jaxmcv._rendering import default_tile

    notes = []
    for spec in args.scenes.split(","):
        res = (16, 16) if args.quick else SCENES.get(spec, ((48, 48),))[0]
        num = res[0] * res[1]
        for spp in spps:
            tile = min(default_tile(num, spp), num)
            done = -(-num // tile) * tile
            if done > 1.1 * num:
                notes.append(f"{spec} at {spp} spp: {num} pixels in tiles of {tile}, so {done} are rendered "
                             f"(+{done / num - 1:.0%})")
    if not notes:
        return []
    return ["", "Render times include jaxmcv.render's padded last tile, for both samplers alike: "
            + "; ".join(notes) + "."]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 1024-spp reference, 2 rounds")
    ap.add_argument("--spp", default="4,16,64", help="comma list of spp levels")
    ap.add_argument("--reps", type=int, default=None, help="renders per configuration and spp (default 48)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 16384)")
    ap.add_argument("--tracer", default="embree", help="jaxmcv tracer for every render (default embree)")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the tables into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    spps = [int(s) for s in args.spp.split(",")]
    reps = args.reps or (2 if args.quick else 48)
    ref_spp = args.ref_spp or (1024 if args.quick else 16384)
    write = args.write if args.write is not None else not args.quick
    head = [
        f"- device: {jax.devices()} · JAX {jax.__version__} · jaxmcv {jaxmcv.__version__}, {revision()} · "
        f"tracer={args.tracer}",
        f"- CPU: {cpu_model()} · {usable_cores()} usable cores · Python {platform.python_version()}",
        f"- {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z} · {reps} renders per configuration and spp "
        f"(relMSE: mean ± s.e.; time: median) · references below",
        "- load average at start (1/5/15 min): " + loadavg()
        + " (a shared 2-core machine)",
    ]
    print("\n".join(head), flush=True)
    rows, refs = [], []
    for spec in args.scenes.split(","):
        res, ref_mis, modes = SCENES.get(spec, ((48, 48), "none", ("none",)))
        res = (16, 16) if args.quick else res
        ref, ref_var, ref_s, cached = reference(spec, res, ref_spp, args.tracer, args.seed, progress=not args.quick,
                                                mis=ref_mis)
        floor = noise_floor(ref, ref_var)
        ref_name = "MC tree" + ("" if ref_mis == "none" else f" + MIS {ref_mis}")
        refs.append(f"- {spec} at {res[0]}x{res[1]}: reference {ref_name}"
                    f", independent, {ref_spp} spp "
                    f"({'cached' if cached else 'rendered'}, {ref_s:.0f} s to render), mean {ref.mean():.5f}; "
                    f"its noise floor (added to every relMSE) ≈ {floor:.2e}")
        print(refs[-1], flush=True)
        for mis in modes:
            rows += run_scene(spec, res, spps, reps, args.tracer, ref, floor, args.seed, mis)
    tab, gains = tables(rows, spps)
    head.append("- load average at end: " + loadavg())
    summary = summarise(gains, spps)
    cmd = "python " + " ".join(shlex.quote(a) for a in ["benchmarks/samplers.py"] + (argv or sys.argv[1:]))
    lines = [f"Command: `{cmd}`", ""] + head + refs + [
        "",
        "relMSE = mean over pixels and channels of (test − ref)² / (ref² + 1e-2) (jaxmcv.metrics.relmse), "
        "including the reference's noise floor above; the gains subtract that floor. Gain at equal spp = "
        "relMSE_ind / relMSE_strat. Gain at equal time = (relMSE_ind · t_ind) / (relMSE_strat · t_strat): "
        "independent MC's relMSE is ∝ 1/spp, so this is the independent sampler's relMSE in the stratified "
        "render's time, over the stratified relMSE (the efficiency ratio). Medians: the same on the median "
        "relMSE over the renders, which a rare firefly does not move (veach-mis under light sampling only is "
        "heavy-tailed).",
        "",
    ] + tab + [""] + summary + padding_notes(args, spps)
    print()
    print("\n".join(lines))
    if write:
        write_section(SECTION, lines)
    return rows, gains


if __name__ == "__main__":
    main()
