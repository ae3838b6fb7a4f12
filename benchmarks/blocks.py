"""MCV's pooled form (issue 31): do fits shared over blocks of pixels get their samples, and does
that lower the error?

1. The study of issue 31 through `jaxmcv.sweep`: `MCV()` (per pixel, SGD) against `MCV(block=4)`
   (SGD, the others' fits averaged) and `MCV(block=4, solver="ls")` (leave-own-pixel-out LS), at
   equal spp over a grid of learning rates (traced) and orders (static): the share of CVs fitted
   and relMSE per (lr, order).
2. Block size against error and cost: B = 1, 2, 4, 8 (LS, stratified sampler) at equal spp through
   `jaxmcv.compile_render`: relMSE (mean over keys), the worst pixel's share, the pooled and fitted
   shares, and the seconds per render (median, rendering only), with MC tree strat. beside them;
   a plot (benchmarks/figures/blocks.png).

    python benchmarks/blocks.py            # the run in RESULTS.md
    python benchmarks/blocks.py --quick    # smoke run: 16x16, 2 keys, nothing written
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402

SECTION = "## Pooled fits over blocks of pixels (benchmarks/blocks.py)"
FIGURE = C.REPO / "benchmarks" / "figures" / "blocks.png"


def study(scene, ref, spp: int, keys, lrs, orders) -> tuple[list[list[str]], dict]:
    """The sweep of issue 31 for the three forms: rows of the table, and {form: {order: fitted}}."""
    forms = {"per pixel (SGD)": jaxmcv.MCV(sampler="independent"), "block 4 (SGD)": jaxmcv.MCV(block=4, sampler="independent"),
             "block 4 (LS)": jaxmcv.MCV(block=4, solver="ls", sampler="independent")}
    rows, fitted = [], {}
    for name, est in forms.items():
        t0 = time.perf_counter()
        params = {"lr": lrs} if est.solver == "sgd" else {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnfittedWarning)
            table = jaxmcv.sweep(scene, est.prepare(scene), spp=spp, keys=keys, params=params,
                                 static={"order": orders}, reference=ref.rgb, reference_floor=ref.floor,
                                 calibration=False, progress=False)
        print(f"  sweep {name}: {time.perf_counter() - t0:.0f} s", flush=True)
        for r in table:
            lr = r.params.get("lr")
            rows.append([name, str(r.static["order"]), "—" if lr is None else f"{lr:g}", C.pct(r.fitted),
                         C.e3(r.relmse), C.e3(r.relmse_se), C.pct(r.worst_pixel_share)])
            fitted.setdefault(name, {})[r.static["order"]] = r.fitted
    return rows, fitted


def block_sizes(scene, ref, spp: int, keys: int, sizes) -> list[dict]:
    """relMSE, outliers, shares and seconds per render of MCV(block=B, ls, stratified) and MC tree strat."""
    ests = {"MC tree strat.": jaxmcv.MC(light_sampler="tree", sampler="stratified")}
    ests |= {f"MCV block {b}": jaxmcv.MCV(block=b, solver="ls", sampler="stratified") for b in sizes}
    out = []
    for name, est in ests.items():
        est = est.prepare(scene) if isinstance(est, jaxmcv.MCV) else est
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnfittedWarning)
            run, cs = jaxmcv.compile_render(scene, est, spp=spp)
        jax.block_until_ready(run(jax.random.key(999)).rgb)   # warm-up
        errs, tails, secs, st = [], [], [], {}
        for k in range(keys):
            t0 = time.perf_counter()
            e = run(jax.random.key(k + 1))
            jax.block_until_ready(e.rgb)
            secs.append(time.perf_counter() - t0)
            errs.append(C.error(e.rgb, ref))
            tails.append(C.outliers(e.rgb, ref))
            st = {k2: float(np.mean(np.asarray(v))) for k2, v in e.stats.items()}
        fitted = st.get("fitted_clusters", float("nan")) / st["num_clusters"] if "num_clusters" in st else float("nan")
        row = dict(name=name, block=getattr(est, "block", None), relmse=statistics.fmean(errs),
                   se=statistics.stdev(errs) / len(errs) ** 0.5 if len(errs) > 1 else float("nan"),
                   worst=statistics.median(t.worst_pixel_share for t in tails), seconds=statistics.median(secs),
                   compile=cs, pooled=st.get("pooled", float("nan")), fitted=fitted, clusters=st.get("num_clusters"))
        out.append(row)
        print(f"  {name:14s} relMSE {C.pm(row['relmse'], row['se'])}  {row['seconds'] * 1e3:.0f} ms  pooled "
              f"{C.pct(row['pooled'])} fitted {C.pct(row['fitted'])}", flush=True)
    return out


def cluster_pass(spec: str, tracer: str, runs) -> list[list[str]]:
    """Seconds of `MCV.prepare` (the cluster pre-pass: rep points and light cuts of every pixel, or of
    every block, and the cap) per (resolution, block side), compile included once, then timed again."""
    out = []
    for res, b in runs:
        scene = jaxmcv.load_scene(spec, resolution=res, tracer=tracer)
        est = jaxmcv.MCV(block=b, sampler="independent")
        t0 = time.perf_counter()
        cap = est.prepare(scene).max_clusters
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        est.prepare(scene)
        again = time.perf_counter() - t0
        out.append([f"{res[0]}x{res[1]}", str(b), f"{first:.1f}", f"{again:.1f}", str(cap)])
        print(f"  pre-pass {res[0]}x{res[1]} block {b}: {first:.1f} s, again {again:.1f} s, cap {cap}", flush=True)
        C.release()
    return out


def explained(specs, tracer: str, res, spp: int, orders) -> list[list[str]]:
    """How much of a cluster's sample variance its polynomial CV can remove at all: the in-sample
    R² = 1 − Σ residual² / Σ (y − ȳ)² of the LS fit on a whole 4×4 block's samples of each cluster
    (spp per pixel, one key; clusters with ≥ 48 samples). An upper bound on what any fit of that
    basis (pooled or per pixel, out of sample) can take off the in-cluster variance."""
    from jaxmcv._rendering import draw
    from jaxmcv.estimators._blocks import block_total
    from jaxmcv.estimators._regression import solve_ls, stats_residual_m2
    from jaxmcv.sampling import stream_seed
    import jax.numpy as jnp

    out = []
    for spec in specs:
        scene = jaxmcv.load_scene(spec, resolution=res, tracer=tracer)
        for order in orders:
            est = jaxmcv.MCV(block=4, solver="ls", order=order, sampler="independent").prepare(scene)
            pix = jnp.asarray(est.pixel_layout(scene.resolution))

            @jax.jit
            def go(pix, est=est):
                st = est.init(scene, pix)
                batch = draw(stream_seed(jax.random.key(3)), pix, jnp.arange(spp), jnp.ones(spp, bool), est)
                st = est.accumulate(scene, st, pix, batch)
                own = jax.tree_util.tree_map(lambda a: a[:, 0], st["stats"])
                g = lambda a: a.reshape((-1, 16) + a.shape[1:])  # noqa: E731
                tot = jax.vmap(block_total)(jax.tree_util.tree_map(g, own), g(jnp.ones_like(st["pool"])))
                c = jax.vmap(lambda t: solve_ls(t, 1e-6))(tot)
                return tot.n, tot.M_yy, jax.vmap(lambda t, cf: stats_residual_m2(t, cf, 1.0))(tot, c)

            n, m_yy, m2 = (np.asarray(a, np.float64) for a in go(pix))
            ok = (n >= 48) & (m_yy > 0)
            r2 = 1 - m2[ok] / m_yy[ok]
            out.append([C.scene_label(spec), str(order), str(int(ok.sum())), f"{np.median(r2):.3f}",
                        f"{np.quantile(r2, 0.9):.3f}", f"{1 - m2[ok].sum() / m_yy[ok].sum():.3f}"])
            print("  R²", out[-1], flush=True)
            C.release()
    return out


def plot(rows: list[dict], label: str, spp: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mcv = [r for r in rows if r["block"] is not None]
    base = next(r for r in rows if r["block"] is None)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    b = [r["block"] for r in mcv]
    ax[0].errorbar(b, [r["relmse"] for r in mcv], yerr=[r["se"] for r in mcv], marker="o", label="MCV (LS, strat.)")
    ax[0].axhline(base["relmse"], color="k", ls="--", lw=1, label="MC tree strat.")
    ax[1].plot(b, [r["seconds"] * 1e3 for r in mcv], marker="o", label="MCV (LS, strat.)")
    ax[1].axhline(base["seconds"] * 1e3, color="k", ls="--", lw=1, label="MC tree strat.")
    for a, what in zip(ax, ("relMSE", "ms per render")):
        a.set_xscale("log", base=2)
        a.set_xticks(b, [str(v) for v in b])
        a.set_xlabel("block side B (pixels)")
        a.set_ylabel(what)
        a.legend(fontsize=8)
    fig.suptitle(f"{label}, {spp} spp: block size against error and cost", fontsize=10)
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 2 keys, 2 orders, nothing written")
    ap.add_argument("--scene", default="cornell-box:lights=1494")
    ap.add_argument("--spp", type=int, default=64)
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res = (16, 16) if args.quick else (32, 32)
    ref_spp = 256 if args.quick else 8192
    nkeys = 2 if args.quick else 4
    lrs, orders = ([0.01, 1.0], [0, 1]) if args.quick else ([1e-3, 1e-2, 0.1, 1.0], [0, 1, 2, 3])
    sizes = [1, 2, 4] if args.quick else [1, 2, 4, 8]
    write = args.write if args.write is not None else not args.quick
    head = C.header([f"- tracer={args.tracer} · {args.scene} at {res[0]}x{res[1]} · {args.spp} spp · reference MC tree, "
                     f"{ref_spp} spp, key({args.seed})"])
    print("\n".join(head), flush=True)
    floors, notes = {}, []
    (_, label, scene, _, ref, _), = C.scenes_with_references(
        [args.scene], lambda s: res, args.tracer, ref_spp, args.seed, floors=floors, notes=notes,
        reuse_stale=args.reuse_stale_reference, progress=not args.quick)
    keys = jax.random.split(jax.random.key(args.seed + 1), nkeys)
    rows, fitted = study(scene, ref, args.spp, keys, lrs, orders)
    C.release()
    sz = block_sizes(scene, ref, args.spp, nkeys, sizes)
    plot(sz, label, args.spp)
    C.release()
    r2 = explained([args.scene, "lit-plane:lights=1000"], args.tracer, res, 16 if args.quick else 256,
                   [1] if args.quick else [1, 2, 3])
    passes = cluster_pass(args.scene, args.tracer, [((256, 256), 1), ((256, 256), 4)] if args.quick else
                          [((1024, 1024), 1), ((1024, 1024), 4), ((1024, 1024), 8), ((4096, 4096), 4),
                           ((4096, 4096), 8)])
    fit_tab = C.markdown_table(["form", *[f"order {o}" for o in orders]],
                               [[f, *[C.pct(v[o]) for o in orders]] for f, v in fitted.items()])
    study_tab = C.markdown_table(["form", "order", "lr", "CVs fitted", "relMSE (floor off)", "s.e.",
                                  "worst-pixel share"], rows, "lllrrrr")
    size_tab = C.markdown_table(
        ["estimator", "relMSE (mean ± s.e.)", "worst-pixel share (median)", "pixels pooled", "CVs fitted",
         "clusters per pixel", "ms per render (median)", "compile (s)"],
        [[r["name"], C.pm(r["relmse"], r["se"]), C.pct(r["worst"]), C.pct(r["pooled"]), C.pct(r["fitted"]),
          "—" if r["clusters"] is None else f"{r['clusters']:.1f}", f"{r['seconds'] * 1e3:.0f}", f"{r['compile']:.1f}"]
         for r in sz])
    pass_tab = C.markdown_table(["resolution", "block side", "pre-pass (s, with compile)", "pre-pass again (s)",
                                 "cluster cap"], passes)
    r2_tab = C.markdown_table(["scene", "order", "clusters (≥ 48 samples)", "R² median", "R² 90th pct.",
                               "variance-weighted R²"], r2)
    out = notes + ["", f"### The sweep ({args.spp} spp, {nkeys} keys; lr traced, order static)", "",
                   "Share of CVs fitted:", ""] + fit_tab + ["", "relMSE per (lr, order):", ""] + study_tab + [
        "", f"### Block size against error and cost ({args.spp} spp, {nkeys} keys; LS, stratified sampler)", "",
        f"![block size]({FIGURE.relative_to(C.REPO / 'benchmarks')})", ""] + size_tab + [
        "", f"### What the polynomial can explain (in-sample R² of the LS fit on a 4×4 block's samples of each "
            f"cluster, {16 if args.quick else 256} spp per pixel)", ""] + r2_tab + [
        "", "### The cluster pre-pass (`MCV(block=B).prepare(scene)`: every cut set of the image, and the cap)", ""
    ] + pass_tab
    C.finish("blocks.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
