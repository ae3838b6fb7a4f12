"""Calibration of the variance estimates: `jaxmcv.sweep`'s calibration column (the estimated
relative variance over the empirical one across keys; 1: right on average, < 1: optimistic, > 1:
conservative) for MC tree, RMC and MCV (their defaults), with each sampler, each with its own
variance estimate and as `jaxmcv.Replicates(estimator, R)` (the spread of R independent streams).

Question: which variance estimate can a user trust (for confidence intervals, for the pilot's
order choice, for tune), and what does the trustworthy one cost? The stratified sampler places a
pixel's samples jointly, so their spread overstates the error of their mean; replicates estimate
it without bias for any sampler, but each replicate's nets are R times coarser. The table's "cost"
is the empirical variance over keys divided by the same estimator's with its own estimate (the
same sampler): what replicating does to the error itself.

Scenes: cornell-box:lights=1494 (the light-tree regime) and lamp-panel (receivers beside an
emitter panel, where stratification gains most), at 16x16; `--keys` keys per configuration.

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
SCENES = ("cornell-box:lights=1494", "lamp-panel")
ESTIMATORS = {   # each one's defaults (RMC: cross-fitted, with its fit test; MCV: prepared for the scene)
    "MC tree": lambda scene, sampler: jaxmcv.MC(light_sampler="tree", sampler=sampler),
    "RMC": lambda scene, sampler: jaxmcv.RMC(sampler=sampler),
    "MCV": lambda scene, sampler: jaxmcv.MCV(sampler=sampler).prepare(scene),
}
SAMPLERS = ("independent", "stratified")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--replicates", type=int, default=4, help="R of the replicated rows (default 4)")
    args, res, spps, n_keys, write = C.key_sweep_args(ap, argv)
    t_start = time.perf_counter()
    head = C.header([f"- tracer=jax · {res}x{res} · {n_keys} keys per configuration · no reference: "
                     "calibration needs none (r in the weights is the mean of the renders)"])
    print("\n".join(head), flush=True)
    keys = list(jax.random.split(jax.random.key(11), n_keys))
    rows = []
    for spec in SCENES[:1] if args.quick else SCENES:
        scene = jaxmcv.load_scene(spec, resolution=(res, res))
        for name, make in ESTIMATORS.items():
            for sampler in SAMPLERS:
                for spp in spps:
                    own = None
                    for form, est in (("own", make(scene, sampler)),
                                      (f"replicates R={args.replicates}", jaxmcv.Replicates(make(scene, sampler),
                                                                                          args.replicates))):
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", UnfittedWarning)
                            r = jaxmcv.sweep(scene, est, spp=spp, keys=keys, progress=False)[0]
                        own = r.emp_relvar if own is None else own
                        rows.append([spec, name, sampler, form, spp, f"{r.calibration:.3f}", C.e3(r.est_relvar),
                                     C.e3(r.emp_relvar), f"{r.emp_relvar / own:.2f}",
                                     "—" if r.fitted != r.fitted else f"{r.fitted:.0%}"])
                        print("  " + " | ".join(map(str, rows[-1])), flush=True)
                    C.release()
    out = ["### Estimated against empirical relative variance", "",
           f"`jaxmcv.sweep(scene, estimator, spp=S, keys={n_keys} keys)`: calibration = ⟨w · mean_k v_k⟩ / ⟨w · s²_k⟩ "
           "(the estimator's variance estimate over the variance across keys, w = 1 / (mean² + 1e-2); jaxmcv.sweep's "
           "module doc). With K keys s² has a relative standard error of about √(2 / (K − 1)) per pixel; averaged over "
           f"the {res * res} pixels the ratio is good to a few percent. variance: the estimator's own estimate, or "
           f"`jaxmcv.Replicates(estimator, {args.replicates})`'s. cost: the empirical variance over the same "
           "estimator's with its own estimate (same sampler and spp). fitted: the share of CVs fitted (MCV) or used "
           "(RMC).", ""] + C.markdown_table(["scene", "estimator", "sampler", "variance", "spp", "calibration",
                                             "estimated", "empirical", "cost", "fitted"], rows) + [""]
    C.finish("calibration.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
