"""Regression MC that does not amplify a firefly (issue 30, part 3): RMC's forms on the same samples.

For every scene (default: the two where RMC's same-sample fit made fireflies larger in the census,
staircase2 and veach-bidir, and two built-ins), every RMC form renders with the same keys as MC with
power selection, the samples RMC adds its CV to, so each ratio is the CV's doing. Per form and spp:
the relMSE against the cached reference (mean over the keys), its ratio to MC's, the ratio of the
summed error over MC's worst 1% of pixels (over all keys), the ratio of the largest pixel error,
and the share of the cross-fit halves whose CV the fit test kept. A ratio above 1: the CV made it
worse.

Forms: the paper's same-sample fit (`cross_fit=False`); cross-fitted without the test
(`fit_test=0`); cross-fitted with the test at T = 1 and the default T = 2 (`_rmc` module doc);
cross-fitted with each half's fit made without its largest sample (`robust=True`), without and with
the test (whose bound is then T (K − 1)).

    python benchmarks/rmc_fit_test.py                  # the run in RESULTS.md
    python benchmarks/rmc_fit_test.py --quick          # smoke run: one built-in, 2 keys, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402  (puts the repository on sys.path)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv import metrics  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402

SECTION = "## Regression MC that does not amplify a firefly (benchmarks/rmc_fit_test.py)"
CORPUS = C.REPO.parent / "shared" / "scenes" / "corpus"
SCENES = [str(C.STAIRCASE), str(CORPUS / "veach-bidir" / "pbrt-v4" / "scene-v4.pbrt"),
          "lamp-panel:lights=200", "cornell-box:lights=1494"]
FORMS = {
    "MC power": lambda o: jaxmcv.MC(light_sampler="power", sampler="independent"),
    "same-sample": lambda o: jaxmcv.RMC(order=o, cross_fit=False, sampler="independent"),
    "cross-fit": lambda o: jaxmcv.RMC(order=o, fit_test=0.0, sampler="independent"),
    "cross-fit, T=1": lambda o: jaxmcv.RMC(order=o, fit_test=1.0, sampler="independent"),
    "cross-fit, T=2 (default)": lambda o: jaxmcv.RMC(order=o, sampler="independent"),
    # the fits without each half's largest sample (robust=True); the test's bound is then T (K - 1)
    "robust": lambda o: jaxmcv.RMC(order=o, fit_test=0.0, robust=True, sampler="independent"),
    "robust, T=2": lambda o: jaxmcv.RMC(order=o, robust=True, sampler="independent"),
}


def errors(scene, est, ref, spp: int, keys: int):
    """((keys, pixels) relative squared errors, share of halves whose CV was used or NaN)."""
    est = est.prepare(scene)
    run, _ = jaxmcv.compile_render(scene, est, spp=spp)
    err, used = [], []
    for k in range(keys):
        r = run(jax.random.key(100 + k))
        err.append(metrics.relative_squared_error(np.asarray(r.rgb), ref.rgb).ravel())
        if "cv_used" in r.stats:
            used.append(float(np.asarray(r.stats["cv_used"]).mean()) / 2)
    return np.stack(err), (float(np.mean(used)) if used else float("nan"))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*")
    ap.add_argument("--resolution", default="32x24")
    ap.add_argument("--spp", default="64,256", help="comma-separated spp (default 64,256)")
    ap.add_argument("--orders", default="1,3", help="comma-separated RMC orders (default 1,3)")
    ap.add_argument("--keys", type=int, default=4)
    ap.add_argument("--reference-spp", type=int, default=2048)
    ap.add_argument("--quick", action="store_true", help="cornell-box:lights=40 at 16x16, 2 keys, 64 spp")
    ap.add_argument("--section", default=SECTION)
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    specs = args.scenes or (["cornell-box:lights=40"] if args.quick else SCENES)
    if args.quick:
        args.keys, args.spp, args.orders, args.resolution, args.reference_spp = 2, "64", "1", "16x16", 256
    res = tuple(int(v) for v in args.resolution.split("x"))
    spps = [int(v) for v in args.spp.split(",")]
    orders = [int(v) for v in args.orders.split(",")]
    head = C.header([f"- {res[0]}x{res[1]}, {args.keys} keys (100..), spp {args.spp}, RMC orders {args.orders}; "
                     f"references at {args.reference_spp} spp"])
    rows, notes, floors = [], [], {}
    for spec, label, scene, _free, ref, _res in C.scenes_with_references(
            specs, lambda s: res, args.tracer, args.reference_spp, args.seed, floors=floors, notes=notes,
            reuse_stale=args.reuse_stale_reference):
        for spp in spps:
            base, _ = errors(scene, FORMS["MC power"](1), ref, spp, args.keys)
            worst = np.argsort(base.ravel())[-max(1, base.size // 100):]
            C.release()
            for order in orders:
                for name, make in FORMS.items():
                    if name == "MC power":
                        continue
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", UnfittedWarning)   # the kept share is in the table
                        e, used = errors(scene, make(order), ref, spp, args.keys)
                    rows.append([label, spp, f"O{order}", name, C.e3(e.mean()), f"{e.mean() / base.mean():.3f}",
                                 f"{e.ravel()[worst].sum() / base.ravel()[worst].sum():.3f}",
                                 f"{e.max() / base.max():.3f}", "—" if np.isnan(used) else f"{used:.0%}"])
                    print(rows[-1], flush=True)
                    C.release()
            rows.append([label, spp, "—", "MC power", C.e3(base.mean()), "1", "1", "1", "—"])
    out = ["Each RMC form against MC power on the same keys (ratios > 1: the CV made it worse; halves with a CV: "
           "the share the fit test kept, — where there is no test and every fit is used):", ""]
    out += C.markdown_table(["scene", "spp", "order", "RMC form", "relMSE", "/ MC", "worst 1% of MC's / MC",
                             "largest pixel / MC", "halves with a CV"], rows)
    out += ["", *notes]
    C.finish("rmc_fit_test.py", argv, args.section, head, out, t0, args.write if args.write is not None else not args.quick)


if __name__ == "__main__":
    sys.exit(main())
