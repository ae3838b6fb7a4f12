"""MCV's stratified allocation across spp: relMSE × spp and the variance estimate's calibration,
at this revision and at an older one, side by side.

Question: does the error per sample of stratified-allocation MCV fall smoothly with spp? At
22d00a5 the clusters lay in the allocation CDF in index order, so the Horvitz–Thompson clusters
(fewer than 2 samples of the full net) were interleaved with the others and their pool's count
noise made relMSE × spp on lit-plane:lights=64 about 14x worse at 32 and 48 spp than at 16 or
128; the CDF now lays the clusters out by decreasing weight (`_allocation.allocation_order`) and the
pool's variance is estimated as one (`_allocation._pool_variance`).

Each revision runs in its own process through the public API (`jaxmcv.sweep` over keys, with the
reference's noise floor removed); the reference is MC tree at 16384 spp (this revision).

    python benchmarks/stratified_layout.py            # the run in RESULTS.md
    python benchmarks/stratified_layout.py --quick    # smoke run: 4x4, 4 keys, nothing written
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402

SECTION = "## Stratified allocation across spp (benchmarks/stratified_layout.py)"
SCENE = "lit-plane:lights=64"

_RUN = r"""
import json, sys, warnings
sys.path.insert(0, sys.argv[1])
import jax, numpy as np, jaxmcv
res, spps, n_keys, ref = int(sys.argv[2]), [int(s) for s in sys.argv[3].split(",")], int(sys.argv[4]), np.load(sys.argv[5])
scene = jaxmcv.load_scene(sys.argv[6], resolution=(res, res))
keys = jax.random.split(jax.random.key(1), n_keys)
out = {}
for spp in spps:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        row = jaxmcv.sweep(scene, jaxmcv.MCV(order=0, emission_cv=False), spp=spp, keys=keys, reference=ref,
                           progress=False).rows[0]
    out[spp] = dict(relmse=row.relmse, se=row.relmse_se, calibration=row.calibration)
print(json.dumps(out))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 4x4, 4 keys, spp 16,32, nothing written")
    ap.add_argument("--old", default="22d00a5", help="the older revision (default 22d00a5: index-order layout)")
    ap.add_argument("--keys", type=int, default=16, help="keys per spp (default 16)")
    ap.add_argument("--spps", default="16,24,32,48,64,96,128", help="comma list of spp")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, n_keys = (4, 4) if args.quick else (8, args.keys)
    spps = "16,32" if args.quick else args.spps
    ref_spp = 1024 if args.quick else 16384
    head = C.header([f"- {SCENE} at {res}x{res}, MCV(order=0, emission_cv=False), {n_keys} keys per spp; "
                     f"reference MC tree {ref_spp} spp, key(5)"])
    print("\n".join(head), flush=True)
    scene = jaxmcv.load_scene(SCENE, resolution=(res, res))
    ref = np.asarray(jaxmcv.render(scene, jaxmcv.MC(light_sampler="tree", sampler="independent"), spp=ref_spp, key=jax.random.key(5)).rgb)
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = Path(tmp) / "ref.npy"
        np.save(ref_path, ref)
        run = lambda repo: C.json_subprocess(_RUN, repo, res, spps, n_keys, ref_path, SCENE)  # noqa: E731
        new = run(C.REPO)
        with C.worktree(args.old) as wt:
            old = run(wt)
    rows = []
    for spp in new:
        o, n = old[spp], new[spp]
        s = int(spp)
        rows.append([s, f"{o['relmse'] * s:.4f} ± {o['se'] * s:.4f}", f"{n['relmse'] * s:.4f} ± {n['se'] * s:.4f}",
                     f"{o['calibration']:.2f}", f"{n['calibration']:.2f}"])
        print("  " + " | ".join(map(str, rows[-1])), flush=True)
    out = ["### relMSE × spp and calibration", "",
           "relMSE (above the reference's noise floor, ± its standard error over the keys) times spp, and the "
           "calibration (the estimator's variance estimate over the variance across keys; 1 is right), "
           f"`jaxmcv.sweep` at {args.old} and at this revision, each in its own process.", ""]
    out += C.markdown_table(["spp", f"relMSE × spp at {args.old}", "relMSE × spp now",
                             f"calibration at {args.old}", "calibration now"], rows)
    C.finish("stratified_layout.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
