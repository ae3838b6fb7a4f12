"""Calibration of the estimators' own variance estimates: `jaxmcv.sweep`'s calibration column
(the estimated relative variance over the empirical one across keys; 1: right on average, < 1:
optimistic) for MC, RMC and MCV with each solver, with and without cross-fitting, at several spp.

Question: which variance estimate can a user trust (for confidence intervals, for the pilot's
order choice, for tune), and when? A CV fitted on the same samples it is evaluated on absorbs part
of their noise, so its residual variance underrates the error (more so the more coefficients per
sample); cross-fitting (fit on one half, evaluate on the other) removes that bias.

Scenes: cornell-box:lights=32 (the light-tree regime, many clusters per pixel) and
cornell-box:lights=4 (... per light), at 16x16; `--keys` keys per configuration.

    python benchmarks/calibration.py           # the run in RESULTS.md
    python benchmarks/calibration.py --quick   # smoke run: 8x8, 8 keys, nothing written
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402

SECTION = "## Calibration of the variance estimates (benchmarks/calibration.py)"
SCENES = ("cornell-box:lights=32", "cornell-box:lights=4")
ESTIMATORS = {
    "MC tree": (jaxmcv.MC(light_sampler="tree"), {}),
    # RMC's default: cross-fitted, with its fit test (issue 30); then the paper's same-sample fit
    "RMC LS order 1": (jaxmcv.RMC(solver="ls"), {}),
    "RMC LS order 3": (jaxmcv.RMC(solver="ls", order=3), {}),
    "RMC LS order 1 same-sample": (jaxmcv.RMC(solver="ls", cross_fit=False), {}),
    "RMC LS order 3 same-sample": (jaxmcv.RMC(solver="ls", order=3, cross_fit=False), {}),
    "MCV": (jaxmcv.MCV(solver="ls"), {"solver": ["ls", "sgd"], "cross_fit": [False, True]}),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 8x8, 8 keys, 64 spp, nothing written")
    ap.add_argument("--resolution", type=int, default=16, help="width = height (default 16)")
    ap.add_argument("--spps", default="64,256,1024", help="comma list of spp (default 64,256,1024)")
    ap.add_argument("--keys", type=int, default=32, help="keys per configuration (default 32)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    res = 8 if args.quick else args.resolution
    spps = [64] if args.quick else [int(s) for s in args.spps.split(",")]
    n_keys = 8 if args.quick else args.keys
    write = args.write if args.write is not None else not args.quick
    head = C.header([f"- tracer=jax · {res}x{res} · {n_keys} keys per configuration · no reference: "
                     "calibration needs none (r in the weights is the mean of the renders)"])
    print("\n".join(head), flush=True)
    keys = list(jax.random.split(jax.random.key(11), n_keys))
    rows = []
    for spec in SCENES:
        scene = jaxmcv.load_scene(spec, resolution=(res, res))
        for name, (est, static) in ESTIMATORS.items():
            for spp in spps:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UnfittedWarning)
                    table = jaxmcv.sweep(scene, est, spp=spp, keys=keys, static=static or None, progress=False)
                for r in table:
                    label = name + "".join(f", {k}={v}" for k, v in r.static.items())
                    rows.append([spec, label, spp, f"{r.calibration:.3f}", C.e3(r.est_relvar), C.e3(r.emp_relvar),
                                 "—" if r.fitted != r.fitted else f"{r.fitted:.0%}"])
                    print("  " + " | ".join(map(str, rows[-1])), flush=True)
                C.release()
    out = ["### Estimated against empirical relative variance", "",
           f"`jaxmcv.sweep(scene, estimator, spp=S, keys={n_keys} keys)`: calibration = ⟨w · mean_k v_k⟩ / ⟨w · s²_k⟩ "
           "(the estimator's variance estimate over the variance across keys, w = 1 / (mean² + 1e-2); jaxmcv.sweep's "
           "module doc). With K keys s² has a relative standard error of about √(2 / (K − 1)) per pixel; averaged over "
           f"the {res * res} pixels the ratio is good to a few percent. fitted: MCV's share of clusters with a fitted CV.",
           ""] + C.markdown_table(["scene", "estimator", "spp", "calibration", "estimated", "empirical", "fitted"],
                                  rows) + [""]
    C.finish("calibration.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
