"""Firefly census (issue 30): how far a single sample, and a single pixel, decide an image.

For every scene given (default: the built-ins, the lamp-panel built-in made for this, and the
public scenes of ../shared/scenes where present) at a small resolution:

1. Sample weights of plain MC (uniform, power and light-tree selection): K renders of 1 spp with
   independent keys, each pixel's largest single-sample luminance over its reference mean,
   ``max_k Y_k / Y_ref``. A perfectly importance-sampled pixel has weights near 1; a firefly is a
   weight of hundreds. Reported: the image's largest weight and its 99.9th percentile over pixels
   (pixels whose reference luminance is above 1e-3 of the image's mean).
2. Worst-pixel shares of every estimator at equal spp (``--spp``, ``--reps`` keys): the image's
   relMSE against the reference, the share of it held by the worst pixel and by the worst 0.1% of
   pixels, and the relMSE without that 0.1% (`jaxmcv.metrics.outliers`), medians over the keys.

With ``--emitter-sampling area,solid_angle`` every scene is loaded both ways (before / after
solid-angle emitter sampling) where `jaxmcv.load_scene` takes the option.

    python benchmarks/fireflies.py [--quick] [SCENE ...]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings

import _common
import jax
import numpy as np

import jaxmcv
from jaxmcv import metrics
from jaxmcv.colour import luminance
from jaxmcv.errors import VarianceUnavailableWarning

SECTION = "## Firefly census (issue 30)"
SHARED = _common.REPO.parent / "shared" / "scenes"
DEFAULT_SCENES = ["lamp-panel:lights=200", "cornell-box:lights=1494", "lit-plane:lights=1000", "veach-mis",
                  str(SHARED / "staircase2" / "pbrt-v4" / "scene-v4.pbrt"),
                  *[str(p) for p in sorted((SHARED / "corpus").glob("*/pbrt-v4/scene-v4.pbrt"))]]
QUICK_SCENES = ["lamp-panel:lights=200", "cornell-box:lights=1494"]
SAMPLERS = {"MC uniform": jaxmcv.MC(light_sampler="uniform", sampler="independent"), "MC power": jaxmcv.MC(light_sampler="power", sampler="independent"),
            "MC tree": jaxmcv.MC(light_sampler="tree", sampler="independent")}
# (CV estimator, the same samples without the CV): RMC adds its CV to MC's samples; MCV with alpha = 0
# keeps its allocation and samples and takes each cluster's plain mean.
SAME_SAMPLES = {"RMC O1 / MC power": (jaxmcv.RMC(order=1, sampler="independent"), jaxmcv.MC(light_sampler="power", sampler="independent")),
                # the paper's same-sample fit (RMC's default before issue 30's cross-fit and fit test)
                "RMC O1 same-sample / MC power": (jaxmcv.RMC(order=1, cross_fit=False, sampler="independent"), jaxmcv.MC(light_sampler="power", sampler="independent")),
                "MCV / MCV alpha=0": (jaxmcv.MCV(sampler="independent"), jaxmcv.MCV(alpha=0.0, sampler="independent")),
                "MCV strat. / alpha=0": (jaxmcv.MCV(sampler="stratified"), jaxmcv.MCV(sampler="stratified", alpha=0.0)),
                # issue 31: fits pooled over 4x4 blocks (the others' samples), so the CVs are fitted at 64 spp
                "MCV pooled strat. / alpha=0": (jaxmcv.MCV(sampler="stratified", block=4, solver="ls"),
                                                jaxmcv.MCV(sampler="stratified", block=4, solver="ls", alpha=0.0))}
ESTIMATORS = {"MC uniform": jaxmcv.MC(light_sampler="uniform", sampler="independent"),
              "MC tree strat.": jaxmcv.MC(light_sampler="tree", sampler="stratified"),
              "RMC O1": jaxmcv.RMC(order=1, sampler="independent"), "MCV": jaxmcv.MCV(sampler="independent"), "MCV strat.": jaxmcv.MCV(sampler="stratified"),
              "MCV pooled strat.": jaxmcv.MCV(sampler="stratified", block=4, solver="ls")}


def _load(spec, res, sampling, tracer):
    kw = {} if sampling is None else {"emitter_sampling": sampling}
    if "/" in str(spec) and not _common.Path(spec).is_file():
        return None
    return jaxmcv.load_scene(spec, resolution=tuple(res), tracer=tracer, **kw)


def _takes_emitter_sampling() -> bool:
    """Whether this jaxmcv's `load_scene` takes ``emitter_sampling`` (it came with issue 30)."""
    try:
        jaxmcv.load_scene("lit-plane:lights=1", resolution=(2, 2), emitter_sampling="area")
        return True
    except (TypeError, ValueError):
        return False


def sample_weights(scene, est, ref_Y, keys: int):
    """(largest weight, 99.9th percentile over pixels) of max_k Y_k / Y_ref over `keys` 1-spp renders."""
    run, _ = jaxmcv.compile_render(scene, est, spp=1)
    top = np.zeros(ref_Y.shape)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", VarianceUnavailableWarning)
        for k in range(keys):
            Y = np.asarray(luminance(run(jax.random.key(10_000 + k)).rgb))
            top = np.maximum(top, Y)
    lit = ref_Y > 1e-3 * ref_Y.mean()
    w = top[lit] / ref_Y[lit]
    return float(w.max()), float(np.quantile(w, 0.999))


def same_sample_ratios(scene, cv, plain, ref, spp: int, reps: int) -> list[str]:
    """(relMSE ratio, worst-1% ratio, largest-pixel ratio) of `cv` over `plain` rendered with the same keys."""
    errors = []
    for est in (cv.prepare(scene), plain.prepare(scene)):
        errors.append(np.stack([metrics.relative_squared_error(
            np.asarray(jaxmcv.render(scene, est, spp=spp, key=jax.random.key(100 + r)).rgb), ref.rgb).ravel()
            for r in range(reps)]))
    e_cv, e_plain = errors
    worst = np.argsort(e_plain.ravel())[-max(1, e_plain.size // 100):]
    return [f"{e_cv.mean() / e_plain.mean():.3g}", f"{e_cv.ravel()[worst].sum() / e_plain.ravel()[worst].sum():.3g}",
            f"{e_cv.max() / e_plain.max():.3g}"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*")
    ap.add_argument("--resolution", default="32x24")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--keys", type=int, default=128, help="1-spp renders for the sample weights")
    ap.add_argument("--reference-spp", type=int, default=8192)
    ap.add_argument("--emitter-sampling", default=None,
                    help="comma-separated load_scene(emitter_sampling=) values to compare, e.g. area,solid_angle")
    ap.add_argument("--quick", action="store_true", help="two built-ins, 2 keys, 32 1-spp renders")
    ap.add_argument("--section", default=SECTION, help=f"the RESULTS.md heading to write (default {SECTION!r})")
    _common.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.quick:
        args.reps, args.keys, args.reference_spp = 2, 32, 2048
    specs = args.scenes or (QUICK_SCENES if args.quick else DEFAULT_SCENES)
    res = tuple(int(v) for v in args.resolution.split("x"))
    takes = _takes_emitter_sampling()
    samplings = args.emitter_sampling.split(",") if args.emitter_sampling and takes else [None]
    head = _common.header([f"- {res[0]}x{res[1]}, equal {args.spp} spp over {args.reps} keys; sample weights over "
                           f"{args.keys} 1-spp renders; references MC tree at {args.reference_spp} spp"])
    weight_rows, share_rows, same_rows, notes = [], [], [], []
    for spec in specs:
        for sampling in samplings:
            scene = _load(spec, res, sampling, args.tracer)
            label = _common.scene_label(spec) + ("" if sampling is None else f" ({sampling})")
            if scene is None:
                notes.append(f"- {label}: skipped, {spec} is not there")
                continue
            # one reference per scene, in the default sampling (the expectation does not depend on it)
            ref_scene = scene if sampling is None else _load(spec, res, None, args.tracer)
            ref = _common.reference(spec, ref_scene, args.reference_spp, args.seed,
                                    reuse_stale=args.reuse_stale_reference)
            if sampling in (None, samplings[0]):
                notes.append(ref.describe(f"{_common.scene_label(spec)} ({scene.num_lights} lights)"))
            ref_Y = np.asarray(luminance(ref.rgb), np.float64)
            for name, est in SAMPLERS.items():
                top, q = sample_weights(scene, est, ref_Y, args.keys)
                weight_rows.append([label, name, f"{top:.3g}", f"{q:.3g}"])
                print(weight_rows[-1], flush=True)
                jax.clear_caches()
            for name, est in ESTIMATORS.items():
                est = est.prepare(scene)
                figs = []
                for r in range(args.reps):
                    img = jaxmcv.render(scene, est, spp=args.spp, key=jax.random.key(100 + r)).rgb
                    figs.append(metrics.outliers(np.asarray(img), ref.rgb))
                med = {k: statistics.median(float(getattr(f, k)) for f in figs) for k in figs[0]._fields}
                worst = max(f.worst_pixel_share for f in figs)
                share_rows.append([label, name, _common.e3(med["relmse"]), f"{med['worst_pixel_share']:.0%}",
                                   f"{worst:.0%}", f"{med['worst_share']:.0%}", _common.e3(med["trimmed_relmse"])])
                print(share_rows[-1], flush=True)
                jax.clear_caches()
            for name, (cv, plain) in SAME_SAMPLES.items():
                same_rows.append([label, name, *same_sample_ratios(scene, cv, plain, ref, args.spp, args.reps)])
                print(same_rows[-1], flush=True)
                jax.clear_caches()
    out = ["Largest single-sample weight max_k Y_k / Y_ref of plain MC (a weight of 1: perfect importance "
           "sampling; fireflies are weights of hundreds):", ""]
    out += _common.markdown_table(["scene", "sampler", "largest", "99.9th pct. pixel"], weight_rows)
    out += ["", f"Equal {args.spp} spp, medians over {args.reps} keys (worst-pixel share: the median and, next to "
                "it, the largest over the keys):", ""]
    out += _common.markdown_table(["scene", "estimator", "relMSE", "worst pixel", "(max)", "worst 0.1%",
                                   "relMSE w/o worst 0.1%"], share_rows)
    out += ["", f"A control variate against the same samples without it, equal {args.spp} spp over {args.reps} keys: "
                "the ratio of the image's relMSE, of the summed error of the plain estimate's worst 1% of pixels "
                "(over all keys), and of the largest pixel error (> 1: the CV made it worse):", ""]
    out += _common.markdown_table(["scene", "CV / plain", "relMSE", "worst 1% of plain's", "largest pixel"], same_rows)
    out += ["", *notes]
    _common.finish("fireflies.py", argv, args.section, head, out, t_start,
                   args.write if args.write is not None else not args.quick)


if __name__ == "__main__":
    sys.exit(main())
