"""Light selection: the light tree's build and sampling cost, and what it buys in image error.

1. Build and sample cost (the original question): does the SAOH build stay in seconds at 10^5
   lights, and does the time per tree sample grow like log(#lights)? Scenes: the built-in
   ``lit-plane:lights=N`` (the paper's Fig. 2) when it loads, else N random small triangles in the
   unit cube. Shading points: uniform on the lit plane (y = 0, normal +y), one light sample per
   point, all points vmapped in one jitted call. Correctness is checked before timing (the sampled
   pmf equals `pmf`; pmf sums to 1 for N ≤ 10^3). Compilation is timed separately; timings are
   medians over repeats after a warm-up call.

2. Light cuts (the paper's Table 1 analogue): per scene, the number of lights and the size of
   `light_cut(tree, p, n, max_cut, threshold)` at every pixel's primary hit (pixel centre; pixels
   whose camera ray misses are left out): mean and range, for the (max_cut, threshold) pairs of
   --cuts (default 16:0.02, the MCV defaults, and 64:0.005).

3. Image error (issue 4 "Measured"): relMSE (jaxmcv.metrics.relmse, the paper's metric) of
   `MC(light_sampler=)` uniform, power and tree (independent samples) and tree with
   `sampler="stratified"`, light sampling only, at equal spp and at equal time, against a high-spp
   reference (MC tree, independent samples, key(seed), cached by benchmarks/_common.py; on
   staircase2 with MIS of BSDF sampling too, since light sampling alone is heavy-tailed there), on
   ``cornell-box:lights=1494``, ``lit-plane:lights=10000`` and staircase2
   (../shared/scenes/staircase2/pbrt-v4/scene-v4.pbrt; skipped with a message when absent), 48x48.
   - equal spp: each estimator is compiled ahead of time (timed apart) and warmed up, its image
     checked finite; then --reps rounds in which every estimator renders once (key fold_in(k, round),
     independent of the reference's keys), in rotating order. relMSE: mean ± s.e. over the rounds,
     and the median; time: the median.
   - equal time: `jaxmcv.progressive.render_passes(seconds=T)` with passes of the smallest spp
     level (compiled already), --time-reps rounds, rotating order; it renders whole passes until
     the budget is spent, so it overshoots by under one pass: the table gives the spp reached and
     the seconds actually spent. Stratified MC is stratified within each pass.
   The reference's own noise adds ≈ mean(var_ref / (ref² + ε)) to every relMSE; that floor is
   printed, and the gains (ratios of relMSE) are taken after subtracting it.

4. staircase2's heavy tails (optional, ``--only tails``; not in the default run): part 3's six
   renders per estimator are too few on staircase2, where light sampling's relMSE is heavy-tailed
   (rare fireflies on the glossy floor set the mean). At 48x48 against the same reference: MC
   uniform, power and tree (independent samples, light sampling only) at 16 and 64 spp,
   --tails-reps renders each (default 300), and uniform and tree with MIS of BSDF sampling
   (`mis="power"`) at 64 spp, --tails-mis-reps renders (default 32). One compiled render per
   estimator and spp; render k of every estimator at a given spp uses the key
   fold_in(fold_in(key(seed + 2), spp), k), so the renders are paired. Per row: mean ± s.e.,
   median, geometric mean, max and the worst 1 %'s share of the summed relMSE; per spp: the gain of
   tree over uniform (and power) as ratios of means, medians and geometric means, and the share
   of paired renders where tree has the lower relMSE. It writes only its own subsection
   ("### staircase2: heavy tails") into the section and keeps the rest; a run of parts 1–3 keeps
   an existing tails subsection.

    python benchmarks/light_tree.py            # the official run; writes its tables into RESULTS.md
    python benchmarks/light_tree.py --quick    # smoke run: 16x16, small reference, nothing written
    python benchmarks/light_tree.py --only build,cuts,error   # any subset of the parts (also: tails)
    python benchmarks/light_tree.py --only tails               # part 4 alone (~10 min on 2 cores)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.lights import build_light_tree, light_cut, pmf, sample  # noqa: E402
from jaxmcv.model import TRIANGLE, Lights  # noqa: E402

SECTION = "## Light selection (benchmarks/light_tree.py)"
TAILS = "### staircase2: heavy tails"
SCENES = ("cornell-box:lights=1494", "lit-plane:lights=10000", str(C.STAIRCASE))
CUT_SCENES = ("cornell-box", "veach-mis") + SCENES  # Table 1 also lists the few-light scenes
ESTIMATORS = {  # name -> MC configuration
    "uniform": dict(light_sampler="uniform", mis="none"),
    "power": dict(light_sampler="power", mis="none"),
    "tree": dict(light_sampler="tree", mis="none"),
    "tree strat.": dict(light_sampler="tree", sampler="stratified", mis="none"),
}


def lights_from_triangles(tri: np.ndarray, L: np.ndarray) -> Lights:
    """One-sided triangle lights with scene._build's conventions (only what the tree reads matters)."""
    N = len(tri)
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nn = np.linalg.norm(cr, axis=1)
    area = 0.5 * nn
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Lights(kind=jnp.full(N, TRIANGLE, jnp.int32), p=f(tri), radius=f(np.zeros(N)), area=f(area), L=f(L),
                  power=f(np.pi * L.mean(axis=1) * area), axis=f(cr / np.where(nn > 0, nn, 1)[:, None]),
                  theta_o=f(np.zeros(N)), theta_e=f(np.full(N, np.pi / 2)), two_sided=jnp.zeros(N, bool),
                  lo=f(tri.min(axis=1)), hi=f(tri.max(axis=1)), primitive=jnp.arange(N, dtype=jnp.int32))


def scene_lights(n: int) -> tuple[Lights, str]:
    """The lit-plane's lights (through load_scene, or its raw triangles), else random triangles."""
    spec = f"lit-plane:lights={n}"
    try:
        from jaxmcv import load_scene

        return load_scene(spec).lights, spec
    except Exception:  # noqa: BLE001 - the built-ins or the BVH may not be there yet
        pass
    try:
        from jaxmcv.scene import load_raw

        raw = load_raw(spec)
        tris, Ls = [], []
        for m in raw.meshes:
            if m.emission is not None and max(m.emission) > 0:
                t = np.asarray(m.positions, np.float64)[np.asarray(m.indices)]
                tris.append(t)
                Ls.append(np.broadcast_to(np.asarray(m.emission, np.float64), (len(t), 3)))
        return lights_from_triangles(np.concatenate(tris), np.concatenate(Ls)), spec + " (raw)"
    except Exception:  # noqa: BLE001
        rng = np.random.default_rng(0)
        tri = rng.uniform(-1, 1, (n, 1, 3)) * [1, 0, 1] + [0, 2, 0] + 0.02 * rng.normal(size=(n, 3, 3))
        return lights_from_triangles(tri, np.ones((n, 3))), f"random triangles ({n})"


@jax.jit
def sample_all(tree, P, Nn, U):
    return jax.vmap(lambda p, n, u: sample(tree, p, n, u))(P, Nn, U)


@jax.jit
def pmf_all(tree, P, Nn, L):
    return jax.vmap(lambda p, n, l: pmf(tree, p, n, l))(P, Nn, L)


def timed(f, *args, repeats):
    out = f(*args)
    jax.block_until_ready(out)  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def build_table(args) -> list[str]:
    """Part 1: build time and time per sample / pmf vs the number of lights (printed as it goes)."""
    M = args.points
    key = jax.random.PRNGKey(0)
    kp, ku = jax.random.split(key)
    xz = jax.random.uniform(kp, (M, 2), minval=-1.0, maxval=1.0)
    P = jnp.stack([xz[:, 0], jnp.zeros(M), xz[:, 1]], axis=1)
    Nn = jnp.tile(jnp.array([0.0, 1.0, 0.0]), (M, 1))
    U = jax.random.uniform(ku, (M,))

    lines = [f"Build and sampling vs #lights: {M} shading points per call, 1 sample each; median of "
             f"{args.repeats} after warm-up.", "",
             "| lights | scene | build (s) | max depth | compile (s) | sample (ns/sample) | pmf (ns/eval) |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    print("\n".join(lines), flush=True)
    for n in [1, 10, 100, 1_000, 10_000, 100_000]:
        if n > args.max_lights:
            break
        lights, source = scene_lights(n)
        builds = []
        for _ in range(3 if n <= 10_000 else 1):
            t0 = time.perf_counter()
            tree = build_light_tree(lights)
            builds.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sample_all.lower(tree, P, Nn, U).compile()
        pmf_all.lower(tree, P, Nn, jnp.zeros(M, jnp.int32)).compile()
        compile_s = time.perf_counter() - t0
        # Correctness before timing.
        ls, ps = sample_all(tree, P, Nn, U)
        ref = pmf_all(tree, P, Nn, ls)
        np.testing.assert_allclose(np.asarray(ps), np.asarray(ref), rtol=1e-5)
        assert np.isfinite(np.asarray(ps)).all() and (np.asarray(ps) > 0).all()
        if tree.num_lights <= 1000:
            allp = jax.vmap(lambda l: pmf_all(tree, P[:8], Nn[:8], jnp.full(8, l)))(jnp.arange(tree.num_lights))
            np.testing.assert_allclose(np.asarray(allp.sum(0)), 1.0, atol=1e-5)
        t_s = timed(sample_all, tree, P, Nn, U, repeats=args.repeats)
        t_p = timed(pmf_all, tree, P, Nn, ls, repeats=args.repeats)
        lines.append(f"| {tree.num_lights} | {source} | {statistics.median(builds):.3f} | {int(tree.depth.max())} "
                     f"| {compile_s:.2f} | {t_s / M * 1e9:.0f} | {t_p / M * 1e9:.0f} |")
        print(lines[-1], flush=True)
    return lines


# --------------------------------------------------------------------------------------------
# part 2: light cuts at the primary hits (Table 1 analogue)


def primary_hits(scene):
    """Position, shading normal and validity of every pixel centre's primary hit."""
    from jaxmcv.integrand import primary, raster_positions
    from jaxmcv.sampling import DIM

    W, H = scene.resolution
    pix = jnp.arange(W * H, dtype=jnp.int32)
    u = jnp.full((W * H, DIM), 0.5)
    surf = jax.jit(lambda s: primary(s, raster_positions(pix, u, W)))(scene)
    return surf.p, surf.ns, np.asarray(surf.valid)


@jax.jit
def _cut_sizes(tree, P, Nn, threshold, max_cut_marker):
    return jax.vmap(lambda p, n: light_cut(tree, p, n, max_cut_marker.shape[0], threshold).size)(P, Nn)


def cut_sizes(scene, max_cut: int, threshold: float) -> np.ndarray:
    P, Nn, valid = primary_hits(scene)
    sizes = _cut_sizes(scene.light_tree, P, Nn, jnp.float32(threshold), jnp.zeros(max_cut))
    return np.asarray(sizes)[valid]


def cut_table(args) -> list[str]:
    """Part 2: one row per scene, one column per (max_cut, threshold): mean cut size (range)."""
    cuts = [(int(a), float(b)) for a, b in (c.split(":") for c in args.cuts.split(","))]
    res = (16, 16) if args.quick else (args.res, args.res)
    rows = []
    for spec in CUT_SCENES:
        if spec in SCENES and spec not in args.scenes:
            continue
        scene = C.load(spec, res, args.tracer)
        if scene is None:
            continue
        row = [C.scene_label(spec), scene.num_lights]
        for max_cut, th in cuts:
            s = cut_sizes(scene, max_cut, th)
            at_max = float(np.mean(s >= max_cut))
            row.append(f"{s.mean():.2f} ({s.min()}–{s.max()})" + (f" [{at_max:.0%} at max]" if at_max > 0 else ""))
        rows.append(row + [int(s.size)])
        print("  cuts:", " | ".join(str(x) for x in rows[-1]), flush=True)
    return [f"Size of `jaxmcv.lights.light_cut(tree, p, ns, max_cut, threshold)` at the primary hit of every pixel "
            f"centre ({res[0]}x{res[1]}; pixels whose camera ray misses left out): mean (min–max), and the share "
            "of pixels whose cut stopped at max_cut. The cut splits the node of largest error bound until that "
            "bound is ≤ threshold · Σ importance, or it has max_cut nodes, or only single lights remain. "
            "Columns: max_cut:threshold (16:0.02 are the MCV defaults). The paper's Table 1: avg. cut size 7.9 "
            "(staircase2, 21 lights) and 10.28 (Cornell box, 1494 lights; 4–33 control variates).", ""] + \
        C.markdown_table(["scene", "lights"] + [f"{m}:{t:g}" for m, t in cuts] + ["pixels"], rows)


# --------------------------------------------------------------------------------------------
# part 3: image error at equal spp and equal time


def summary(rows, floors, reps) -> list[str]:
    """One line per scene: the tree's gains over uniform and power, and stratification's over the
    tree, at the largest spp level and at equal time (all pixels; emitter-free pixels in brackets)."""
    out = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        f, f_free = floors[scene]
        cells = []
        top = max(r["level"] for r in rows if r["scene"] == scene and r["mode"] == "spp")
        for mode, level, what in (("spp", top, f"{top} spp"), ("time", None, "equal time")):
            g = {r["name"]: r["s"] for r in rows if r["scene"] == scene and r["mode"] == mode
                 and (level is None or r["level"] == level)}
            if not g:
                continue

            def gain(a, b):
                x = C.above_floor(g[a].mean, f) / C.above_floor(g[b].mean, f)
                med = C.above_floor(g[a].median, f) / C.above_floor(g[b].median, f)
                txt = f"{C.ratio(x)} [median {C.ratio(med)}]"
                if g[a].errors_free:
                    xf = C.above_floor(g[a].mean_free, f_free) / C.above_floor(g[b].mean_free, f_free)
                    txt += f" ({C.ratio(xf)})"
                return txt

            cells.append(f"{what}: tree vs uniform {gain('MC uniform', 'MC tree')}, vs power "
                         f"{gain('MC power', 'MC tree')}; stratified tree vs tree {gain('MC tree', 'MC tree strat.')}")
        out.append(f"- {scene}: " + "; ".join(cells)
                   + (f". Its {reps}-render means are set by rare fireflies: see \"staircase2: heavy tails\" below "
                      "(`--only tails`)." if scene == "staircase2" else ""))
    return out


# --------------------------------------------------------------------------------------------
# part 4: staircase2's heavy-tailed relMSE, many paired renders

TAIL_ESTIMATORS = {  # name -> MC configuration: light sampling only, at every spp of --tails-spp
    "MC uniform": dict(light_sampler="uniform", mis="none"),
    "MC power": dict(light_sampler="power", mis="none"),
    "MC tree": dict(light_sampler="tree", mis="none"),
}
TAIL_MIS = {  # with MIS of BSDF sampling, at the largest spp only
    "MC uniform + MIS": dict(light_sampler="uniform", mis="power"),
    "MC tree + MIS": dict(light_sampler="tree", mis="power"),
}


def tails_table(args, res) -> list[str]:
    """Part 4: relMSE distribution over many paired renders on staircase2 (printed as it goes)."""
    from jaxmcv._rendering import compile_render

    spec = str(C.STAIRCASE)
    scene = C.load(spec, res, args.tracer)
    if scene is None:
        return [f"skipped: {spec} is not there"]
    ref = C.reference(spec, scene, args.ref_spp, args.seed, reuse_stale=args.reuse_stale_reference,
                      progress=not args.quick)
    ref_line = ref.describe(f"staircase2 ({scene.num_lights} lights)")
    print(ref_line, flush=True)
    key = jax.random.key(args.seed + 2)  # apart from the reference's key(seed) and part 3's key(seed + 1)
    plan = [(spp, name, cfg, args.tails_reps) for spp in args.tails_spp for name, cfg in TAIL_ESTIMATORS.items()]
    plan += [(max(args.tails_spp), name, cfg, args.tails_mis_reps) for name, cfg in TAIL_MIS.items()]
    errs = {}  # (spp, name) -> relMSE of render k, k = 0..reps-1
    for spp, name, cfg, reps in plan:
        t0 = time.perf_counter()
        run, cs = compile_render(scene, jaxmcv.MC(**{"sampler": "independent", **cfg}), spp=spp)
        k_spp = jax.random.fold_in(key, spp)
        e = []
        for k in range(reps):
            img = np.asarray(run(jax.random.fold_in(k_spp, k)).rgb)
            if not np.all(np.isfinite(img)):
                raise SystemExit(f"staircase2: {name} at {spp} spp gave non-finite pixels (render {k})")
            e.append(C.error(img, ref))
        errs[spp, name] = np.asarray(e)
        print(f"  {spp:4d} spp  {name:17s} {reps} renders: mean {C.pm(np.mean(e), np.std(e, ddof=1) / np.sqrt(reps))}"
              f", median {C.e3(np.median(e))}, max {C.e3(np.max(e))}  ({time.perf_counter() - t0:.0f} s, "
              f"compile {cs:.1f} s)", flush=True)

    rows = []
    for (spp, name), e in errs.items():
        top = max(1, int(round(0.01 * len(e))))
        rows.append([spp, name, len(e), C.pm(float(e.mean()), float(e.std(ddof=1) / np.sqrt(len(e)))),
                     C.e3(float(np.median(e))), C.e3(C.geomean(e)), C.e3(float(e.max())),
                     f"{np.sort(e)[-top:].sum() / e.sum():.0%}"])
    gains = []
    for spp in dict.fromkeys(s for s, _ in errs):
        for tree, bases in (("MC tree", ("MC uniform", "MC power")), ("MC tree + MIS", ("MC uniform + MIS",))):
            for base in bases:
                if (spp, tree) not in errs or (spp, base) not in errs:
                    continue
                a, b = errs[spp, base], errs[spp, tree]
                n = min(len(a), len(b))  # paired: render k of both used the same key
                win = float(np.mean(b[:n] < a[:n]))
                gains.append([spp, f"{tree} vs {base}", n, C.ratio(a.mean() / b.mean()),
                              C.ratio(float(np.median(a) / np.median(b))), C.ratio(C.geomean(a) / C.geomean(b)),
                              f"{win:.0%} ± {np.sqrt(win * (1 - win) / n):.0%}"])
    lo = min(float(np.median(e)) for e in errs.values())
    return [
        f"The equal-spp table above has {args.reps} renders per estimator, too few on staircase2: its relMSE "
        "is heavy-tailed. "
        "The cause (found by a per-sample census of such renders; not a bug): the glossy FloorTiles (coateddiffuse, roughness "
        "0.01), seen at grazing angles near the big quad light (lights 12/13), get per-sample values "
        "F̂ ~ 1e4 when the sampled point on the light falls in the near-mirror highlight. These fireflies "
        "come from sampling a point on the light, so every light selection has them (uniform larger ones "
        "than tree); MIS with BSDF sampling removes them. One firefly more or less moves a mean over "
        f"{args.reps} renders by several times, so the table's {args.reps}-render means (and the gains from "
        "them) on staircase2 are not reliable; the medians, geometric means and paired wins over many "
        "renders below are, and with MIS the tails are gone.",
        "",
        ref_line,
        "",
        f"{res[0]}x{res[1]}, independent samples, light sampling only unless the row says MIS (power "
        "heuristic, with BSDF sampling). One compiled render per estimator and spp; render k of every "
        f"estimator at a given spp has the key fold_in(fold_in(key({args.seed + 2}), spp), k), so renders "
        "are paired across estimators (the MIS rows use the first keys of the same list). relMSE as above, "
        f"the reference's noise floor ({ref.floor:.1e}) included (≤ {ref.floor / lo:.1%} of any median here). "
        "Worst 1 %: the share of the summed relMSE of a row carried by its worst 1 % of renders.",
        "",
    ] + C.markdown_table(["spp", "estimator", "renders", "relMSE (mean ± s.e.)", "median", "geometric mean",
                          "max", "worst 1 %"], rows, "rlrlrrrr") + [
        "",
        "Gain of the tree (X / tree, > 1: tree better) as the ratio of mean, median and geometric-mean "
        "relMSE, and the share of paired renders (same key) where the tree's relMSE is lower (± binomial s.e.):",
        "",
    ] + C.markdown_table(["spp", "comparison", "pairs", "ratio of means", "ratio of medians",
                          "ratio of geometric means", "tree lower"], gains, "rlrrrrr")


def subsection(text: str, heading: str) -> tuple[int, int] | None:
    """(start, end) of the "### heading" block in `text` (up to the next ### or ## heading), or None."""
    start = text.find(heading + "\n")
    if start < 0 or (start > 0 and text[start - 1] != "\n"):
        return None
    ends = [i for i in (text.find("\n### ", start + 1), text.find("\n## ", start + 1)) if i >= 0]
    return start, (min(ends) + 1 if ends else len(text))


def write_results(lines: list[str], tails: list[str] | None) -> None:
    """Parts 1–3 (`lines`, may be empty) replace the section, as before, keeping an existing tails
    subsection they did not render; a tails-only run replaces (or appends) just its subsection."""
    text = C.RESULTS.read_text() if C.RESULTS.exists() else ""
    old = ""
    if SECTION in text:
        start = text.index(SECTION)
        nxt = text.find("\n## ", start + len(SECTION))
        old = text[start + len(SECTION):(len(text) if nxt < 0 else nxt + 1)].strip("\n") + "\n"
    block = "\n".join(tails).rstrip() + "\n" if tails is not None else None
    if lines:
        body = "\n".join(lines).rstrip() + "\n"
        span = subsection(old, TAILS)
        if block is None and span is not None:
            block = old[span[0]:span[1]].rstrip() + "\n"
    else:
        body = old
        span = subsection(body, TAILS)
        if span is not None:
            body = body[:span[0]] + body[span[1]:]
    if block is not None:
        body = body.rstrip() + "\n\n" + block
    C.write_section(SECTION, body.rstrip().split("\n"), C.RESULTS)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="build,cuts,error",
                    help="comma list of parts: build, cuts, error, tails (part 4; not in the default)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 256-spp reference, 2 rounds, "
                    "10^4 lights at most in the build table; nothing written")
    ap.add_argument("--points", type=int, default=16384, help="build table: shading points per call")
    ap.add_argument("--repeats", type=int, default=7, help="build table: timed repeats")
    ap.add_argument("--max-lights", type=int, default=None, help="build table: up to this many lights (10^5)")
    ap.add_argument("--cuts", default="16:0.02,64:0.2,64:0.1,64:0.05,64:0.02",
                    help="light cut knobs, comma list of max_cut:threshold")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma list of scene specs for the error tables")
    ap.add_argument("--res", type=int, default=48, help="image width = height (default 48)")
    ap.add_argument("--spp", default="16,64", help="comma list of spp levels (equal-spp table)")
    ap.add_argument("--reps", type=int, default=None, help="renders per estimator and spp (default 6)")
    ap.add_argument("--seconds", type=float, default=None, help="equal-time budget per render (default 2; 0: skip)")
    ap.add_argument("--time-reps", type=int, default=None, help="equal-time renders per estimator (default 4)")
    ap.add_argument("--ref-spp", type=int, default=None, help="reference spp (default 8192)")
    ap.add_argument("--tails-reps", type=int, default=None,
                    help="tails: renders per estimator and spp, light sampling only (default 300)")
    ap.add_argument("--tails-mis-reps", type=int, default=None,
                    help="tails: renders per estimator with MIS, at the largest spp (default 32)")
    ap.add_argument("--tails-spp", default="16,64", help="tails: comma list of spp levels")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    parts = set(args.only.split(","))
    if parts - {"build", "cuts", "error", "tails"}:
        ap.error(f"--only: unknown parts {', '.join(sorted(parts - {'build', 'cuts', 'error', 'tails'}))}")
    args.tails_spp = [int(x) for x in args.tails_spp.split(",")]
    args.tails_reps = args.tails_reps or (4 if args.quick else 300)
    args.tails_mis_reps = args.tails_mis_reps or (2 if args.quick else 32)
    args.scenes = args.scenes.split(",")
    args.spp = [int(x) for x in args.spp.split(",")]
    args.reps = args.reps or (2 if args.quick else 6)
    args.time_reps = args.time_reps or (2 if args.quick else 4)
    args.seconds = args.seconds if args.seconds is not None else (0.5 if args.quick else 2.0)
    args.ref_spp = args.ref_spp or (256 if args.quick else 8192)
    args.max_lights = args.max_lights or (10_000 if args.quick else 100_000)
    if args.quick:
        args.spp = [min(s, 16) for s in args.spp][:1]
    write = args.write if args.write is not None else not args.quick
    res = (16, 16) if args.quick else (args.res, args.res)

    head = C.header([f"- tracer={args.tracer} · light selection only (no MIS"
                     + ("; the tails part adds MIS rows" if "tails" in parts else "")
                     + f") · resolution {res[0]}x{res[1]} · references: MC tree, independent (+ MIS with BSDF sampling on {', '.join(C.MIS_REFERENCE)}), "
                     f"{args.ref_spp} spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    out = []
    if "build" in parts:
        out += ["### Build and sample cost", ""] + build_table(args) + [""]
    if "cuts" in parts:
        out += ["### Light cuts (Table 1 analogue)", ""] + cut_table(args) + [""]
    if "error" in parts:
        rows, floors, refs = [], {}, []
        ests = {f"MC {n}": jaxmcv.MC(**{"sampler": "independent", **cfg}) for n, cfg in ESTIMATORS.items()}
        for spec, label, scene, free, ref, _ in C.scenes_with_references(
                args.scenes, lambda spec: res, args.tracer, args.ref_spp, args.seed, floors=floors, notes=refs,
                reuse_stale=args.reuse_stale_reference, progress=not args.quick):
            rows += C.compare(label, scene, ests, ref, spps=args.spp, reps=args.reps, seconds=args.seconds,
                              time_reps=args.time_reps, seed=args.seed, free=free)
        spp_tab, time_tab = C.error_tables(rows, floors, ("MC uniform", "MC tree"))
        out += ["### Image error: MC with uniform, power and tree selection", ""] + refs + [
            "",
            f"Equal spp: {args.reps} renders per estimator and spp, interleaved (relMSE: mean ± s.e. over the "
            "renders, "
            f"and the median; time: median render time, compilation apart). Equal time: "
            f"`render_passes(seconds={args.seconds:g})` in passes of {min(args.spp)} spp, {args.time_reps} renders "
            "per estimator, interleaved; whole passes, so the seconds spent overshoot the budget by under a pass "
            "(stratified MC is stratified within each pass). relMSE = mean over pixels and channels of "
            "(test − ref)² / (ref² + 1e-2), including the reference's noise floor above (its share of the "
            "relMSE is a column); gain vs X = (relMSE_X − floor) / (relMSE − floor), > 1: better than X. "
            "Emitter-free pixels: those where none of 64 random sub-pixel camera rays hits an emitter; a pixel "
            "that sees one carries the pixel-footprint noise of the emitter's edge, which light selection does "
            "not touch.",
            "", "Equal spp:", ""] + spp_tab + ["", "Equal time:", ""] + time_tab + [
            "", "Gains (ratios of mean relMSE, floor taken off; [median]: of the median relMSE over the renders, "
            "which a rare firefly does not move; (…): mean relMSE on the emitter-free pixels):", ""]
        out += summary(rows, floors, args.reps) + [""]
    tails = None
    if "tails" in parts:
        t_tails = time.perf_counter()
        tails = tails_table(args, res)
        tails_head = [f"Command: `{C.command('light_tree.py', argv)}`", ""] + head + [
            f"- load average at end: {C.loadavg()} · this part {time.perf_counter() - t_tails:.0f} s"]
        tails = [TAILS, ""] + (tails_head + [""] if not out else []) + tails
    head.append(f"- load average at end: {C.loadavg()} · whole run {time.perf_counter() - t_start:.0f} s")
    lines = [f"Command: `{C.command('light_tree.py', argv)}`", ""] + head + [""] + out if out else []
    print()
    print("\n".join(lines + (tails or [])))
    if write:
        write_results(lines, tails)


if __name__ == "__main__":
    main()
