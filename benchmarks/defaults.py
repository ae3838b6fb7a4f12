"""Which sampler every estimator should default to (issue 31, item 5): the stratified sampler (the
default since this benchmark's commit) against the independent one, estimator by estimator, at
equal spp and on the same keys.

The error measure is the variance over keys (`jaxmcv.sweep`'s emp_relvar: relative, weighted
w = 1 / (mean² + 1e-2)), which needs no reference, for estimators that are unbiased or nearly so;
beside it each configuration's own variance estimate over that (the calibration; > 1:
conservative). RMC's default cross-fit takes its two halves from two independently scrambled
streams with the stratified sampler (`RMC.replicates`), so its row is that form.

    python benchmarks/defaults.py           # the run in RESULTS.md
    python benchmarks/defaults.py --quick   # smoke run: 8x8, 8 keys, nothing written
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.errors import UnfittedWarning  # noqa: E402

SECTION = "## The default sampler, estimator by estimator (benchmarks/defaults.py)"
SCENES = ("cornell-box:lights=1494", "lamp-panel")
ESTIMATORS = {   # each one's defaults but the sampler
    "MC tree": lambda scene, sampler: jaxmcv.MC(light_sampler="tree", sampler=sampler),
    "RMC": lambda scene, sampler: jaxmcv.RMC(sampler=sampler),
    "MCV": lambda scene, sampler: jaxmcv.MCV(sampler=sampler).prepare(scene),
    "TreeSplit": lambda scene, sampler: jaxmcv.TreeSplit(sampler=sampler),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    args, res, spps, n_keys, write = C.key_sweep_args(ap, argv)
    t_start = time.perf_counter()
    head = C.header([f"- tracer=jax · {res}x{res} · {n_keys} keys per configuration, the same keys for every row · "
                     "no reference: the variance over keys is the error of an unbiased estimator"])
    print("\n".join(head), flush=True)
    keys = list(jax.random.split(jax.random.key(23), n_keys))
    rows = []
    for spec in SCENES[:1] if args.quick else SCENES:
        scene = jaxmcv.load_scene(spec, resolution=(res, res))
        for name, make in ESTIMATORS.items():
            for spp in spps:
                emp = {}
                for sampler in ("independent", "stratified"):
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", UnfittedWarning)
                        r = jaxmcv.sweep(scene, make(scene, sampler), spp=spp, keys=keys, progress=False)[0]
                    emp[sampler] = r.emp_relvar
                    rows.append([spec, name, spp, sampler, C.e3(r.emp_relvar), f"{r.calibration:.2f}",
                                 f"{r.ms_per_spp:.2f}",
                                 "—" if sampler == "independent" else f"{emp['stratified'] / emp['independent']:.2f}"])
                    print("  " + " | ".join(map(str, rows[-1])), flush=True)
                C.release()
    out = ["### Variance over keys, independent against stratified samples", "",
           f"`jaxmcv.sweep(scene, estimator, spp=S, keys={n_keys} keys)`: empirical = the relative variance over "
           "the keys (emp_relvar), calibration = the estimator's own variance estimate over it, ms per spp (the "
           "sweep's). ratio: stratified ÷ independent, the same estimator, spp and keys (< 1: stratified wins).",
           ""] + C.markdown_table(["scene", "estimator", "spp", "sampler", "empirical", "calibration", "ms/spp",
                                   "ratio"], rows) + [""]
    C.finish("defaults.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
