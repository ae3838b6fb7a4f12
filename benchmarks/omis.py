"""Balance heuristic against optimal MIS and MCV at equal samples per technique (the paper's Fig. 10
and 11; issue 32).

Fig. 10 block: every estimator draws one light sample and one BSDF sample per primary sample: MC
with the balance heuristic (uniform, power or tree light selection), `jaxmcv.OptimalMIS` (the light
strategy against the BSDF, and one technique per light), and MCV with one CV per light and MIS
(balance).

Fig. 11 block: light sampling only, no BSDF sample (as the paper's Fig. 11 (c)): MC with uniform
and with light-tree selection, `OptimalMIS(techniques="uniform+tree")` (one light sample by each
selector per primary sample, combined by optimal weights; the tree stands in for the paper's
"Trained" selection, which jaxmcv does not have), and MCV order 1 (one CV per light up to 16
lights, else its light-tree clusters). At equal spp every technique gets the same samples: N spp
of the combination are N uniform and N tree light samples, against N of each MC row (so twice
their light samples and shadow rays); its "½ spp" row is the paper's equal total instead (20 + 20
against 40), rendered at half the spp and listed at the full level.

Equal spp through `jaxmcv.compile_render` (`--reps` keys in rotating order, the median render time
beside relMSE), optionally equal time through `render_passes` (`--seconds`; not the "½ spp" row).

    python benchmarks/omis.py                 # the run in RESULTS.md
    python benchmarks/omis.py --quick         # smoke run: 16x16, 16 spp, 2 keys, nothing written
    python benchmarks/omis.py --blocks fig11  # the Fig. 11 block alone
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402

SECTION = "## Balance heuristic against optimal MIS and MCV (benchmarks/omis.py)"
SCENES = ["veach-mis", "cornell-box:lights=8", str(C.STAIRCASE)]
ESTIMATORS = {
    "MC balance uniform": lambda: jaxmcv.MC(light_sampler="uniform", mis="balance", sampler="independent"),
    "MC balance power": lambda: jaxmcv.MC(light_sampler="power", mis="balance", sampler="independent"),
    "OMIS light+bsdf": lambda: jaxmcv.OptimalMIS(light_sampler="power", sampler="independent"),
    "OMIS per light uniform": lambda: jaxmcv.OptimalMIS(techniques="per-light", light_sampler="uniform", sampler="independent"),
    "MCV per light balance": lambda: jaxmcv.MCV(order=1, per_light_max=16, mis="balance", sampler="independent"),
}
PER_LIGHT = ("OMIS per light uniform", "MCV per light balance")
FIG11 = {
    "MC uniform": lambda: jaxmcv.MC(light_sampler="uniform", mis="none", sampler="independent"),
    "MC tree": lambda: jaxmcv.MC(light_sampler="tree", mis="none", sampler="independent"),
    "OMIS uniform+tree": lambda: jaxmcv.OptimalMIS(techniques="uniform+tree", sampler="independent"),
    "MCV O1 light only": lambda: jaxmcv.MCV(order=1, per_light_max=16, mis="none", sampler="independent"),
}
HALF = "OMIS uniform+tree ½ spp"   # the paper's equal total: N/2 spp of the combination against N
BLOCKS = ("fig10", "fig11")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*", help=f"scene specs (default: {', '.join(C.scene_label(s) for s in SCENES)})")
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 16 spp, 2 keys, 256-spp references")
    ap.add_argument("--resolution", default="32x32", help="WxH (default 32x32)")
    ap.add_argument("--spps", default="64,256", help="equal spp levels (default 64,256)")
    ap.add_argument("--reps", type=int, default=4, help="keys per estimator and spp (default 4)")
    ap.add_argument("--seconds", type=float, default=0.0, help="an equal-time budget too (default 0: none)")
    ap.add_argument("--ref-spp", type=int, default=8192, help="reference spp (default 8192)")
    ap.add_argument("--section", default=SECTION, help=f"the RESULTS.md heading to write (default {SECTION!r})")
    ap.add_argument("--blocks", default=",".join(BLOCKS),
                    help=f"which blocks, comma-separated (default {','.join(BLOCKS)})")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    blocks = [b for b in args.blocks.split(",") if b]
    if not blocks or any(b not in BLOCKS for b in blocks):
        ap.error(f"--blocks {args.blocks!r}: expected a comma-separated subset of {', '.join(BLOCKS)}")
    t_start = time.perf_counter()
    res = (16, 16) if args.quick else tuple(int(v) for v in args.resolution.split("x"))
    spps = [16] if args.quick else [int(s) for s in args.spps.split(",")]
    reps = 2 if args.quick else args.reps
    ref_spp = 256 if args.quick else args.ref_spp
    write = args.write if args.write is not None else not args.quick

    head = C.header([f"- tracer={args.tracer} · {res[0]}x{res[1]} · Fig. 10 block: every estimator one light and one "
                     "BSDF sample per primary sample · Fig. 11 block: light sampling only, the combination one light "
                     "sample by each selector per primary sample (its ½ spp row: half the spp, the paper's equal "
                     "total)"
                     f" · equal spp {', '.join(map(str, spps))} ({reps} keys, `compile_render`)"
                     + (f" and equal {args.seconds:g} s" if args.seconds > 0 else "")
                     + f" · references MC tree, independent (+ MIS on {', '.join(C.MIS_REFERENCE)}), {ref_spp} "
                       f"spp, key({args.seed}) · the per-light rows only on scenes with at most 16 lights"
                     + f" · blocks {', '.join(blocks)}"])
    print("\n".join(head), flush=True)
    rows, rows11, floors, refs = [], [], {}, []
    common = dict(reps=reps, time_reps=reps, seed=args.seed)
    for spec, label, scene, free, ref, _ in C.scenes_with_references(
            args.scenes or SCENES, lambda spec: res, args.tracer, ref_spp, args.seed, floors=floors, notes=refs,
            reuse_stale=args.reuse_stale_reference, progress=not args.quick):
        if "fig10" in blocks:
            names = [n for n in ESTIMATORS if n not in PER_LIGHT or scene.num_lights <= 16]
            ests = {n: ESTIMATORS[n]().prepare(scene) for n in names}
            rows += C.compare(label, scene, ests, ref, spps=spps, seconds=args.seconds, free=free, **common)
            C.release()
        if "fig11" in blocks:
            print("  Fig. 11 block:", flush=True)
            ests = {n: make().prepare(scene) for n, make in FIG11.items()}
            rows11 += C.compare(label, scene, ests, ref, spps=spps, seconds=args.seconds, free=free, **common)
            half = C.compare(label, scene, {HALF: FIG11["OMIS uniform+tree"]().prepare(scene)}, ref,
                             spps=[max(1, s // 2) for s in spps], seconds=0.0, free=free, **common)
            for row, spp in zip(half, spps):   # one row per level, in order: listed at the full level
                row["level"] = spp
            rows11 += half
            C.release()

    out = list(refs)
    if rows:
        spp_tab, time_tab = C.error_tables(rows, floors, ("MC balance power", "OMIS light+bsdf"))
        out += ["", f"Fig. 10: equal spp, {reps} keys per estimator (time: the median render):", ""] + spp_tab
        if time_tab:
            out += ["", f"Fig. 10: equal {args.seconds:g} s:", ""] + time_tab
    if rows11:
        spp_tab, time_tab = C.error_tables(rows11, floors, ("MC uniform", "OMIS uniform+tree"))
        out += ["", f"Fig. 11: two light selections, light sampling only; equal spp, {reps} keys per estimator "
                    f"(the {HALF} row at half the spp; time: the median render):", ""] + spp_tab
        if time_tab:
            out += ["", f"Fig. 11: equal {args.seconds:g} s:", ""] + time_tab
    C.finish("omis.py", argv, args.section, head, out, t_start, write)


if __name__ == "__main__":
    main()
